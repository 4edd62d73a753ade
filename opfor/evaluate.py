"""Scoring: roll an agent out in an arena for N seeded episodes; per-episode stats and the Table-2 summary.

Anything with ``reset()`` and ``act(obs, percepts) -> action`` is an :class:`Agent`: an authored
behavior (through :class:`BehaviorAgent`) and a neural policy are scored by the same code on the
same seeds (episode ``k`` of seed ``S`` is reset with ``episode_seed(S, k)``).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from opfor.arena import ArenaConfig, KillBoxEnv, episode_seed
from opfor.behavior import Behavior
from opfor.behavior.explain import Decision, Explainer, Tally


class Agent(Protocol):
    """What evaluation drives: reset at each episode, one action per decision."""

    def reset(self) -> None:
        """Start an episode."""

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """Choose an action from the observation (and its percepts)."""


class BehaviorAgent:
    """An authored behavior as an Agent: it decides from the percepts alone."""

    def __init__(self, behavior: Behavior):
        self.behavior = behavior

    def reset(self) -> None:
        """Reset the behavior."""
        self.behavior.reset()

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The behavior's action for these percepts."""
        return self.behavior.act(percepts)


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's outcome, the row of ``opfor run`` and ``opfor eval``."""

    episode: int
    seed: int
    steps: int
    episode_return: float
    kills: int
    friendly_kills: int
    misses: int
    dry_fires: int
    wall_hits: int
    reloads: int


StepHook = Callable[[KillBoxEnv, np.ndarray, int, float], None]


def rollout(
    agent: Agent, arena: ArenaConfig, episodes: int, seed: int = 0, on_step: StepHook | None = None
) -> list[EpisodeResult]:
    """Run ``episodes`` seeded episodes; ``on_step(env, obs, action, reward)`` sees every decision."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    env = KillBoxEnv(config=arena)
    read = env.percept_reader.read
    results = []
    for k in range(episodes):
        s = episode_seed(seed, k)
        obs, _ = env.reset(seed=s)
        agent.reset()
        while True:
            action = agent.act(obs, read(obs))
            next_obs, reward, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(env, obs, action, reward)
            obs = next_obs
            if terminated or truncated:
                break
        results.append(EpisodeResult(episode=k, seed=s, **info["episode_stats"]))
    return results


@dataclass
class ExplainedRun:
    """A behavior's rollout with every decision explained (``opfor run --explain / --trace``)."""

    results: list[EpisodeResult]
    tally: Tally  # per label and transition, over every decision
    trace: list[tuple[int, Decision]]  # (episode, decision) of the first decisions asked for


def explain_rollout(
    behavior: Behavior, arena: ArenaConfig, episodes: int, seed: int = 0, trace: int = 0
) -> ExplainedRun:
    """Roll ``behavior`` out as :func:`rollout` does (the same episodes), explaining each decision;
    the first ``trace`` decisions are kept whole."""
    explainer = Explainer(behavior, keep=trace)
    results = rollout(BehaviorAgent(explainer), arena, episodes, seed)  # an Explainer acts as its behavior
    return ExplainedRun(results, explainer.tally, explainer.kept)


def summarize(results: list[EpisodeResult]) -> dict[str, float]:
    """The paper's Table-2 columns over episodes: mean, median, max, (population) std, plus min."""
    returns = [r.episode_return for r in results]
    return {
        "episodes": len(returns),
        "mean": statistics.fmean(returns),
        "median": statistics.median(returns),
        "max": max(returns),
        "min": min(returns),
        "std": statistics.pstdev(returns),
        "kills": statistics.fmean(r.kills for r in results),
        "friendly_kills": statistics.fmean(r.friendly_kills for r in results),
        "wall_hits": statistics.fmean(r.wall_hits for r in results),
    }


def results_json(results: list[EpisodeResult]) -> dict:
    """Episodes and summary as one JSON-ready dict."""
    return {"episodes": [asdict(r) for r in results], "summary": summarize(results)}
