"""Who demonstrates a task for Cycle-of-Learning: a scripted pilot that plays like a person, a person.

- :class:`HumanLikeLander`: gymnasium's LunarLander heuristic, degraded the way a person at the
  controls is: they react late (:attr:`LanderRecipe.reaction_delay`), their hand is not steady
  (:attr:`LanderRecipe.action_noise`), and now and then their attention lapses and the controls
  stay where they were (:attr:`LanderRecipe.lapse_rate`, :attr:`LanderRecipe.lapse_steps`). The
  default recipe was tuned to a mean return of about 140 (144 ± 11 over 300 episodes of
  ``episode_seed(777, k)``) on seeds that are never reported
  (``docs/demonstrations.md`` gives its measured mean): a perfect demonstrator (the heuristic
  alone scores about 270) would leave nothing to learn beyond the demonstrations.

- :class:`BehaviorDemonstrator`: any authored kill-box behavior on ``killbox-continuous``, through
  the shipped discrete-to-continuous mapping.
- :class:`KeyboardDemonstrator`: a person flies the task in a pygame window.

Every demonstrator is reset with the episode's seed, and draws all its randomness from it: the
same seed gives the same episode.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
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


# -- an authored kill-box behavior -----------------------------------------------------------------
class BehaviorDemonstrator:
    """An authored kill-box behavior playing the continuous kill-box through the shipped mapping.

    Each decision the behavior reads the percepts and picks a discrete action; the action played
    is its row of :data:`~opfor.arena.continuous.DISCRETE_TO_CONTINUOUS`, which reproduces the
    discrete kill-box's trajectory exactly: the reference state machine seeds continuous control.
    """

    name = "behavior"

    def __init__(self, path: str | Path, env: gym.Env):
        from opfor.arena import VOCABULARY
        from opfor.arena.continuous import KillBoxContinuousEnv
        from opfor.behavior import load_behavior

        inner = env.unwrapped
        if not isinstance(inner, KillBoxContinuousEnv):
            raise OpforError(
                f"{path}: an authored behavior demonstrates the kill-box; this task is "
                f"{env.spec.id if env.spec else type(inner).__name__}",
                hint="use --env killbox-continuous, or the scripted demonstrator or --human on other tasks",
            )
        self.source = str(path)
        self.behavior = load_behavior(path, VOCABULARY)
        self._read = inner.percept_reader.read
        self.labels: list[int] = []

    def describe(self) -> dict[str, Any]:
        """The behavior's identity and the mapping, for ``meta.json``."""
        from opfor.arena.continuous import DISCRETE_TO_CONTINUOUS

        b = self.behavior
        return {
            "kind": "behavior",
            "name": f"{b.kind.replace('_', ' ')} '{b.name}'",
            "source": self.source,
            "behavior_sha256": b.sha256,
            "mapping": {"discrete_to_continuous": DISCRETE_TO_CONTINUOUS.tolist()},
        }

    @property
    def behavior_meta(self) -> dict[str, Any]:
        """The behavior, as a recording's ``meta.json`` describes it."""
        from opfor.data.record import _behavior_meta

        return _behavior_meta(self.behavior, self.source)

    def reset(self, obs: np.ndarray, seed: int) -> None:
        """The behavior starts in its initial state."""
        self.behavior.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The continuous action of the behavior's discrete choice."""
        from opfor.arena.continuous import DISCRETE_TO_CONTINUOUS

        return DISCRETE_TO_CONTINUOUS[self.behavior.act(self._read(obs))].copy()

    def close(self) -> None:
        """Nothing to release."""


# -- a person at the keyboard ----------------------------------------------------------------------
class SessionClosed(KeyboardInterrupt):
    """The person closed the window or pressed Esc: stop like Ctrl-C (finished episodes are kept)."""


@dataclass(frozen=True)
class KeyMap:
    """Which held keys make which continuous action, and the help line the window shows."""

    rest: tuple[float, ...]
    """The action with no key held."""
    keys: dict[str, tuple[int, float]]
    """pygame key name -> (action index, value while held); later keys of one index win."""
    help: str


KEY_MAPS: dict[str, KeyMap] = {
    "lander": KeyMap(
        rest=(-1.0, 0.0),
        keys={"up": (0, 1.0), "left": (1, -1.0), "right": (1, 1.0)},
        help="up: main engine, left/right: side engines",
    ),
    "killbox": KeyMap(
        rest=(0.0, 0.0, -1.0, -1.0),
        keys={
            "left": (0, 1.0),
            "right": (0, -1.0),
            "up": (1, 1.0),
            "down": (1, -1.0),
            "space": (2, 1.0),
            "r": (3, 1.0),
        },
        help="left/right: turn, up/down: move, space: fire, r: reload",
    ),
}


