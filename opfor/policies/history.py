"""The one history mechanism: what a policy sees is a window of the last ``frames`` observations.

Every policy kind acts on a window ``(frames, obs_dim)``, oldest observation first, the
current one last (``mlp`` is the window of length 1). **Padding rule:** at the start of an
episode the slots before its first observation hold zeros. A kill-box observation is never all
zeros (each ray's one-hot has exactly one 1), so a zero row says "before the episode began"
without a separate mask, and a window never reaches into another episode.

The rule is written twice, for the two ways windows are made, and a test holds them equal:

- online, step by step: :class:`History` (used by :class:`HistoryWrapper`, which PPO
  refinement, ``opfor eval``, inspection and the ONNX check all go through);
- offline, from recorded rows: :func:`gather_windows` (cloning and dataset-based metrics).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def window_space(obs_space: spaces.Box, frames: int) -> spaces.Box:
    """The policy's observation space: ``frames`` copies of ``obs_space`` stacked, zeros allowed."""
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    low = np.minimum(np.broadcast_to(obs_space.low, obs_space.shape), 0.0)
    high = np.maximum(np.broadcast_to(obs_space.high, obs_space.shape), 0.0)
    return spaces.Box(
        np.repeat(low[None], frames, axis=0).astype(np.float32),
        np.repeat(high[None], frames, axis=0).astype(np.float32),
        (frames, *obs_space.shape),
        np.float32,
    )


class History:
    """The window of one running episode: ``reset(first_obs)``, then ``push(obs)`` each step."""

    def __init__(self, frames: int, obs_dim: int):
        self.frames = frames
        self.window = np.zeros((frames, obs_dim), np.float32)

    def reset(self, obs: np.ndarray) -> np.ndarray:
        """Start an episode at ``obs``: zeros before it. Returns the window (a copy)."""
        self.window[:] = 0.0
        self.window[-1] = obs
        return self.window.copy()

    def push(self, obs: np.ndarray) -> np.ndarray:
        """Add the next observation of the episode; returns the window (a copy)."""
        self.window[:-1] = self.window[1:]
        self.window[-1] = obs
        return self.window.copy()


def window_rows(rows: np.ndarray, first_rows: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Row indices ``(B, frames)`` of the windows ending at ``rows``, and which of them are real.

    ``first_rows[b]`` is the row of the first step of ``rows[b]``'s episode; slots before it are
    padding (their index is clamped to a valid row and ``valid`` is False).
    """
    idx = rows[:, None] + np.arange(1 - frames, 1)[None, :]
    valid = idx >= first_rows[:, None]
    return np.where(valid, idx, rows[:, None]), valid


def gather_windows(obs: np.ndarray, rows: np.ndarray, first_rows: np.ndarray, frames: int) -> np.ndarray:
    """The windows ``(B, frames, D)`` ending at ``rows`` of one shard's (memory-mapped) ``obs``."""
    idx, valid = window_rows(rows, first_rows, frames)
    out = np.asarray(obs[idx.ravel()], dtype=np.float32).reshape(len(rows), frames, obs.shape[1])
    out[~valid] = 0.0
    return out


class HistoryWrapper(gym.Wrapper):
    """A gymnasium wrapper whose observation is the :class:`History` window of the wrapped env."""

    def __init__(self, env: gym.Env, frames: int):
        super().__init__(env)
        if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
            raise ValueError(
                f"HistoryWrapper needs a flat Box observation space, got {env.observation_space}"
            )
        self.frames = frames
        self.observation_space = window_space(env.observation_space, frames)
        self.history = History(frames, env.observation_space.shape[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env and the window."""
        obs, info = self.env.reset(seed=seed, options=options)
        return self.history.reset(obs), info

    def step(self, action):
        """Step the env and push its observation into the window."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.history.push(obs), reward, terminated, truncated, info
