"""The kill-box with a continuous action: ``opfor/KillBoxContinuous-v0``, for Cycle-of-Learning.

Same arena, sensor, observation, rewards, percepts, termination and seeding as
``opfor/KillBox-v0`` (:class:`~opfor.arena.killbox.KillBoxEnv`, whose decision it runs: only the
action differs), so a designer's behavior demonstrates it through :data:`DISCRETE_TO_CONTINUOUS`.

## Action Space
``Box(-1, 1, (4,), float32)``; values outside are clipped:

| index | name    | effect during one decision                                                       |
|-------|---------|----------------------------------------------------------------------------------|
| 0     | turn    | turn at this fraction of ``agent.turn_rate``; > 0 counter-clockwise (left)       |
| 1     | speed   | > 0: this fraction of ``agent.forward_speed`` along the heading; < 0: this       |
|       |         | fraction of ``agent.backward_speed`` against it                                  |
| 2     | trigger | > 0 fires (hitscan along the heading, before moving)                              |
| 3     | reload  | > 0 reloads the magazine (before moving)                                          |

One weapon action per decision, as in the discrete kill-box: when trigger and reload are both
> 0 the larger one acts (trigger on a tie). Turning, moving and the weapon act in the same
decision, where the discrete kill-box does one of them.

## Observation Space
``Box(0, 1, (5 * rays + 2,), float32)``: the kill-box's rays and magazine (``KillBoxEnv``'s docs).

## Rewards, Starting State, Episode Termination
The kill-box's (``KillBoxEnv``'s docs): Table 1 of the paper, the same seeded placements,
terminated when every enemy is dead, truncated after ``episode_steps`` decisions.

## From a discrete behavior
:data:`DISCRETE_TO_CONTINUOUS` row ``a`` is the continuous action that does exactly what
discrete action ``a`` does: stepping it gives the discrete env's trajectory bit for bit (the same
decision code runs). :func:`continuous_actions` maps a column of recorded actions.

## Rendering
``render_mode="rgb_array"``: a top-down picture (enemies red, friends blue, the agent green with
its rays and the last shot), what ``opfor col demos --human`` shows.

## Version History
- v0: first version.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from opfor.arena.config import ArenaConfig
from opfor.arena.killbox import ACTIONS, KillBoxEnv

ACTION_NAMES: tuple[str, ...] = ("turn", "speed", "trigger", "reload")
TURN, SPEED, TRIGGER, RELOAD_PULL = range(len(ACTION_NAMES))

_MAPPING = {
    "noop": (0.0, 0.0, -1.0, -1.0),
    "forward": (0.0, 1.0, -1.0, -1.0),
    "backward": (0.0, -1.0, -1.0, -1.0),
    "turn_left": (1.0, 0.0, -1.0, -1.0),
    "turn_right": (-1.0, 0.0, -1.0, -1.0),
    "fire": (0.0, 0.0, 1.0, -1.0),
    "reload": (0.0, 0.0, -1.0, 1.0),
}
DISCRETE_TO_CONTINUOUS: np.ndarray = np.array([_MAPPING[a] for a in ACTIONS], np.float32)
"""Row ``a``: the continuous action equivalent to the kill-box's discrete action ``a``."""
DISCRETE_TO_CONTINUOUS.flags.writeable = False


def action_space() -> spaces.Box:
    """A new copy of the continuous kill-box's action space."""
    return spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), np.float32)


def continuous_actions(discrete: np.ndarray | int) -> np.ndarray:
    """The continuous action(s) of discrete kill-box action(s): ``(..., 4)`` float32."""
    a = np.asarray(discrete, np.int64)
    if a.size and (a.min() < 0 or a.max() >= len(ACTIONS)):
        raise ValueError(f"discrete kill-box actions lie in 0..{len(ACTIONS) - 1}")
    return DISCRETE_TO_CONTINUOUS[a]


class KillBoxContinuousEnv(KillBoxEnv):
    """The kill-box with a ``Box(-1, 1, (4,))`` action: turn, speed, trigger, reload (module docs)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    action_names = ACTION_NAMES
    RENDER_SIZE = 640

    def __init__(
        self,
        config: ArenaConfig | None = None,
        arena: str | Path | None = None,
        render_mode: str | None = None,
    ):
        super().__init__(config=config, arena=arena)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.action_space = action_space()
        c = self.config
        self._turn_step = math.radians(c.agent.turn_rate) * c.dt
        self.metadata = {**self.metadata, "render_fps": 1.0 / c.decision_seconds}
        self._surface = None

    def step(self, action: np.ndarray):
        """Carry out one decision; return (obs, reward, terminated, truncated, info)."""
        a = np.asarray(action, np.float64)
        if a.shape != (len(ACTION_NAMES),) or not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        turn, speed, trigger, reload = np.clip(a, -1.0, 1.0).tolist()
        ag = self.config.agent
        fire = trigger > 0.0 and trigger >= reload
        return self._decide(
            fire,
            reload > 0.0 and not fire,
            speed * ag.forward_speed if speed >= 0.0 else speed * ag.backward_speed,
            turn * self._turn_step,
        )

    # -- rendering -------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The arena from above as an ``(H, W, 3)`` uint8 array (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            return None
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        c, n = self.config, self.RENDER_SIZE
        scale = n / c.size
        if self._surface is None:
            self._surface = pygame.Surface((n, n))
        surf = self._surface
        surf.fill((245, 243, 236))

        def px(x: float, y: float) -> tuple[int, int]:
            return round(x * scale), round(n - y * scale)

        pygame.draw.rect(surf, (60, 60, 60), (0, 0, n, n), 3)
        r = max(2, round(c.soldiers.radius * scale))
        for x, y, side, alive in zip(
            self.soldier_x, self.soldier_y, self.soldier_side, self.alive, strict=True
        ):
            if alive:
                pygame.draw.circle(surf, (200, 40, 40) if side == 0 else (40, 80, 200), px(x, y), r)
        if self.space is None:
            return np.transpose(pygame.surfarray.array3d(surf), (1, 0, 2))
        ax, ay, heading = self.agent_pose
        obs = self._obs
        colours = ((170, 170, 170), (200, 40, 40), (40, 80, 200), (90, 90, 90))
        for i, off in enumerate(self._offsets.tolist()):
            d = float(obs[5 * i]) * c.sensor.range
            kind = int(np.argmax(obs[5 * i + 1 : 5 * i + 5]))
            end = (ax + d * math.cos(heading + off), ay + d * math.sin(heading + off))
            pygame.draw.line(surf, colours[kind], px(ax, ay), px(*end), 1)
        if self.last_shot is not None:
            x0, y0, x1, y1 = self.last_shot
            pygame.draw.line(surf, (230, 180, 0), px(x0, y0), px(x1, y1), 3)
        pygame.draw.circle(surf, (30, 150, 60), px(ax, ay), max(3, round(c.agent.radius * scale)))
        tip = (ax + 2.5 * math.cos(heading), ay + 2.5 * math.sin(heading))
        pygame.draw.line(surf, (30, 150, 60), px(ax, ay), px(*tip), 3)
        for k in range(c.weapon.magazine):  # the magazine, a pip per round, top left
            pygame.draw.rect(
                surf, (230, 180, 0) if k < self.ammo else (200, 200, 200), (8 + 10 * k, 8, 7, 14)
            )
        return np.transpose(pygame.surfarray.array3d(surf), (1, 0, 2))
