"""Potential-based reward shaping in training: a pending shot is worth something before it is reloaded.

Ng, Harada & Russell (1999): adding ``F = gamma * Phi(s') - Phi(s)`` to every reward leaves the
optimal policies of the task unchanged, for any function ``Phi`` of the state, as long as a
terminal state is worth 0. :class:`PendingShotShaping` uses ``Phi(s) = weight`` when a shot was
fired since the last reload (the observation's last value) and 0 otherwise. What it teaches is
when to reload: the kill-box pays +1 for a reload after a shot and charges 2 for one with nothing
fired, and ``reload-on-forward`` demands a reload before every forward start, so a shot kept
unreloaded until the next forward start (or the next shot) pays for the reload the rule forces
there, where reloading at once after the kill leaves the forward start an idle reload
(``tools/rule_keeping_hunters.py``: ``reload=deferred``). The arena pays that difference many
decisions later; with the potential the reload at once costs ``weight`` at the decision it is
taken, and keeping the shot costs only ``(1 - gamma) * weight`` a decision. The returns that are
evaluated, selected on and reported are the arena's own.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class PendingShotShaping(gym.Wrapper):
    """Adds ``gamma * Phi(s') - Phi(s)`` to each reward, ``Phi`` = ``weight`` x (a shot fired since the last
    reload); ``Phi`` of a terminal state is 0. ``info["shaping"]`` is what was added at the step.

    Wraps a kill-box whose observation is the policy's window (its last row is the decision's
    observation, whose last value is the shot-since-reload flag).
    """

    def __init__(self, env: gym.Env, weight: float, gamma: float):
        super().__init__(env)
        self.weight = weight
        self.gamma = gamma
        self.potential = 0.0

    def _potential(self, obs: np.ndarray) -> float:
        return self.weight * float(obs[-1][-1] > 0.5)

    def reset(self, **kwargs):
        """Start an episode; the first state's potential is read from its observation."""
        obs, info = self.env.reset(**kwargs)
        self.potential = self._potential(obs)
        return obs, info

    def step(self, action):
        """Step the arena and add the shaping term to its reward."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        after = 0.0 if terminated else self._potential(obs)
        shaping = self.gamma * after - self.potential
        self.potential = after
        info["shaping"] = shaping
        return obs, float(reward) + shaping, terminated, truncated, info
