"""A rollout buffer that hands a sequence policy its minibatches as runs of consecutive decisions.

SB3's :class:`~stable_baselines3.common.buffers.RolloutBuffer` draws each minibatch as
``batch_size`` decisions at random, so a ``gpt2`` policy re-reads, for each of them, a window of
``frames`` observations that it shares with its neighbours but for one. :class:`RunsRolloutBuffer`
draws ``batch_size // run_steps`` runs of ``run_steps`` consecutive decisions of one arena
instead (in a seeded random order, every decision once per epoch, as SB3's) and gives their
windows the shape ``(runs, run_steps, frames, obs_dim)``: the policy's base
(:meth:`opfor.policies.networks.GPT2Base.forward`) then reads each run in one causal pass, about
``1 + (frames - 1) / run_steps`` observations a decision, with exactly the features it acts on.
Everything else in a minibatch (actions, old values and log-probabilities, advantages, returns)
is SB3's, flat, in the same order.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.type_aliases import RolloutBufferSamples


class RunsRolloutBuffer(RolloutBuffer):
    """SB3's rollout buffer whose minibatches are runs of ``run_steps`` consecutive decisions."""

    def __init__(self, *args: Any, run_steps: int = 32, **kwargs: Any):
        super().__init__(*args, **kwargs)
        # Runs tile each arena's rollout: the largest length up to run_steps that divides it.
        self.run_steps = max(
            d for d in range(1, min(run_steps, self.buffer_size) + 1) if self.buffer_size % d == 0
        )

    def get(self, batch_size: int | None = None) -> Generator[RolloutBufferSamples, None, None]:
        """Minibatches of ``batch_size // run_steps`` runs (all of them when ``batch_size`` is None)."""
        assert self.full, "the rollout buffer is not full"
        if not self.generator_ready:
            for name in ("observations", "actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        # After swap_and_flatten, row env * buffer_size + t is arena env's decision t.
        n = self.run_steps
        runs = np.random.permutation(self.n_envs * (self.buffer_size // n))
        per_batch = len(runs) if batch_size is None else max(1, batch_size // n)
        for i in range(0, len(runs), per_batch):
            starts = runs[i : i + per_batch] * n
            samples = self._get_samples((starts[:, None] + np.arange(n)[None, :]).ravel())
            windows = samples.observations.reshape(len(starts), n, *self.obs_shape)
            yield samples._replace(observations=windows)
