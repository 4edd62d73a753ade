"""A run's policy as an :class:`opfor.evaluate.Agent`, acting on the same window it was trained on."""

from __future__ import annotations

import numpy as np
import torch

from opfor.arena import ACTIONS, RELOAD_MASK, repeated_reloads, void_actions, without_void
from opfor.policies.history import History
from opfor.policies.networks import GPT2Base, KVCache
from opfor.policies.run import Run


class PolicyAgent:
    """Drives a run's policy one decision at a time through a :class:`~opfor.policies.history.History`.

    ``deterministic`` takes the most probable action; otherwise actions are sampled from the
    policy's distribution with a generator seeded by ``seed``. ``last_action_probs`` holds the
    distribution of the last ``act`` (for inspection) and ``last_value`` its value estimate.

    The agent never chooses a void action (:func:`opfor.arena.void_actions`: firing with an empty
    magazine): its probability goes to the other actions, in proportion. A dry fire leaves the
    observation as it was, so a policy that prefers it once prefers it until the episode ends (a
    refined ``gpt2`` lost -1,777 in one such episode). When the run's behavior never reloads twice
    in a row (:attr:`~opfor.policies.Run.void_repeated_reload`), a reload right after a reload is
    void too (:func:`opfor.arena.repeated_reloads`): such a choice is drawn again from the other
    actions. :attr:`previous` is the action before this decision's (a
    :class:`~opfor.refinement.shield.ShieldedAgent` sets it to the action the shield let through).
    ``dry_fire=True`` acts on the policy's distribution as it is.
    """

    def __init__(self, run: Run, deterministic: bool = True, seed: int = 0, dry_fire: bool = False):
        self.run = run
        self.policy = run.policy
        self.deterministic = deterministic
        self.rng = np.random.default_rng(seed)
        self.skip_void = not dry_fire and int(self.policy.action_space.n) == len(ACTIONS)
        self.skip_repeated_reload = self.skip_void and run.void_repeated_reload
        self.history = History(run.frames, self.policy.observation_space.shape[1])
        self._started = False
        self.previous = -1
        self.last_action_probs = np.zeros(int(self.policy.action_space.n))
        self.last_value = 0.0
        # gpt2 carries its keys and values from decision to decision (exact: see GPT2Base.streaming).
        base = self.policy.features_extractor
        self.kv_cache = KVCache() if isinstance(base, GPT2Base) else None

    def reset(self) -> None:
        """Start an episode: the next observation is its first."""
        self._started = False
        self.previous = -1

    def window(self, obs: np.ndarray) -> np.ndarray:
        """Take in this decision's observation and return the window the policy sees."""
        if self._started:
            return self.history.push(obs)
        self._started = True
        return self.history.reset(obs)

    @torch.inference_mode()
    def act(self, obs: np.ndarray, percepts: list[float] | None = None) -> int:
        """The policy's action for this observation (and the ones before it in the episode)."""
        window = torch.from_numpy(self.window(obs))[None]
        if self.kv_cache is None:
            logits, value = self.policy.logits_and_values(window)
        else:
            with self.policy.features_extractor.streaming(self.kv_cache):
                logits, value = self.policy.logits_and_values(window)
        probs = torch.softmax(logits[0], -1).numpy().astype(np.float64)
        if self.skip_void:
            probs = without_void(probs, void_actions(obs))
        action = self._choose(probs)
        if self.skip_repeated_reload and repeated_reloads(action, self.previous):
            probs = without_void(probs, RELOAD_MASK)
            action = self._choose(probs)
        self.last_action_probs = probs
        self.last_value = float(value[0])
        self.previous = action
        return action

    def _choose(self, probs: np.ndarray) -> int:
        if self.deterministic:
            return int(np.argmax(probs))
        return int(self.rng.choice(len(probs), p=probs / probs.sum()))
