"""Traces: what an agent did at every decision of a rollout, beside what the authored behavior would do.

A :class:`Trace` holds numpy columns over all decisions of all episodes (episode ``k`` spans
``starts[k]:starts[k + 1]``): the action taken, the percepts of the observation it was decided
on, the events of that decision (kill, friendly kill, miss, ...), its reward, and the **shadow**:
the authored behavior, fed the very same percepts at every decision, with its own state evolving
along the agent's trajectory -- the action it would have taken (``shadow``) and the state it is
in (``label``). Rules, agreement and fingerprints are all computed from these columns.

:class:`TraceRecorder` records one while :func:`opfor.evaluate.rollout` drives it (it is an
Agent itself, wrapping the agent under test), so a trace lines up with ``opfor run`` and
``opfor eval`` on the same seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from opfor.arena import ArenaConfig, KillBoxEnv
from opfor.arena.killbox import (
    EVENT_BAD_RELOAD,
    EVENT_DRY_FIRE,
    EVENT_FRIENDLY_KILL,
    EVENT_KILL,
    EVENT_MISS,
    EVENT_RELOAD,
    EVENT_WALL_HIT,
)
from opfor.behavior import Behavior
from opfor.evaluate import Agent, EpisodeResult, rollout
from opfor.retention.lang import ACTION, CONDITION, NUMBER, STATE

# Event flags a rule may read: what happened during the decision (the action's consequence).
EVENTS: dict[str, int] = {
    "kill": EVENT_KILL,
    "friendly_kill": EVENT_FRIENDLY_KILL,
    "miss": EVENT_MISS,
    "dry_fire": EVENT_DRY_FIRE,
    "reload_with_shots": EVENT_RELOAD,
    "reload_without_shots": EVENT_BAD_RELOAD,
    "wall_hit": EVENT_WALL_HIT,
}
# Per-decision columns other than percepts and events, with their rule-language types.
BUILTIN_COLUMNS: dict[str, str] = {
    "action": ACTION,
    "shadow": ACTION,
    "label": STATE,
    "reward": NUMBER,
    "step": NUMBER,
    "first": CONDITION,
    "last": CONDITION,
}
# Per-episode totals a per_episode rule may read (the fields of EpisodeResult that are counts).
EPISODE_TOTALS: tuple[str, ...] = (
    "steps",
    "episode_return",
    "kills",
    "friendly_kills",
    "misses",
    "dry_fires",
    "wall_hits",
    "reloads",
)


def step_columns(percept_names: tuple[str, ...]) -> dict[str, str]:
    """Every per-decision name of a trace and its type (built-ins win over a same-named percept)."""
    return {
        **{p: NUMBER for p in percept_names},
        **{e: CONDITION for e in EVENTS},
        **BUILTIN_COLUMNS,
    }


@dataclass(eq=False)
class Trace:
    """All decisions of a rollout as columns; see the module docstring."""

    actions: np.ndarray
    shadow: np.ndarray
    labels: np.ndarray
    percepts: np.ndarray
    events: np.ndarray
    rewards: np.ndarray
    starts: np.ndarray
    episodes: list[EpisodeResult]
    percept_names: tuple[str, ...]
    action_names: tuple[str, ...]
    label_names: tuple[str, ...]
    own_labels: np.ndarray | None = None
    own_label_names: tuple[str, ...] = ()
    _columns: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        """How many episodes the trace holds."""
        return len(self.starts) - 1

    @cached_property
    def lengths(self) -> np.ndarray:
        """Decisions per episode."""
        return np.diff(self.starts)

    @cached_property
    def episode_index(self) -> np.ndarray:
        """The episode of each decision."""
        return np.repeat(np.arange(self.num_episodes), self.lengths)

    @cached_property
    def step_index(self) -> np.ndarray:
        """Each decision's index within its episode."""
        return np.arange(len(self)) - self.starts[self.episode_index]

    @cached_property
    def _first_row(self) -> np.ndarray:
        return self.starts[:-1][self.episode_index]

    @cached_property
    def _end_row(self) -> np.ndarray:  # one past the last decision of each decision's episode
        return self.starts[1:][self.episode_index]

    def first_mask(self) -> np.ndarray:
        """True at the first decision of each episode."""
        return self.step_index == 0

    def column(self, name: str) -> np.ndarray:
        """The per-decision column a rule name reads."""
        col = self._columns.get(name)
        if col is None:
            col = self._columns[name] = self._make_column(name)
        return col

    def _make_column(self, name: str) -> np.ndarray:
        if name == "action":
            return self.actions
        if name == "shadow":
            return self.shadow
        if name == "label":
            return self.labels
        if name == "reward":
            return self.rewards
        if name == "step":
            return self.step_index.astype(float)
        if name == "first":
            return self.first_mask()
        if name == "last":
            return self.step_index == self.lengths[self.episode_index] - 1
        if name in EVENTS:
            return (self.events & EVENTS[name]) != 0
        return self.percepts[:, self.percept_names.index(name)]

    def shift(self, x: Any, k: int, fill: Any) -> np.ndarray:
        """``x`` from ``k`` decisions later (``k < 0``: earlier), ``fill`` across an episode's edge."""
        x = np.broadcast_to(x, (len(self),))
        src = np.arange(len(self)) + k
        ok = (src >= self._first_row) & (src < self._end_row)
        dtype = np.result_type(x.dtype, np.asarray(fill).dtype)
        out = np.full(len(self), fill, dtype=dtype)
        out[ok] = x[src[ok]]
        return out

    def window_count(self, c: Any, lo: int, hi: int) -> np.ndarray:
        """How often ``c`` holds at decisions ``t+lo .. t+hi`` of each decision's episode."""
        c = np.broadcast_to(c, (len(self),))
        csum = np.concatenate(([0], np.cumsum(c, dtype=np.int64)))
        idx = np.arange(len(self))
        a = np.maximum(idx + lo, self._first_row)
        b = np.minimum(idx + hi + 1, self._end_row)
        return csum[b] - csum[a]

    def episode_total(self, name: str) -> np.ndarray:
        """One episode statistic (kills, episode_return, ...) per episode."""
        return np.array([getattr(ep, name) for ep in self.episodes], dtype=float)

    def aggregate(self, how: str, x: np.ndarray) -> np.ndarray:
        """``count``/``rate``/``any``/``all``/``sum``/``mean``/``min``/``max`` of ``x`` per episode."""
        at = self.starts[:-1]
        if how in ("count", "rate"):
            count = np.add.reduceat(x.astype(np.int64), at)
            return count / self.lengths if how == "rate" else count.astype(float)
        if how == "any":
            return np.logical_or.reduceat(x, at)
        if how == "all":
            return np.logical_and.reduceat(x, at)
        x = x.astype(float)
        ok = ~np.isnan(x)  # "nothing" (prev() at an episode's start) is left out
        if how == "sum":
            return np.add.reduceat(np.where(ok, x, 0.0), at)
        if how == "mean":
            n = np.add.reduceat(ok.astype(np.int64), at)
            s = np.add.reduceat(np.where(ok, x, 0.0), at)
            return np.where(n > 0, s / np.maximum(n, 1), np.nan)
        if how == "min":
            return np.fmin.reduceat(x, at)
        if how == "max":
            return np.fmax.reduceat(x, at)
        raise ValueError(f"unknown aggregate {how}")

    def episode_slice(self, k: int) -> slice:
        """The rows of episode ``k``."""
        return slice(int(self.starts[k]), int(self.starts[k + 1]))


