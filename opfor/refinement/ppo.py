"""PPO for refining a cloned policy: SB3's PPO with a critic warm-up and interleaved behavior cloning.

:class:`RefinePPO` extends ``PPO.train`` at its two ends and leaves SB3's update itself alone:

- **Critic warm-up.** While ``num_timesteps <= critic_warmup_steps`` an update trains only the
  value head (``mlp_extractor.value_net`` + ``value_net``) on the rollout's TD(lambda) returns,
  with the shared base frozen. The clone's value head was fitted to the *state machine's*
  returns; the policy's own returns differ, and with a shared base PPO's value-loss gradient and
  the advantages of a wrong critic both act on the features the actions are read from.
- **Behavior cloning** (:class:`BCRegulariser`). After each PPO update, minibatches of the
  recorded dataset take cloning's own loss (:func:`opfor.clone.batch_loss`, cross-entropy over the
  same windows and positions as ``opfor clone``) with a separate Adam whose learning rate is
  ``strength`` times PPO's, ``strength`` falling linearly to 0 over ``anneal_steps``. This is
  ML-Agents' BC module (``behavioral_cloning: strength, steps``): interleaved offline and online
  updates, which the paper names as the cure for PPO forgetting what was cloned.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F

from opfor.arena import ACTIONS
from opfor.clone import Batch, WindowSource, batch_loss, epoch_batches
from opfor.policies import OpforPolicy
from opfor.policies.networks import GPT2Base
from opfor.refinement.config import BCConfig
from opfor.refinement.runs import RunsRolloutBuffer


def bc_rows(source: WindowSource, rows: np.ndarray, actions: list[str], context: int = 0) -> np.ndarray:
    """The ``rows`` whose behavior action is one of ``actions``, and those ``context`` steps either side.

    The neighbours teach what the behavior did around the habit (the turn before a reload, the
    step forward after it), so that BC on a few actions does not make them the answer everywhere.
    """
    picked = rows[np.isin(source.actions[rows], [ACTIONS.index(name) for name in actions])]
    if context == 0 or len(picked) == 0:
        return picked
    near = (picked[:, None] + np.arange(-context, context + 1)[None, :]).ravel()
    owner = np.repeat(picked, 2 * context + 1)
    inside = (near >= 0) & (near < len(source.first))
    near, owner = near[inside], owner[inside]
    near = near[source.first[near] == source.first[owner]]  # the same episode only
    return np.intersect1d(near, rows)


class BCRegulariser:
    """Cloning's loss on a dataset, applied in steps between PPO updates with an annealed strength."""

    def __init__(
        self,
        policy: OpforPolicy,
        source: WindowSource,
        train_rows: np.ndarray,
        config: BCConfig,
        base_lr: float,
        batches_per_update: int,
        seed: int,
    ):
        self.policy = policy
        self.source = source
        self.train_rows = train_rows
        self.config = config
        self.base_lr = base_lr
        self.batches_per_update = batches_per_update
        self.seed = seed
        self.sequence = policy.policy_config.kind == "gpt2"
        self.boost = 0.0  # set by the retention gate while a requirement fails
        self.epoch = 0
        self._batches: Iterator[Batch] = iter(())
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=base_lr, eps=1e-5)

    def strength(self, timesteps: int) -> float:
        """The strength after ``timesteps`` decisions: annealed linearly, never below the gate's boost."""
        s = self.config.strength
        if self.config.anneal_steps > 0:
            s *= max(0.0, 1.0 - timesteps / self.config.anneal_steps)
        return max(s, self.boost)

    def _next_batch(self) -> Batch:
        for batch in self._batches:
            return batch
        # A new pass over the train episodes, in the order cloning's epoch ``epoch`` would take.
        rng = np.random.default_rng([self.seed, 0xBC, self.epoch])
        self.epoch += 1
        self._batches = epoch_batches(
            self.source, self.train_rows, self.sequence, self.config.batch_size, rng
        )
        return next(self._batches)

    def update(self, timesteps: int, max_grad_norm: float) -> dict[str, float]:
        """BC steps after one PPO update; the mean loss and accuracy, or {} when the strength is 0."""
        strength = self.strength(timesteps)
        if strength <= 0.0:
            return {"strength": 0.0}
        for group in self.optimizer.param_groups:
            group["lr"] = strength * self.base_lr
        self.policy.set_training_mode(True)
        losses, correct, samples = [], 0, 0
        for _ in range(self.batches_per_update):
            batch = self._next_batch()
            loss, ce, _vf, hits = batch_loss(self.policy, batch, value_coef=0.0)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), max_grad_norm)
            self.optimizer.step()
            losses.append(ce.item())
            correct += int(hits)
            samples += batch.samples
        self.policy.set_training_mode(False)
        return {"strength": strength, "loss": float(np.mean(losses)), "accuracy": correct / max(1, samples)}

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps: the optimizer, the epoch counter and the boost."""
        return {"optimizer": self.optimizer.state_dict(), "epoch": self.epoch, "boost": self.boost}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (a resumed run starts the next pass over the dataset)."""
        self.optimizer.load_state_dict(state["optimizer"])
        self.epoch, self.boost = int(state["epoch"]), float(state["boost"])


