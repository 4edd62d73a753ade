"""The two memories of Cycle-of-Learning and the batches drawn from them.

One float32 table holds every transition as a row ``[obs, action, reward, next_obs, terminated]``:
rows ``[0, expert_capacity)`` are the **expert** memory (the demonstrations, kept for good, then
the transitions of interventions, which cycle only over the rows after the demonstrations), and
rows ``[expert_capacity, expert_capacity + buffer_size)`` the **agent** memory, first in, first
out. A batch is one gather from that table and a zero-copy ``torch.from_numpy``: expert rows come
first, so the BC loss reads ``batch[:n_expert]``.

Batches hold exactly ``round(expert_fraction * batch_size)`` expert rows (the paper's 128 of 512),
or, with prioritised replay (``col+per``), rows drawn over both memories in proportion to their
priority (:class:`SumTree`), with importance weights.

For n-step returns (DDPGfD's), :meth:`TransitionTable.nstep` follows each sampled row's
trajectory through the rows written after it in the same memory: the next row continues it only
if its observation is exactly the row's next observation (a reset, a hand-back from an intervener,
or the oldest row after the newest in a ring all break that) and the row did not end the episode.

Actions are stored scaled to [-1, 1] (SB3's convention for its off-policy buffers).
:class:`DemoReplayBuffer` is the SB3 ``ReplayBuffer`` that ``collect_rollouts`` fills.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer


class NStep(NamedTuple):
    """What an n-step TD target needs of each row: y = rewards + discounts·(1 − terminated)·Q'(next)."""

    rewards: th.Tensor  # (B, 1) Σ_{j<k} γ^j r_{t+j} over the k ≤ n steps the row's trajectory has left
    next_observations: th.Tensor  # s_{t+k}
    terminated: th.Tensor  # (B, 1) 1.0 where step t+k−1 ended the episode in a terminal state
    discounts: th.Tensor  # (B, 1) γ^k


class Batch(NamedTuple):
    """A training batch; the first ``n_expert`` rows come from the expert memory."""

    observations: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor  # (B, 1)
    next_observations: th.Tensor
    terminated: th.Tensor  # (B, 1) 1.0 where the episode ended in a terminal state (not a time limit)
    n_expert: int
    weights: th.Tensor | None = None  # (B, 1) importance weights of prioritised replay
    indices: np.ndarray | None = None  # rows of the table, for priority updates
    nstep: NStep | None = None  # the rows' n-step returns, where the critic learns from them


