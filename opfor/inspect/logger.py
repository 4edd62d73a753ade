"""One agent's episodes in the kill-box, logged into a rerun recording under one entity subtree.

The logger reads the env from outside (``agent_pose``, ``soldier_x/_y``, ``alive``,
``soldier_side``, ``last_events``, ``last_shot``, ``ammo``): the env knows nothing of rerun, so
rolling out without a logger costs nothing for it. Frame ``t`` of an episode, on the ``step``
timeline at ``slot * (episode_steps + 1) + t``, shows decision ``t``: the agent where it stood
and the rays it saw when it chose, the action and the behavior's label, and what the action did
(the shot, the kill, the reward, the soldiers left). The frame after the last decision shows
where the episode ended. Entities under the prefix ``P`` (``/a`` or ``/b``):

========================================  ============================================================
``P/arena``                               the top-down view, y up (a transform flips rerun's y-down 2D)
``P/arena/walls``                         the boundary walls (static)
``P/arena/soldiers/enemy`` / ``friendly`` the living soldiers, coloured by side; re-logged on a kill
``P/arena/soldiers/dead``                 where soldiers were killed this episode
``P/arena/agent``, ``P/arena/heading``    the agent (labelled with its state or action) and its heading
``P/arena/trail/e<slot>/<segment>``       where the agent walked this episode
``P/arena/rays``                          the sensor rays, coloured by what each hit first
``P/arena/shot``, ``P/arena/shot/hit``    the shot of this decision and where it ended
``P/plots/reward``, ``return``, ``ammo``  scalars
``P/events``                              text log: kills, friendly kills, misses, dry fires, wall hits,
                                          reloads, episode starts and ends
``P/behavior/state``, ``action``          state timelines of the behavior's label and of the action
``P/behavior/why``                        text log, one line per decision of an authored behavior: the
                                          transition or tree path that fired, the conditions checked
                                          and the percept values they read (INFO when the state changed)
``P/percepts``                            every percept of the decision, one series each
``P/policy/action_probs``, ``probs``      a neural policy's action distribution (bar chart, series)
========================================  ============================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import rerun as rr

from opfor.arena import ACTIONS, EVENT_NAMES, PERCEPT_NAMES, ArenaConfig, KillBoxEnv
from opfor.arena.killbox import (
    EVENT_BAD_RELOAD,
    EVENT_DRY_FIRE,
    EVENT_FRIENDLY_KILL,
    EVENT_KILL,
    EVENT_MISS,
    EVENT_RELOAD,
    EVENT_WALL_HIT,
)
from opfor.arena.raycast import box_walls, ray_offsets

ENEMY_COLOR = (225, 60, 50)
FRIENDLY_COLOR = (60, 135, 240)
DEAD_COLOR = (120, 120, 120, 160)
WALL_COLOR = (200, 200, 200)
SHOT_COLOR = (255, 210, 60)
# Indexed by the ray's hit class, the order of its one-hot: none, enemy, friendly, wall.
RAY_COLORS = np.array(
    [[160, 160, 160, 60], [*ENEMY_COLOR, 230], [*FRIENDLY_COLOR, 230], [230, 230, 150, 120]], dtype=np.uint8
)
SOURCE_COLORS = ((255, 150, 30), (60, 220, 190))
ACTION_COLORS = (
    (130, 130, 130),  # noop
    (80, 200, 120),  # forward
    (200, 140, 60),  # backward
    (120, 160, 255),  # turn_left
    (190, 120, 255),  # turn_right
    (240, 70, 60),  # fire
    (240, 220, 80),  # reload
)
# Behaviors may have many labels; colours cycle through this palette in label order.
LABEL_PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
TRAIL_SEGMENT = 64
"""Trail points per entity: each frame re-logs only the current segment, so a trail costs O(T)."""

EVENT_LEVELS = {
    EVENT_KILL: rr.TextLogLevel.INFO,
    EVENT_FRIENDLY_KILL: rr.TextLogLevel.ERROR,
    EVENT_MISS: rr.TextLogLevel.WARN,
    EVENT_DRY_FIRE: rr.TextLogLevel.WARN,
    EVENT_RELOAD: rr.TextLogLevel.DEBUG,
    EVENT_BAD_RELOAD: rr.TextLogLevel.WARN,
    EVENT_WALL_HIT: rr.TextLogLevel.ERROR,
}


def frame_stride(arena: ArenaConfig) -> int:
    """Steps between the starts of two consecutive episodes on the ``step`` timeline."""
    return arena.episode_steps + 1


class ArenaLogger:
    """Logs one source's episodes under ``prefix``: ``start_episode``, a call per decision, ``end_episode``.

    ``label`` and ``action_probs`` are read after each decision: the behavior's state name or
    tree path, and a neural policy's action distribution (either may return None).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        arena: ArenaConfig,
        prefix: str = "/a",
        *,
        color: Sequence[int] = SOURCE_COLORS[0],
        name: str = "",
        labels: Sequence[str] = (),
        label: Callable[[], str | None] | None = None,
        action_probs: Callable[[], np.ndarray | None] | None = None,
        why: Callable[[], tuple[str, bool] | None] | None = None,
        percepts: Callable[[], Sequence[float] | None] | None = None,
    ):
        self.rec = rec
        self.arena = arena
        self.prefix = "/" + prefix.strip("/")
        self.color = tuple(color)
        self.name = name or self.prefix.strip("/")
        self.labels = tuple(labels)
        self._label = label
        self._probs = action_probs
        self._why = why
        self._percepts = percepts
        self._offsets = ray_offsets(arena.sensor.rays, arena.sensor.fov)
        self._stride = frame_stride(arena)
        self._slot: int | None = None
        self._log_static()

    # -- paths and time ------------------------------------------------------------------------
    def path(self, *parts: str) -> str:
        """The entity path ``prefix/parts...``."""
        return "/".join((self.prefix, *parts))

    def _at(self, t: int) -> None:
        if t >= self._stride:
            raise RuntimeError(f"step {t} is past the arena's episode_steps ({self.arena.episode_steps})")
        self.rec.set_time("step", sequence=self._slot * self._stride + t)

    def _log(self, *parts: str, entity, static: bool = False) -> None:
        self.rec.log(self.path(*parts), entity, static=static)

    # -- what never changes ----------------------------------------------------------------------
    def _log_static(self) -> None:
        size = self.arena.size
        # rerun's 2D views draw y downwards; the arena's headings turn counter-clockwise with y up.
        self._log("arena", entity=rr.Transform3D(translation=[0, size, 0], scale=[1, -1, 1]), static=True)
        # Styles that never change are logged once; each frame sends only what moves (a partial update).
        a = self.arena
        self._log(
            "arena",
            "agent",
            entity=rr.Points2D.from_fields(
                radii=a.agent.radius, colors=self.color, show_labels=True, draw_order=40
            ),
            static=True,
        )
        self._log(
            "arena",
            "heading",
            entity=rr.Arrows2D.from_fields(colors=self.color, radii=rr.Radius.ui_points(1.5), draw_order=41),
            static=True,
        )
        self._log(
            "arena",
            "rays",
            entity=rr.LineStrips2D.from_fields(radii=rr.Radius.ui_points(1.0), draw_order=10),
            static=True,
        )
        for name, color in (("enemy", ENEMY_COLOR), ("friendly", FRIENDLY_COLOR)):
            self._log(
                "arena",
                "soldiers",
                name,
                entity=rr.Points2D.from_fields(radii=a.soldiers.radius, colors=color, draw_order=30),
                static=True,
            )
        walls = box_walls(size)
        self._log(
            "arena",
            "walls",
            entity=rr.LineStrips2D(
                [[w[:2], w[2:]] for w in walls], colors=WALL_COLOR, radii=rr.Radius.ui_points(2.0)
            ),
            static=True,
        )
        for key, what in (("reward", "reward"), ("return", "return"), ("ammo", "rounds")):
            self._log(
                "plots",
                key,
                entity=rr.SeriesLines(names=f"{self.name} {what}", colors=self.color),
                static=True,
            )
        if self.labels:
            self._log(
                "behavior",
                "state",
                entity=rr.StateConfiguration(
                    values=list(self.labels),
                    colors=[LABEL_PALETTE[i % len(LABEL_PALETTE)] for i in range(len(self.labels))],
                ),
                static=True,
            )
        self._log(
            "behavior",
            "action",
            entity=rr.StateConfiguration(values=list(ACTIONS), colors=list(ACTION_COLORS)),
            static=True,
        )
        if self._probs is not None:
            self._log(
                "policy",
                "probs",
                entity=rr.SeriesLines(names=list(ACTIONS), colors=list(ACTION_COLORS)),
                static=True,
            )
        if self._percepts is not None:
            self._log("percepts", entity=rr.SeriesLines(names=list(PERCEPT_NAMES)), static=True)

    # -- an episode --------------------------------------------------------------------------------
    def start_episode(self, env: KillBoxEnv, obs: np.ndarray, slot: int, episode: int, seed: int) -> None:
        """Begin episode ``episode`` (reset with ``seed``) in timeline slot ``slot``: soldiers, a log line.

        Call it right after ``env.reset``: the pose read here is where decision 0 is drawn.
        """
        previous, self._slot, self._t = self._slot, slot, 0
        self._at(0)
        if previous is not None:
            # Each episode's trail has its own entity, so clearing the last one never races the new one.
            self._log("arena", "trail", f"e{previous}", entity=rr.Clear(recursive=True))
            self._log("arena", "soldiers", "dead", entity=rr.Clear(recursive=False))
        self._pose = env.agent_pose
        self._trail = [self._pose[:2]]
        self._alive = env.alive.copy()
        self._return = 0.0
        self._shot_shown = False
        self._state: str | None = None
        self._action: int | None = None
        self._log_soldiers(env)
        enemies = int(np.sum(env.soldier_side == 0))
        self._log(
            "events",
            entity=rr.TextLog(
                f"episode start: episode {episode}, seed {seed}, {enemies} enemies, "
                f"{len(env.soldier_side) - enemies} friendlies",
                level=rr.TextLogLevel.INFO,
            ),
        )

    def __call__(self, env: KillBoxEnv, obs: np.ndarray, action: int, reward: float) -> None:
        """Log decision ``t``: ``obs`` is what the agent saw, ``env`` the state after its action."""
        if self._slot is None:
            raise RuntimeError("ArenaLogger.start_episode must be called after each reset")
        t = self._t
        self._at(t)
        action = int(action)
        self._return += float(reward)
        label = self._label() if self._label is not None else None
        self._log_agent(self._pose, obs, label if label is not None else ACTIONS[action])
        if label is not None and label != self._state:
            self._log("behavior", "state", entity=rr.StateChange(state=[label]))
            self._state = label
        if action != self._action:
            self._log("behavior", "action", entity=rr.StateChange(state=[ACTIONS[action]]))
            self._action = action
        if self._probs is not None and (probs := self._probs()) is not None:
            probs = np.asarray(probs, dtype=np.float64)
            self._log("policy", "action_probs", entity=rr.BarChart(probs, color=self.color))
            self._log("policy", "probs", entity=rr.Scalars(probs))
        if self._why is not None and (why := self._why()) is not None:
            text, changed = why
            level = rr.TextLogLevel.INFO if changed else rr.TextLogLevel.DEBUG
            self._log("behavior", "why", entity=rr.TextLog(f"step {t}: {text}", level=level))
        if self._percepts is not None and (seen := self._percepts()) is not None:
            self._log("percepts", entity=rr.Scalars(np.asarray(seen, dtype=np.float64)))
        self._log("plots", "reward", entity=rr.Scalars(float(reward)))
        self._log("plots", "return", entity=rr.Scalars(self._return))
        self._log("plots", "ammo", entity=rr.Scalars(self._rounds(obs)))
        self._log_outcome(env, obs)
        self._t = t + 1
        self._pose = env.agent_pose
        self._trail.append(self._pose[:2])

    def end_episode(self, env: KillBoxEnv, obs: np.ndarray, terminated: bool) -> None:
        """Log the frame after the last decision: the final pose and view, and the episode's totals."""
        t = self._t
        self._at(t)
        self._log_agent(self._pose, obs, "end")
        if self._shot_shown:
            self._log("arena", "shot", entity=rr.Clear(recursive=True))
            self._shot_shown = False
        if self._state is not None:
            self._log("behavior", "state", entity=rr.StateChange(state=[""]))
        self._log("behavior", "action", entity=rr.StateChange(state=[""]))
        st = env.stats
        why = "all enemies dead" if terminated else f"truncated after {st.steps} steps"
        self._log(
            "events",
            entity=rr.TextLog(
                f"episode end: {why}; return {st.episode_return:.1f}, kills {st.kills}, "
                f"friendly kills {st.friendly_kills}, misses {st.misses}, dry fires {st.dry_fires}, "
                f"wall hits {st.wall_hits}, reloads {st.reloads}",
                level=rr.TextLogLevel.INFO,
            ),
        )

    # -- pieces ------------------------------------------------------------------------------------
    def _rounds(self, obs: np.ndarray) -> float:
        return float(round(obs[5 * self.arena.sensor.rays] * self.arena.weapon.magazine))

    def _log_agent(self, pose: tuple[float, float, float], obs: np.ndarray, text: str) -> None:
        x, y, heading = pose
        a = self.arena
        self._log("arena", "agent", entity=rr.Points2D.from_fields(positions=[[x, y]], labels=[text]))
        self._log(
            "arena",
            "heading",
            entity=rr.Arrows2D.from_fields(
                origins=[[x, y]], vectors=[[2.5 * math.cos(heading), 2.5 * math.sin(heading)]]
            ),
        )
        rays = a.sensor.rays
        table = np.asarray(obs[: 5 * rays], dtype=np.float64).reshape(rays, 5)
        angles = heading + self._offsets
        dist = table[:, 0] * a.sensor.range
        ends = np.stack([x + dist * np.cos(angles), y + dist * np.sin(angles)], axis=1)
        start = np.broadcast_to([x, y], ends.shape)
        self._log(
            "arena",
            "rays",
            entity=rr.LineStrips2D.from_fields(
                strips=np.stack([start, ends], axis=1), colors=RAY_COLORS[np.argmax(table[:, 1:], axis=1)]
            ),
        )
        seg = (len(self._trail) - 1) // TRAIL_SEGMENT
        points = self._trail[max(seg * TRAIL_SEGMENT - 1, 0) :]
        if len(points) > 1:
            self._log(
                "arena",
                "trail",
                f"e{self._slot}",
                str(seg),
                entity=rr.LineStrips2D(
                    [points], colors=self.color, radii=rr.Radius.ui_points(1.2), draw_order=5
                ),
            )

    def _log_soldiers(self, env: KillBoxEnv) -> None:
        side = env.soldier_side
        for name, s in (("enemy", 0), ("friendly", 1)):
            keep = env.alive & (side == s)
            positions = np.stack([env.soldier_x[keep], env.soldier_y[keep]], axis=1)
            self._log("arena", "soldiers", name, entity=rr.Points2D.from_fields(positions=positions))
        dead = ~env.alive
        if dead.any():
            self._log(
                "arena",
                "soldiers",
                "dead",
                entity=rr.Points2D(
                    np.stack([env.soldier_x[dead], env.soldier_y[dead]], axis=1),
                    radii=self.arena.soldiers.radius * 0.6,
                    colors=DEAD_COLOR,
                    draw_order=20,
                ),
            )

    def _log_outcome(self, env: KillBoxEnv, obs: np.ndarray) -> None:
        events = env.last_events
        killed = np.flatnonzero(self._alive & ~env.alive)
        if killed.size:
            self._log_soldiers(env)
            self._alive = env.alive.copy()
        shot = env.last_shot
        if shot is not None:
            x0, y0, x1, y1 = shot
            hit_color = (
                ENEMY_COLOR
                if events & EVENT_KILL
                else FRIENDLY_COLOR
                if events & EVENT_FRIENDLY_KILL
                else WALL_COLOR
            )
            self._log(
                "arena",
                "shot",
                entity=rr.LineStrips2D(
                    [[[x0, y0], [x1, y1]]], colors=SHOT_COLOR, radii=rr.Radius.ui_points(2.5), draw_order=35
                ),
            )
            self._log(
                "arena",
                "shot",
                "hit",
                entity=rr.Points2D(
                    [[x1, y1]],
                    radii=rr.Radius.ui_points(7.0),
                    colors=hit_color,
                    labels=[_shot_result(events)],
                    show_labels=True,
                    draw_order=36,
                ),
            )
            self._shot_shown = True
        elif self._shot_shown:
            self._log("arena", "shot", entity=rr.Clear(recursive=True))
            self._shot_shown = False
        for bit, name in EVENT_NAMES.items():
            if events & bit:
                self._log(
                    "events",
                    entity=rr.TextLog(self._describe(bit, name, env, obs, killed), level=EVENT_LEVELS[bit]),
                )

    def _describe(self, bit: int, name: str, env: KillBoxEnv, obs: np.ndarray, killed: np.ndarray) -> str:
        x, y, _ = self._pose
        if bit in (EVENT_KILL, EVENT_FRIENDLY_KILL):
            j = int(killed[0])
            dist = math.hypot(env.soldier_x[j] - x, env.soldier_y[j] - y)
            who = "enemy" if bit == EVENT_KILL else "friendly soldier"
            return (
                f"{name}: {who} #{j} at ({env.soldier_x[j]:.1f}, {env.soldier_y[j]:.1f}), {dist:.1f} m away"
            )
        if bit == EVENT_MISS:
            x0, y0, x1, y1 = env.last_shot
            length = math.hypot(x1 - x0, y1 - y0)
            where = (
                "nothing in range"
                if length >= self.arena.weapon.range - 1e-6
                else f"a wall {length:.1f} m away"
            )
            return f"{name}: the shot hit {where}"
        if bit == EVENT_DRY_FIRE:
            return f"{name}: fired with an empty magazine"
        if bit == EVENT_RELOAD:
            return f"{name}: {self.arena.weapon.magazine - int(self._rounds(obs))} rounds replaced"
        if bit == EVENT_BAD_RELOAD:
            return f"{name}: the magazine was full"
        ax, ay, _ = env.agent_pose
        return f"{name}: walked into the wall at ({ax:.1f}, {ay:.1f})"


def _shot_result(events: int) -> str:
    if events & EVENT_KILL:
        return "kill"
    if events & EVENT_FRIENDLY_KILL:
        return "friendly kill"
    return "miss"