class RefinePPO(PPO):
    """SB3 PPO whose ``train()`` warms the critic up first and interleaves BC steps (module doc).

    The saved zip is a plain PPO zip (``PPO.load`` opens it); the regulariser and the warm-up
    optimizer are not saved with it but in the refinement's checkpoints.
    """

    def __init__(
        self,
        *args: Any,
        critic_warmup_steps: int = 0,
        critic_warmup_lr: float = 1e-3,
        run_steps: int = 0,
        **kwargs: Any,
    ):
        policy_kwargs = kwargs.get("policy_kwargs") or {}
        if policy_kwargs.get("policy_config", {}).get("kind") == "gpt2":
            # SB3's Adam (eps 1e-5), fused: a quarter of the time of its per-tensor loop.
            kwargs["policy_kwargs"] = {"optimizer_kwargs": {"eps": 1e-5, "fused": True}, **policy_kwargs}
            if run_steps > 0:
                # Minibatches of runs of consecutive decisions, one causal pass each (opfor.refinement.runs).
                kwargs["rollout_buffer_class"] = RunsRolloutBuffer
                kwargs["rollout_buffer_kwargs"] = {"run_steps": run_steps}
        super().__init__(*args, **kwargs)
        self.critic_warmup_steps = critic_warmup_steps
        self.bc: BCRegulariser | None = None
        self.constraint = None  # opfor.refinement.constraint.RetentionConstraint, driven by the loop
        params = [*self.policy.mlp_extractor.value_net.parameters(), *self.policy.value_net.parameters()]
        self.critic_optimizer = torch.optim.Adam(params, lr=critic_warmup_lr, eps=1e-5)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "bc", "critic_optimizer", "constraint"]

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> bool:
        """SB3's rollout; a gpt2 policy keeps each arena's keys and values from decision to decision
        (a KV cache, exact: :meth:`opfor.policies.networks.GPT2Base.streaming`)."""
        base = self.policy.features_extractor
        if not isinstance(base, GPT2Base):
            return super().collect_rollouts(*args, **kwargs)
        with base.streaming():
            return super().collect_rollouts(*args, **kwargs)

    @property
    def warming_up(self) -> bool:
        """Whether the update after the rollout just collected trains the critic only."""
        return self.num_timesteps <= self.critic_warmup_steps

    def train(self) -> None:
        """One update: the critic alone during the warm-up, else PPO's; then the BC steps."""
        if self.warming_up:
            self._train_critic()
            self.logger.record("train/critic_warmup", 1)
            return
        if self.constraint is not None:
            with self.constraint.expected_cost_in_loss(self):
                super().train()
        else:
            super().train()
        self.logger.record("train/critic_warmup", 0)
        if self.bc is not None:
            stats = self.bc.update(self.num_timesteps, self.max_grad_norm)
            for key, value in stats.items():
                self.logger.record(f"bc/{key}", value)
        if self.constraint is not None:
            lr = self.policy.optimizer.param_groups[0]["lr"]
            for key, value in self.constraint.correct(self.policy, lr, self.max_grad_norm).items():
                self.logger.record(f"constraint/correction_{key}", value)

    def _train_critic(self) -> None:
        self.policy.set_training_mode(True)
        losses = []
        for _ in range(self.n_epochs):
            for data in self.rollout_buffer.get(self.batch_size):
                with torch.no_grad():
                    features = self.policy.extract_features(data.observations)
                values = self.policy.value_net(self.policy.mlp_extractor.forward_critic(features)).flatten()
                loss = F.mse_loss(values, data.returns)
                self.critic_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.critic_optimizer.step()
                losses.append(loss.item())
            self._n_updates += 1
        self.policy.set_training_mode(False)
        ev = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())
        self.logger.record("train/value_loss", float(np.mean(losses)))
        self.logger.record("train/explained_variance", ev)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