def key_map_for(env: gym.Env) -> KeyMap:
    """The key map of a task a person can fly; OpforError for any other."""
    from opfor.arena.continuous import KillBoxContinuousEnv

    if is_continuous_lander(env):
        return KEY_MAPS["lander"]
    if isinstance(env.unwrapped, KillBoxContinuousEnv):
        return KEY_MAPS["killbox"]
    name = env.spec.id if env.spec else type(env.unwrapped).__name__
    raise OpforError(
        f"--human has no keyboard controls for {name}; a person can fly lunar-dense, lunar-sparse and "
        "killbox-continuous"
    )


class KeyboardWindow:
    """A pygame window that shows an env's frames, tracks which keys are held, and maps them to actions.

    Held keys are followed through KEYDOWN/KEYUP events (not ``pygame.key.get_pressed``), so
    posted events drive it exactly as a keyboard does, also headless (``SDL_VIDEODRIVER=dummy``).
    Closing the window or Esc raises :class:`SessionClosed`.
    """

    def __init__(self, env: gym.Env, fps: float | None, title: str):
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        if env.render_mode != "rgb_array":
            raise ValueError("the keyboard window needs an env made with render_mode='rgb_array'")
        self.keys = key_map_for(env)
        self.pg = pygame
        self.env = env
        self.fps = env.metadata.get("render_fps", 30) if fps is None else fps
        if self.fps < 0:
            raise OpforError(f"--fps must be >= 0, got {fps}")
        self.title = title
        try:
            pygame.display.init()
        except pygame.error as exc:
            raise OpforError(f"the keyboard needs a window, and pygame cannot open one: {exc}") from None
        # With no display SDL falls back to drawing off screen: a window nobody could see.
        if pygame.display.get_driver() in ("offscreen", "dummy") and not os.environ.get("SDL_VIDEODRIVER"):
            pygame.display.quit()
            raise OpforError(
                "the keyboard needs a window, and this session has no display to open one on",
                hint="run it in a desktop session (or over ssh -X)",
            )
        self.screen = None
        self.clock = pygame.time.Clock()
        self.held: set[int] = set()
        self.presses = 0
        self._codes = {pygame.key.key_code(k): v for k, v in self.keys.keys.items()}

    def action(self) -> np.ndarray:
        """The continuous action of the keys held now (:attr:`keys`)."""
        a = np.array(self.keys.rest, np.float32)
        for code, (i, value) in self._codes.items():
            if code in self.held:
                a[i] = value
        return a

    def poll(self) -> set[int]:
        """Take the pending events; the keys now held."""
        pg = self.pg
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                raise SessionClosed
            if event.type == pg.KEYDOWN:
                self.held.add(event.key)
                self.presses += 1
            elif event.type == pg.KEYUP:
                self.held.discard(event.key)
        return self.held

    def show(self, caption: str) -> None:
        """Draw the env's current frame, then wait out the rest of the frame time."""
        pg = self.pg
        frame = self.env.render()
        if self.screen is None:
            self.screen = pg.display.set_mode((frame.shape[1], frame.shape[0]))
        pg.display.set_caption(f"{self.title}: {caption}")
        self.screen.blit(pg.surfarray.make_surface(np.transpose(frame, (1, 0, 2))), (0, 0))
        pg.display.flip()
        if self.fps:
            self.clock.tick(self.fps)

    def wait_for_key(self, caption: str) -> None:
        """Show the frame until any key goes down."""
        before = self.presses
        while True:
            self.poll()
            if self.presses > before:
                return
            self.show(caption)
            if not self.fps:
                self.pg.time.wait(10)

    def close(self) -> None:
        """Close the window."""
        self.pg.display.quit()


class KeyboardDemonstrator:
    """A person flies the task in a pygame window (``opfor col demos --human``).

    Each episode starts when they press a key; from then on every decision reads the held keys
    (:data:`KEY_MAPS`) at the task's own speed (``fps``; 0: as fast as the machine goes).
    """

    name = "human"

    def __init__(self, env: gym.Env, fps: float | None = None):
        self.window = KeyboardWindow(env, fps, "opfor col demos")
        self.help = f"{self.window.keys.help}; Esc quits"
        self.episode = -1
        self.steps = 0

    def describe(self) -> dict[str, Any]:
        """A person, and the keys they had."""
        return {"kind": "human", "name": "a person at the keyboard", "keys": self.window.keys.help}

    def reset(self, obs: np.ndarray, seed: int) -> None:
        """Show the start and wait for the person to press a key."""
        self.episode += 1
        self.steps = 0
        self.window.wait_for_key(f"episode {self.episode + 1}: press a key to start ({self.help})")

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Show the frame, then read the keys."""
        self.steps += 1
        self.window.show(f"episode {self.episode + 1}, step {self.steps} ({self.help})")
        self.window.poll()
        return self.window.action()

    def close(self) -> None:
        """Close the window."""
        self.window.close()
