"""What the off-policy methods of ``opfor col`` share: expert and agent memories, demos, interventions.

:class:`DemoOffPolicyAlgorithm` is an SB3 ``OffPolicyAlgorithm`` whose replay buffer is a
:class:`~opfor.col.buffers.DemoReplayBuffer`. Demonstrations go to the expert memory for good;
each environment step goes to the agent memory, unless an intervener took it over, in which case
it goes to the expert memory, as the paper has a person watching the agent do.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from opfor.col.buffers import Batch, DemoReplayBuffer, TransitionTable

if TYPE_CHECKING:
    from opfor.col.demos import Demonstrations
    from opfor.col.intervention import Intervener


class DemoOffPolicyAlgorithm(OffPolicyAlgorithm):
    """An SB3 off-policy algorithm with an expert memory beside its FIFO agent memory.

    Subclasses set ``self._demonstrations``, ``self.intervention_capacity``,
    ``self.random_warmup`` and ``self.prioritized`` before calling :meth:`_setup_model`.
    """

    _demonstrations: Demonstrations | None
    intervention_capacity: int
    random_warmup: bool
    prioritized: bool = False
    pretrain_steps: int = 0  # methods that pre-train set these
    pretrained_updates: int = 0

    def _init_memories(self) -> None:
        self.intervened_steps = 0
        self.intervener: Intervener | None = None
        self._intervening = False

    def _setup_model(self) -> None:
        if not isinstance(self.observation_space, spaces.Box) or len(self.observation_space.shape) != 1:
            raise ValueError(f"this method needs a flat Box observation; got {self.observation_space}")
        demos = getattr(self, "_demonstrations", None)
        if self.replay_buffer is None:
            self.replay_buffer = DemoReplayBuffer(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                expert_capacity=(0 if demos is None else len(demos)) + self.intervention_capacity,
                prioritized=self.prioritized,
            )
        super()._setup_model()
        self._rng = np.random.default_rng(self.seed)

    def _add_initial_demonstrations(self) -> None:
        demos = getattr(self, "_demonstrations", None)
        if demos is not None:
            self.add_demonstrations(demos)
            self._demonstrations = None  # the table holds them; not pickled into every save

    @property
    def table(self) -> TransitionTable:
        """The expert and agent memories (:class:`~opfor.col.buffers.TransitionTable`)."""
        return self.replay_buffer.table  # type: ignore[union-attr]

    def add_demonstrations(self, demos: Demonstrations) -> None:
        """Put demonstrations in the expert memory, for good."""
        for what, got, want in (
            ("observations", demos.observations.shape[1:], self.observation_space.shape),
            ("actions", demos.actions.shape[1:], self.action_space.shape),
        ):
            if got != want:
                raise ValueError(f"demonstrations have {what} of shape {got}, the environment {want}")
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        self.table.add_demonstrations(
            demos.observations,
            self.policy.scale_action(np.clip(demos.actions, low, high)),
            demos.rewards,
            demos.next_observations,
            demos.terminated,
        )

    def mixed_batch(self, n_expert: int, n_agent: int, minibatches: int = 1) -> Batch:
        """``minibatches`` batches of exactly ``n_expert`` expert and ``n_agent`` agent rows, stacked.

        Minibatch ``i`` is rows ``[i*B, (i+1)*B)``, its expert rows first: one gather serves many updates.
        """
        t = self.table
        idx = t.sample_rows(self._rng, n_expert * minibatches, n_agent * minibatches)
        if minibatches > 1:
            e = idx[: n_expert * minibatches].reshape(minibatches, n_expert)
            a = idx[n_expert * minibatches :].reshape(minibatches, n_agent)
            idx = np.concatenate([e, a], axis=1).ravel()
        batch = t.batch(idx)
        return batch._replace(n_expert=n_expert)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "intervener", "_demonstrations", "_rng"]

    # -- rollouts ---------------------------------------------------------------------------------
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        action, buffer_action = super()._sample_action(
            learning_starts if self.random_warmup else 0, action_noise, n_envs
        )
        self._intervening = False
        if self.intervener is not None:
            assert self._last_obs is not None
            taken = self.intervener.act(np.asarray(self._last_obs)[0], action[0])
            if taken is not None:
                low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
                action = np.clip(np.asarray(taken, dtype=np.float32), low, high)[None]
                buffer_action = self.policy.scale_action(action)
                self._intervening = True
                self.intervened_steps += 1
        return action, buffer_action

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        replay_buffer.route_to_expert = self._intervening
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        replay_buffer.route_to_expert = False
        if self.intervener is not None and dones[0]:
            self.intervener.reset(np.asarray(new_obs)[0])

    def _setup_learn(
        self, total_timesteps, callback=None, reset_num_timesteps=True, tb_log_name="run", progress_bar=False
    ) -> Any:
        result = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._before_rollouts()
        if self.intervener is not None and self._last_obs is not None:
            self.intervener.reset(np.asarray(self._last_obs)[0])
        return result

    def _before_rollouts(self) -> None:
        """Work due once the logger exists and before the first step (CoL pre-trains here)."""


class ModeSwitchOnce:
    """A policy mixin: ``set_training_mode`` returns at once when the mode is unchanged.

    SB3 calls it on every ``predict``; walking the modules each time cost a quarter of a rollout
    step here. These networks have no dropout or batch norm, so the mode is bookkeeping.
    """

    def set_training_mode(self, mode: bool) -> None:
        """Set the networks' mode (a no-op when already in it)."""
        if getattr(self, "_mode", None) is not mode:
            super().set_training_mode(mode)  # type: ignore[misc]
            self._mode = mode


def frozen_forward(module: th.nn.Module, params: list[th.Tensor], *args: Any) -> Any:
    """``module(*args)`` without recording gradients for ``params`` (gradients still reach the inputs)."""
    for p in params:
        p.requires_grad_(False)
    try:
        return module(*args)
    finally:
        for p in params:
            p.requires_grad_(True)