class TraceRecorder:
    """An Agent that drives ``agent`` and records its trace, with ``shadow`` run beside it.

    Use it as both the agent and the ``on_step`` hook of :func:`opfor.evaluate.rollout`, then
    call :meth:`trace` with the rollout's results. ``shadow`` must be an instance used by
    nothing else (its state is advanced here); ``own`` is the agent's own behavior when the
    agent is one, to record its own state labels too.
    """

    def __init__(self, agent: Agent, shadow: Behavior, own: Behavior | None = None):
        self.agent, self.shadow, self.own = agent, shadow, own
        self._actions: list[int] = []
        self._shadow: list[int] = []
        self._labels: list[int] = []
        self._own: list[int] = []
        self._percepts: list[list[float]] = []
        self._events: list[int] = []
        self._rewards: list[float] = []
        self._starts: list[int] = []

    def reset(self) -> None:
        """Start an episode for the agent and its shadow."""
        self.agent.reset()
        self.shadow.reset()
        self._starts.append(len(self._actions))

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The agent's action; the shadow decides on the same percepts."""
        action = int(self.agent.act(obs, percepts))
        self._actions.append(action)
        self._shadow.append(self.shadow.act(percepts))
        self._labels.append(self.shadow.label_index)
        if self.own is not None:
            self._own.append(self.own.label_index)
        self._percepts.append(percepts)
        return action

    def on_step(self, env: KillBoxEnv, obs: np.ndarray, action: int, reward: float) -> None:
        """Record the decision's events and reward (the ``on_step`` hook of ``rollout``)."""
        self._events.append(env.last_events)
        self._rewards.append(reward)

    def trace(self, episodes: list[EpisodeResult]) -> Trace:
        """The recorded trace, with ``episodes`` (the rollout's results) as its episode table."""
        n = len(self._actions)
        if len(self._starts) != len(episodes) or len(self._events) != n:
            raise ValueError("the recorder was not driven by one complete rollout")
        vocab = self.shadow.vocabulary
        percepts = np.array(self._percepts, dtype=float).reshape(n, len(vocab.percepts))
        return Trace(
            actions=np.array(self._actions, dtype=np.int64),
            shadow=np.array(self._shadow, dtype=np.int64),
            labels=np.array(self._labels, dtype=np.int64),
            percepts=percepts,
            events=np.array(self._events, dtype=np.int64),
            rewards=np.array(self._rewards, dtype=float),
            starts=np.array([*self._starts, n], dtype=np.int64),
            episodes=list(episodes),
            percept_names=tuple(vocab.percepts),
            action_names=tuple(vocab.actions),
            label_names=tuple(self.shadow.labels),
            own_labels=np.array(self._own, dtype=np.int64) if self.own is not None else None,
            own_label_names=tuple(self.own.labels) if self.own is not None else (),
        )


def record_trace(
    agent: Agent,
    shadow: Behavior,
    arena: ArenaConfig,
    episodes: int,
    seed: int = 0,
    own: Behavior | None = None,
) -> Trace:
    """Roll ``agent`` out for ``episodes`` seeded episodes with ``shadow`` beside it; its trace."""
    recorder = TraceRecorder(agent, shadow, own)
    results = rollout(recorder, arena, episodes, seed, on_step=recorder.on_step)
    return recorder.trace(results)
