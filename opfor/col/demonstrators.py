"""Who demonstrates a task for Cycle-of-Learning: a scripted pilot that plays like a person, a person.

- :class:`HumanLikeLander`: gymnasium's LunarLander heuristic, degraded the way a person at the
  controls is: they react late (:attr:`LanderRecipe.reaction_delay`), their hand is not steady
  (:attr:`LanderRecipe.action_noise`), and now and then their attention lapses and the controls
  stay where they were (:attr:`LanderRecipe.lapse_rate`, :attr:`LanderRecipe.lapse_steps`). The
  default recipe was tuned to a mean return of about 140 (144 ± 11 over 300 episodes of
  ``episode_seed(777, k)``) on seeds that are never reported
  (``docs/demonstrations.md`` gives its measured mean): a perfect demonstrator (the heuristic
  alone scores about 270) would leave nothing to learn beyond the demonstrations.

Every demonstrator is reset with the episode's seed, and draws all its randomness from it: the
same seed gives the same episode.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from types import SimpleNamespace
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander, heuristic

from opfor.errors import OpforError

# gymnasium's heuristic asks its env only whether the actions are continuous.
_CONTINUOUS_LANDER = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))


def lander_heuristic(obs: np.ndarray) -> np.ndarray:
    """Gymnasium's LunarLander heuristic as a continuous action (main, lateral), float32."""
    return np.asarray(heuristic(_CONTINUOUS_LANDER, obs), np.float32)


def is_continuous_lander(env: gym.Env) -> bool:
    """Whether ``env`` is LunarLander with continuous actions (any wrappers around it)."""
    inner = env.unwrapped
    return isinstance(inner, LunarLander) and bool(inner.continuous)


class Demonstrator(Protocol):
    """Plays episodes of a task: reset with the episode's seed, then one action per observation."""

    name: str

    def describe(self) -> dict[str, Any]:
        """What this demonstrator is, as JSON (stored in the dataset's ``meta.json``)."""
        ...

    def reset(self, obs: np.ndarray, seed: int) -> None:
        """Start an episode whose first observation is ``obs``."""
        ...

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The continuous action for ``obs``."""
        ...

    def close(self) -> None:
        """Release windows or devices."""
        ...


@dataclass(frozen=True)
class LanderRecipe:
    """How :class:`HumanLikeLander` degrades the heuristic; LunarLander makes 50 decisions a second."""

    reaction_delay: int = 4
    """Decisions between what the pilot saw and what they do (4: 80 ms)."""
    action_noise: float = 0.3
    """Standard deviation of the Gaussian noise on each throttle (actions lie in [-1, 1])."""
    lapse_rate: float = 0.01
    """Chance per decision that the pilot's attention lapses."""
    lapse_steps: float = 10.0
    """Mean length of a lapse in decisions (geometric); meanwhile the controls stay as they were."""

    def __post_init__(self) -> None:
        if self.reaction_delay < 0:
            raise OpforError(f"reaction_delay must be >= 0 decisions, got {self.reaction_delay}")
        if self.action_noise < 0:
            raise OpforError(f"action_noise must be >= 0, got {self.action_noise}")
        if not 0.0 <= self.lapse_rate <= 1.0:
            raise OpforError(f"lapse_rate must be in [0, 1], got {self.lapse_rate}")
        if self.lapse_steps < 1:
            raise OpforError(f"lapse_steps must be >= 1 decision, got {self.lapse_steps}")


class HumanLikeLander:
    """The LunarLander heuristic flown late, unsteadily and with lapses of attention (see the module)."""

    name = "scripted"

    def __init__(self, recipe: LanderRecipe | None = None):
        self.recipe = recipe or LanderRecipe()
        self._seen: deque[np.ndarray] = deque(maxlen=self.recipe.reaction_delay + 1)
        self._rng = np.random.default_rng(0)
        self._last = np.zeros(2, np.float32)
        self._lapse = 0

    def describe(self) -> dict[str, Any]:
        """The recipe, for ``meta.json``."""
        return {"kind": "scripted", "name": "human-like LunarLander heuristic", "recipe": asdict(self.recipe)}

    def reset(self, obs: np.ndarray, seed: int) -> None:
        """Start an episode: nothing seen yet but ``obs``, controls at rest."""
        self._rng = np.random.default_rng(seed)
        self._seen.clear()
        self._last = np.zeros(2, np.float32)
        self._lapse = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The heuristic's action for the observation ``reaction_delay`` decisions ago, unsteady."""
        r, rng = self.recipe, self._rng
        self._seen.append(np.asarray(obs, np.float32))
        if self._lapse > 0:
            self._lapse -= 1
            return self._last.copy()
        if rng.random() < r.lapse_rate:
            self._lapse = int(rng.geometric(1.0 / r.lapse_steps)) - 1
            return self._last.copy()
        a = lander_heuristic(self._seen[0]) + rng.normal(0.0, r.action_noise, 2)
        self._last = np.clip(a, -1.0, 1.0).astype(np.float32)
        return self._last.copy()

    def close(self) -> None:
        """Nothing to release."""