class SumTree:
    """Priorities of ``capacity`` rows in a binary sum tree: proportional sampling in O(log n), vectorised."""

    def __init__(self, capacity: int):
        self.size = 1
        while self.size < capacity:
            self.size *= 2
        self.tree = np.zeros(2 * self.size, dtype=np.float64)

    @property
    def total(self) -> float:
        """The sum of all priorities."""
        return float(self.tree[1])

    def set(self, rows: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of ``rows`` (the last write wins for repeated rows)."""
        rows, last = np.unique(rows[::-1], return_index=True)
        self.tree[rows + self.size] = priorities[::-1][last]
        # Every leaf is at the same depth, so each pass refreshes one level, up to the root.
        node = np.unique((rows + self.size) // 2)
        while True:
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
            if node[0] == 1:
                return
            node = np.unique(node // 2)

    def get(self, rows: np.ndarray) -> np.ndarray:
        """The priorities of ``rows``."""
        return self.tree[rows + self.size]

    def find(self, mass: np.ndarray) -> np.ndarray:
        """For each value in [0, total), the row whose cumulative priority interval holds it."""
        node = np.ones(len(mass), dtype=np.int64)
        mass = mass.copy()
        while node[0] < self.size:
            left = 2 * node
            go_right = mass >= self.tree[left]
            mass -= np.where(go_right, self.tree[left], 0.0)
            node = left + go_right
        return node - self.size


class TransitionTable:
    """The expert and agent memories as one table (see the module docstring)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        buffer_size: int,
        expert_capacity: int,
        prioritized: bool = False,
    ):
        self.obs_dim, self.act_dim = obs_dim, act_dim
        o, a = obs_dim, act_dim
        self.cols = {
            "obs": slice(0, o),
            "act": slice(o, o + a),
            "rew": slice(o + a, o + a + 1),
            "next": slice(o + a + 1, 2 * o + a + 1),
            "term": slice(2 * o + a + 1, 2 * o + a + 2),
        }
        self.width = 2 * o + a + 2
        self.expert_capacity, self.buffer_size = expert_capacity, buffer_size
        self.rows = np.zeros((expert_capacity + buffer_size, self.width), dtype=np.float32)
        self.n_demos = 0  # the expert rows that are never overwritten
        self.n_expert = 0
        self.expert_pos = 0  # next intervention row, once the expert memory is full
        self.n_agent = 0
        self.agent_pos = 0
        self.tree = SumTree(len(self.rows)) if prioritized else None
        self.max_priority = 1.0

    # -- writing --------------------------------------------------------------------------------
    def _pack(self, obs, act, rew, next_obs, term) -> np.ndarray:
        n = len(obs)
        block = np.empty((n, self.width), dtype=np.float32)
        block[:, self.cols["obs"]] = np.asarray(obs, dtype=np.float32).reshape(n, -1)
        block[:, self.cols["act"]] = np.asarray(act, dtype=np.float32).reshape(n, -1)
        block[:, self.cols["rew"]] = np.asarray(rew, dtype=np.float32).reshape(n, 1)
        block[:, self.cols["next"]] = np.asarray(next_obs, dtype=np.float32).reshape(n, -1)
        block[:, self.cols["term"]] = np.asarray(term, dtype=np.float32).reshape(n, 1)
        return block

    def _new_priorities(self, rows: np.ndarray) -> None:
        if self.tree is not None:
            self.tree.set(rows, np.full(len(rows), self.max_priority))

    def add_demonstrations(self, obs, act, rew, next_obs, term) -> None:
        """Append demonstrations to the expert memory, kept for good (actions already scaled)."""
        block = self._pack(obs, act, rew, next_obs, term)
        if self.n_expert + len(block) > self.expert_capacity:
            raise ValueError(
                f"{len(block)} demonstration steps do not fit the expert memory "
                f"({self.expert_capacity - self.n_expert} rows left)"
            )
        rows = np.arange(self.n_expert, self.n_expert + len(block))
        self.rows[rows] = block
        self.n_expert += len(block)
        self.n_demos = self.n_expert
        self.expert_pos = self.n_expert
        self._new_priorities(rows)

    def add_expert(self, obs, act, rew, next_obs, term) -> None:
        """One intervention transition; once the expert memory is full it replaces the oldest one."""
        if self.n_expert < self.expert_capacity:
            row = self.n_expert
            self.n_expert += 1
        else:
            if self.expert_capacity == self.n_demos:
                raise ValueError("the expert memory has no room for interventions (intervention_capacity 0)")
            row = self.expert_pos
        self.expert_pos = row + 1 if row + 1 < self.expert_capacity else self.n_demos
        self.rows[row] = self._pack(obs, act, rew, next_obs, term)[0]
        self._new_priorities(np.array([row]))

    def add_agent(self, obs, act, rew, next_obs, term) -> None:
        """One agent transition into the FIFO agent memory."""
        row = self.expert_capacity + self.agent_pos
        self.rows[row] = self._pack(obs, act, rew, next_obs, term)[0]
        self.agent_pos = (self.agent_pos + 1) % self.buffer_size
        self.n_agent = min(self.n_agent + 1, self.buffer_size)
        self._new_priorities(np.array([row]))

    # -- sampling ---------------------------------------------------------------------------------
    def split(self, n_expert: int, batch_size: int) -> tuple[int, int]:
        """Expert and agent rows of a batch: ``n_expert`` from the expert memory unless either is empty."""
        if self.n_agent == 0:
            return batch_size, 0
        if self.n_expert == 0:
            return 0, batch_size
        return n_expert, batch_size - n_expert

    def sample_rows(self, rng: np.random.Generator, n_expert: int, n_agent: int) -> np.ndarray:
        """Row indices with exactly ``n_expert`` expert rows (uniform, with replacement) first."""
        if n_expert and not self.n_expert:
            raise ValueError("the expert memory is empty")
        if n_agent and not self.n_agent:
            raise ValueError("the agent memory is empty")
        idx = np.empty(n_expert + n_agent, dtype=np.int64)
        idx[:n_expert] = rng.integers(0, self.n_expert, n_expert)
        idx[n_expert:] = self.expert_capacity + rng.integers(0, self.n_agent, n_agent)
        return idx

    def sample_prioritized(
        self, rng: np.random.Generator, batch_size: int, beta: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rows drawn in proportion to priority (stratified), sorted so expert rows come first; weights."""
        assert self.tree is not None
        total = self.tree.total
        bounds = np.linspace(0.0, total, batch_size + 1)
        mass = rng.uniform(bounds[:-1], bounds[1:])
        idx = np.sort(self.tree.find(np.minimum(mass, np.nextafter(total, 0))))
        p = self.tree.get(idx) / total
        n = self.n_expert + self.n_agent
        w = (n * p) ** (-beta)
        return idx, (w / w.max()).astype(np.float32)

    def batch(self, idx: np.ndarray, weights: np.ndarray | None = None) -> Batch:
        """The rows ``idx`` as tensors that share the gathered block's memory."""
        block = th.from_numpy(self.rows[idx])
        c = self.cols
        return Batch(
            observations=block[:, c["obs"]],
            actions=block[:, c["act"]],
            rewards=block[:, c["rew"]],
            next_observations=block[:, c["next"]],
            terminated=block[:, c["term"]],
            n_expert=int((idx < self.expert_capacity).sum()),
            weights=None if weights is None else th.from_numpy(weights).unsqueeze(1),
            indices=idx,
        )

    def nstep(self, idx: np.ndarray, n: int, gamma: float) -> NStep:
        """The n-step returns of rows ``idx``: up to ``n`` steps of their trajectory, fewer at its end."""
        demo, expert = idx < self.n_demos, idx < self.expert_capacity
        # Each memory is a ring: its first row, its capacity and its next write position.
        base = np.where(demo, 0, np.where(expert, self.n_demos, self.expert_capacity))
        cap = np.where(
            demo, self.n_demos, np.where(expert, self.expert_capacity - self.n_demos, self.buffer_size)
        )
        cap = np.maximum(cap, 1)
        head = np.where(demo, 0, np.where(expert, self.expert_pos - self.n_demos, self.agent_pos))
        pos = idx - base
        written_after = (head - 1 - pos) % cap  # rows written after this one, still in its memory
        j = np.arange(n)
        block = self.rows[base[:, None] + (pos[:, None] + j) % cap[:, None]]  # (B, n, width)
        c = self.cols
        follows = np.all(block[:, 1:, c["obs"]] == block[:, :-1, c["next"]], axis=2)
        follows &= block[:, :-1, c["term"].start] == 0.0
        alive = j[None, :] <= written_after[:, None]
        alive[:, 1:] &= follows
        alive = np.logical_and.accumulate(alive, axis=1)
        k = alive.sum(axis=1)  # >= 1: the row itself
        rewards = (block[:, :, c["rew"].start] * alive * (gamma**j)).sum(axis=1, dtype=np.float32)
        last = block[np.arange(len(idx)), k - 1]
        return NStep(
            rewards=th.from_numpy(rewards.astype(np.float32)).unsqueeze(1),
            next_observations=th.from_numpy(np.ascontiguousarray(last[:, c["next"]])),
            terminated=th.from_numpy(np.ascontiguousarray(last[:, c["term"]])),
            discounts=th.from_numpy((gamma**k).astype(np.float32)).unsqueeze(1),
        )

    def update_priorities(self, idx: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities for sampled rows (``|TD error| + eps``, already raised to alpha)."""
        assert self.tree is not None
        self.tree.set(idx, priorities)
        self.max_priority = max(self.max_priority, float(priorities.max()))

    # -- persistence ------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Arrays to save for a resumable run (only the filled rows)."""
        s = {
            "expert": self.rows[: self.n_expert],
            "agent": self.rows[self.expert_capacity : self.expert_capacity + self.n_agent],
            "counters": np.array(
                [self.n_demos, self.n_expert, self.expert_pos, self.n_agent, self.agent_pos]
            ),
            "max_priority": np.array([self.max_priority]),
        }
        if self.tree is not None:
            s["tree"] = self.tree.tree
        return s

    def load_state(self, s: dict[str, np.ndarray]) -> None:
        """Restore what :meth:`state` saved."""
        self.n_demos, self.n_expert, self.expert_pos, self.n_agent, self.agent_pos = (
            int(v) for v in s["counters"]
        )
        self.rows[: self.n_expert] = s["expert"]
        self.rows[self.expert_capacity : self.expert_capacity + self.n_agent] = s["agent"]
        self.max_priority = float(s["max_priority"][0])
        if self.tree is not None and "tree" in s:
            self.tree.tree[:] = s["tree"]


class DemoReplayBuffer(ReplayBuffer):
    """SB3's replay buffer interface over a :class:`TransitionTable`.

    ``collect_rollouts`` calls :meth:`add` for every environment step; steps an intervener took
    over are routed to the expert memory (``route_to_expert``), the rest to the agent memory.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "cpu",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        expert_capacity: int = 0,
        prioritized: bool = False,
    ):
        # BaseBuffer's bookkeeping only: SB3's own arrays would duplicate the table.
        super(ReplayBuffer, self).__init__(
            buffer_size, observation_space, action_space, device, n_envs=n_envs
        )
        if n_envs != 1:
            raise ValueError("Cycle-of-Learning trains on one environment")
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.table = TransitionTable(
            int(np.prod(observation_space.shape)),
            int(np.prod(action_space.shape)),
            buffer_size,
            expert_capacity,
            prioritized,
        )
        self.route_to_expert = False

    def add(self, obs, next_obs, action, reward, done, infos: list[dict[str, Any]]) -> None:
        """Store one step (SB3 calls this with a leading env axis of 1)."""
        terminated = bool(done[0]) and not (
            self.handle_timeout_termination and infos[0].get("TimeLimit.truncated", False)
        )
        add = self.table.add_expert if self.route_to_expert else self.table.add_agent
        add(obs, action, reward, next_obs, np.array([terminated]))
        self.pos, self.full = self.table.agent_pos, self.table.n_agent == self.buffer_size

    def size(self) -> int:
        """Agent transitions stored."""
        return self.table.n_agent

    def sample(self, batch_size: int, env=None) -> Batch:  # type: ignore[override]
        """A uniform batch of agent rows (SB3's interface; training uses the table directly)."""
        idx = self.table.sample_rows(np.random.default_rng(), 0, batch_size)
        return self.table.batch(idx)
