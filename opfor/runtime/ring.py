"""Per-agent history windows in ring buffers: one row written per agent per decision, nothing shifted."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _push_gather(ring, head, agents, observations, out):  # pragma: no cover - compiled
    frames = ring.shape[1]
    for j in range(agents.shape[0]):
        a = agents[j]
        h = head[a]
        ring[a, h] = observations[j]
        h += 1
        if h == frames:
            h = 0
        head[a] = h
        _gather_one(ring, h, a, out, j)


@njit(cache=True)
def _gather_one(ring, h, a, out, j):  # pragma: no cover - compiled
    # Oldest first: the rows from the write position on, then the ones before it.
    frames = ring.shape[1]
    out[j, : frames - h] = ring[a, h:]
    out[j, frames - h :] = ring[a, :h]


@njit(cache=True)
def _gather(ring, head, agents, out):  # pragma: no cover - compiled
    for j in range(agents.shape[0]):
        _gather_one(ring, head[agents[j]], agents[j], out, j)


@njit(cache=True)
def _write(ring, head, agents, rows):  # pragma: no cover - compiled
    frames = ring.shape[1]
    for j in range(agents.shape[0]):
        a = agents[j]
        h = head[a]
        ring[a, h] = rows[j]
        head[a] = 0 if h + 1 == frames else h + 1


class HistoryRing:
    """The windows of up to ``capacity`` agents, each the last ``frames`` observations of its episode.

    The window rule is :mod:`opfor.policies.history`'s: oldest observation first, the current
    one last, zeros in the slots before the episode's first observation (``fill``: another row
    there, e.g. what a frame encoder makes of a zero observation). Agent ``a``'s ring is
    ``ring[a]``; ``head[a]`` is the row its next observation overwrites (the oldest one).
    """

    def __init__(self, capacity: int, frames: int, obs_dim: int, fill: np.ndarray | None = None):
        if capacity < 1 or frames < 1 or obs_dim < 1:
            raise ValueError(f"capacity, frames, obs_dim must be positive, got {capacity, frames, obs_dim}")
        self.frames = frames
        self.obs_dim = obs_dim
        self.fill = np.zeros(obs_dim, np.float32) if fill is None else np.asarray(fill, np.float32)
        self.ring = np.empty((capacity, frames, obs_dim), np.float32)
        self.ring[:] = self.fill
        self.head = np.zeros(capacity, np.int64)

    @property
    def capacity(self) -> int:
        """How many agents the ring holds."""
        return self.ring.shape[0]

    def reset(self, agent: int) -> None:
        """Start agent ``agent``'s episode: its next observation is the first of its window."""
        self.ring[agent] = self.fill
        self.head[agent] = 0

    def push(self, agents: np.ndarray, observations: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Add each agent's observation, and write its window into ``out[j]``; returns ``out[:n]``.

        ``agents`` are distinct int64 ids, ``observations`` float32 ``(n, obs_dim)``, ``out`` float32
        ``(>= n, frames, obs_dim)``.
        """
        n = len(agents)
        _push_gather(self.ring, self.head, agents, observations, out)
        return out[:n]

    def write(self, agents: np.ndarray, rows: np.ndarray) -> None:
        """Add each agent's row ``(n, obs_dim)`` to its window, gathering nothing."""
        _write(self.ring, self.head, agents, rows)

    def gather(self, agents: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Each agent's current window into ``out[j]``, nothing written; returns ``out[:n]``."""
        _gather(self.ring, self.head, agents, out)
        return out[: len(agents)]
