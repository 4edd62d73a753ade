"""The kill-box: a gymnasium env of one agent among stationary enemy and friendly soldiers."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces
from numba import njit
from pymunk._chipmunk_cffi import lib as _chipmunk

from opfor.arena.config import ArenaConfig, load_arena
from opfor.arena.percepts import PerceptReader
from opfor.arena.raycast import box_walls, first_hit, ray_offsets, sense

ACTIONS: tuple[str, ...] = ("noop", "forward", "backward", "turn_left", "turn_right", "fire", "reload")
NOOP, FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT, FIRE, RELOAD = range(len(ACTIONS))
MAGAZINE = -2
"""The observation's slot for the rounds left, as a fraction of ``weapon.magazine`` (0: empty)."""


def void_actions(obs: np.ndarray) -> np.ndarray:
    """Which of :data:`ACTIONS` would change nothing but cost reward, for each observation of ``obs``.

    ``obs`` is ``(..., obs_dim)``; the result is a bool ``(..., len(ACTIONS))``. Only ``fire`` with an
    empty magazine (a dry fire: -2, the observation unchanged) is void. A policy that prefers it
    there fires again at the next decision, so argmax play never leaves; the recordings never reach
    an empty magazine (the machine reloads first), so a clone has never seen the state.
    """
    void = np.zeros((*obs.shape[:-1], len(ACTIONS)), dtype=bool)
    void[..., FIRE] = obs[..., MAGAZINE] <= 0.0
    return void


def repeated_reloads(actions: np.ndarray | int, previous: np.ndarray | int) -> np.ndarray:
    """Where ``actions`` would reload right after the reload ``previous`` (the action before it).

    The first reload refills the magazine and clears the shot count, so a second one changes
    nothing the agent sees or a rule reads (``prev(action)`` is a reload either way) and costs 2:
    void, as a dry fire is. A policy that prefers it once prefers it at every later decision (a
    refined ``gpt2`` lost -2,000 in one such episode, docs/results.md). Agents redraw such a
    choice from the other actions instead of renormalising beforehand, so an episode without one
    plays the same actions and draws as without the check.
    """
    return (np.asarray(actions) == RELOAD) & (np.asarray(previous) == RELOAD)


RELOAD_MASK = np.arange(len(ACTIONS)) == RELOAD
"""The void mask :func:`without_void` takes to redraw a :func:`repeated_reloads` choice."""


def without_void(probs: np.ndarray, void: np.ndarray) -> np.ndarray:
    """``probs`` (rows of action distributions) with the ``void`` actions' share given to the others.

    Rows with no void action come back as they are (the same array when there is none); a row whose
    whole mass was void gets a uniform distribution over its other actions.
    """
    if not void.any():
        return probs
    kept = np.where(void, 0.0, probs)
    total = kept.sum(axis=-1, keepdims=True)
    uniform = (~void) / np.maximum((~void).sum(axis=-1, keepdims=True), 1)
    return np.where(total > 0, kept / np.where(total > 0, total, 1), uniform).astype(probs.dtype)


# Bits of KillBoxEnv.last_events: what happened during the last decision.
(
    EVENT_KILL,
    EVENT_FRIENDLY_KILL,
    EVENT_MISS,
    EVENT_DRY_FIRE,
    EVENT_RELOAD,
    EVENT_BAD_RELOAD,
    EVENT_WALL_HIT,
) = (1 << i for i in range(7))
EVENT_NAMES = {
    EVENT_KILL: "kill",
    EVENT_FRIENDLY_KILL: "friendly kill",
    EVENT_MISS: "miss",
    EVENT_DRY_FIRE: "dry fire",
    EVENT_RELOAD: "reload",
    EVENT_BAD_RELOAD: "reload with no shots fired",
    EVENT_WALL_HIT: "wall hit",
}

_AGENT, _WALL, _SOLDIER = 1, 2, 3
_WALL_RADIUS = 1.0


@dataclass(frozen=True)
class ArenaSnapshot:
    """A :class:`KillBoxEnv`'s episode state at one decision (:meth:`KillBoxEnv.snapshot`).

    ``fields`` is the state of a decision with no contact cached in the physics; ``replay``, the
    decisions (:meth:`KillBoxEnv._decide`'s arguments) taken since it, to be redone on restore.
    """

    fields: dict[str, Any]
    replay: tuple[tuple[bool, bool, float, float], ...] = ()


@dataclass
class EpisodeStats:
    """What happened in one episode; ``info["episode_stats"]`` holds it as a dict at the end."""

    steps: int = 0
    episode_return: float = 0.0
    kills: int = 0
    friendly_kills: int = 0
    misses: int = 0
    dry_fires: int = 0
    wall_hits: int = 0
    reloads: int = 0


@njit(cache=True)
def _too_close(xs, ys, n, x, y, min_d2):  # pragma: no cover - compiled
    """Whether (x, y) is nearer than sqrt(min_d2) to one of the first ``n`` points (numpy's arithmetic)."""
    for i in range(n):
        dx = xs[i] - x
        dy = ys[i] - y
        if dx * dx + dy * dy < min_d2:
            return True
    return False


def episode_seed(seed: int, episode: int) -> int:
    """The seed of episode ``episode`` of a run seeded ``seed``: the same in every opfor command."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class KillBoxEnv(gym.Env):
    """
    ## Description
    The kill-box of *A Comparison of Behavior Cloning Methods in Developing Interactive
    Opposing-Force Agents*: a square arena closed by four walls holds stationary soldiers, half
    enemy and half friendly. The agent, spawned at the centre with a random heading, must shoot
    the enemies and spare the friends. Physics (the agent's motion and its contacts with walls and
    soldiers) is pymunk; rays and shots are exact ray/circle and ray/segment intersections.
    Every number is a field of :class:`~opfor.arena.config.ArenaConfig` (``arenas/killbox.yaml``).

    ## Action Space
    ``Discrete(7)``:

    | index | action     | effect during one decision (``process_interval`` physics substeps) |
    |-------|------------|---------------------------------------------------------------------|
    | 0     | noop       | stand still                                                          |
    | 1     | forward    | move along the heading at ``agent.forward_speed``                    |
    | 2     | backward   | move against the heading at ``agent.backward_speed``                 |
    | 3     | turn_left  | turn counter-clockwise at ``agent.turn_rate``                        |
    | 4     | turn_right | turn clockwise at ``agent.turn_rate``                                |
    | 5     | fire       | hitscan along the heading: the first soldier on the line is killed   |
    | 6     | reload     | refill the magazine                                                  |

    ## Observation Space
    ``Box(0, 1, (5 * rays + 2,), float32)``; with the default 41 rays, 207 values. Rays are spread
    evenly over ``sensor.fov`` degrees, ray 0 leftmost (counter-clockwise of the heading), ray
    ``rays // 2`` on the heading (the line of fire), ray ``rays - 1`` rightmost. For ray ``i``:

    | index     | value                                                               |
    |-----------|---------------------------------------------------------------------|
    | 5*i + 0   | distance to the first hit / ``sensor.range`` (1.0 when nothing hit) |
    | 5*i + 1   | 1 if the ray hits nothing within range                              |
    | 5*i + 2   | 1 if the first hit is an enemy                                      |
    | 5*i + 3   | 1 if the first hit is a friendly soldier                            |
    | 5*i + 4   | 1 if the first hit is a wall                                        |

    then ``5*rays + 0``: rounds in the magazine / ``weapon.magazine``; ``5*rays + 1``: 1 if a shot
    was fired since the last reload. Named percepts over this vector: :mod:`opfor.arena.percepts`.

    ## Rewards
    The paper's Table 1 (``rewards.*``): shooting an enemy +1, shooting an ally -4, firing and
    hitting nothing -2 (a dry fire with an empty magazine included), reloading with shots fired
    +1, reloading with no shots fired -2, walking into a boundary wall -10, once per contact
    (a contact that lasts many substeps or decisions is one hit; touching again is another).

    ## Starting State
    The agent at the centre with a heading uniform in [-pi, pi) and a full magazine. Soldiers are
    placed uniformly at random, at least ``soldiers.min_spacing`` apart, ``soldiers.wall_margin``
    from the walls and ``soldiers.spawn_clearance`` from the spawn; the first
    ``round(count * enemy_fraction)`` placed are enemies. All randomness comes from the env's
    seeded generator: the same seed gives the same trajectory, bit for bit.

    ## Episode Termination
    Terminated when every enemy is dead; truncated after ``episode_steps`` decisions. At either,
    ``info["episode_stats"]`` holds the episode's return, kills, friendly kills, misses, dry
    fires, wall hits and reloads.

    ## Arguments
    ``gymnasium.make("opfor/KillBox-v0", arena="arenas/killbox.yaml")`` or
    ``KillBoxEnv(config=ArenaConfig(...))``; with neither, the default kill-box.

    ## Version History
    - v0: first version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, config: ArenaConfig | None = None, arena: str | Path | None = None):
        if config is not None and arena is not None:
            raise ValueError("give either config or arena, not both")
        self.config = load_arena(arena) if arena is not None else (config or ArenaConfig())
        c = self.config
        self.n_rays = c.sensor.rays
        self.observation_space = spaces.Box(0.0, 1.0, (5 * self.n_rays + 2,), np.float32)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.percept_reader = PerceptReader(c)
        self._offsets = ray_offsets(self.n_rays, c.sensor.fov)
        self._walls = box_walls(c.size)
        n_enemies = round(c.soldiers.count * c.soldiers.enemy_fraction)
        # side[j]: 0 enemy, 1 friendly -- the offset of its class bit in a ray's one-hot.
        self._default_sides = np.array([0] * n_enemies + [1] * (c.soldiers.count - n_enemies), dtype=np.int64)
        self.soldier_side = self._default_sides
        self.soldier_x = np.zeros(c.soldiers.count)
        self.soldier_y = np.zeros(c.soldiers.count)
        self.alive = np.zeros(c.soldiers.count, dtype=np.bool_)
        self._n_enemies = n_enemies
        self._obs = np.zeros(self.observation_space.shape, np.float32)
        # Per action: (speed along the heading, turn per physics substep), computed once.
        a = c.agent
        turn = math.radians(a.turn_rate) * c.dt
        self._motion = [(0.0, 0.0)] * len(ACTIONS)
        self._motion[FORWARD] = (a.forward_speed, 0.0)
        self._motion[BACKWARD] = (-a.backward_speed, 0.0)
        self._motion[TURN_LEFT] = (0.0, turn)
        self._motion[TURN_RIGHT] = (0.0, -turn)
        self.space: pymunk.Space | None = None
        self.stats = EpisodeStats()
        self.last_events = 0
        self.last_shot: tuple[float, float, float, float] | None = None

    # -- geometry ----------------------------------------------------------------------------
    def _place_soldiers(self) -> None:
        s = self.config.soldiers
        lo, hi = s.wall_margin, self.config.size - s.wall_margin
        centre = self.config.size / 2
        xs = np.empty(s.count)
        ys = np.empty(s.count)
        placed = 0
        attempts = 0
        while placed < s.count:
            batch = self.np_random.uniform(lo, hi, size=(64, 2))
            for x, y in batch.tolist():
                attempts += 1
                if (x - centre) ** 2 + (y - centre) ** 2 < s.spawn_clearance**2:
                    continue
                if placed and _too_close(xs, ys, placed, x, y, s.min_spacing**2):
                    continue
                xs[placed] = x
                ys[placed] = y
                placed += 1
                if placed == s.count:
                    break
            if attempts > 10_000 * max(s.count, 1):
                raise RuntimeError(
                    f"could not place {s.count} soldiers {s.min_spacing} m apart; lower soldiers.count "
                    "or soldiers.min_spacing"
                )
        self.soldier_x = xs
        self.soldier_y = ys
        self.soldier_side = self._default_sides

    def _build_space(self, position: tuple[float, float]) -> None:
        c = self.config
        space = pymunk.Space()
        # Thick walls whose inner faces are the arena's edges: a body pushed at constant speed
        # tunnels through a zero-width segment, never through a metre of wall.
        r, lo, hi = _WALL_RADIUS, -_WALL_RADIUS, c.size + _WALL_RADIUS
        for a, b in (((lo, lo), (hi, lo)), ((hi, lo), (hi, hi)), ((hi, hi), (lo, hi)), ((lo, hi), (lo, lo))):
            wall = pymunk.Segment(space.static_body, a, b, r)
            wall.collision_type = _WALL
            wall.friction = 0.0
            space.add(wall)
        static, radius = space.static_body, c.soldiers.radius
        self._soldier_shapes = [
            pymunk.Circle(static, radius, offset=xy)
            for xy in zip(self.soldier_x.tolist(), self.soldier_y.tolist(), strict=True)
        ]
        # Chipmunk's setters directly: pymunk's property setters pass through a Python
        # __setattr__ hook, and a reset makes a hundred of these shapes.
        for shape in self._soldier_shapes:
            _chipmunk.cpShapeSetCollisionType(shape._shape, _SOLDIER)
            _chipmunk.cpShapeSetFriction(shape._shape, 0.0)
        space.add(*self._soldier_shapes)
        space.on_collision(_AGENT, _WALL, begin=self._on_wall_contact)
        self.space = space
        self._add_agent(position, (0.0, 0.0))

    def _add_agent(self, position: tuple[float, float], velocity: tuple[float, float]) -> None:
        """A new agent body in the space (the hot loop's handles included)."""
        body = pymunk.Body(1.0, float("inf"))
        body.position, body.velocity = position, velocity
        shape = pymunk.Circle(body, self.config.agent.radius)
        shape.collision_type = _AGENT
        shape.friction = 0.0
        self.space.add(body, shape)
        self.agent, self._agent_shape = body, shape
        # The hot loop calls Chipmunk through pymunk's own cffi handles: the same C functions
        # that Space.step and the Body properties call, without their Python bookkeeping
        # (add/remove queues, post-step callbacks, attribute hooks), which cost more than the
        # physics. Nothing is added or removed during a step, so that bookkeeping has nothing to do.
        self._cp_space = self.space._space
        self._cp_body = body._body

    def _on_wall_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        self._new_wall_contacts += 1

    # -- branching an episode --------------------------------------------------------------------
    def snapshot(self) -> ArenaSnapshot:
        """The episode's state now: :meth:`restore` it (any number of times) to branch the episode.

        ``copy.deepcopy`` of the env fails on pymunk's cffi handles, and a pickled pymunk space
        does not restore its cached contacts exactly (a restored agent pressed against a wall
        moved differently in 636 of 673 tries). So a snapshot holds plain fields only: with no
        contact cached, the agent's position and velocity are the whole physics; with one, the
        snapshot is the last contact-free decision (at the latest the reset) and the decisions
        taken since, which :meth:`restore` replays.
        """
        if self.space._get_arbiters():  # every contact Chipmunk keeps, touching or in persistence
            return ArenaSnapshot(self._clean, tuple(self._since_clean))
        p, v = self.agent.position, self.agent.velocity
        fields = {name: getattr(self, name) for name in self._BRANCH_FIELDS}
        fields |= {"alive": self.alive.copy(), "stats": replace(self.stats), "agent": (*p, *v)}
        fields["layout"] = self._layout
        self._clean, self._since_clean = fields, []
        return ArenaSnapshot(fields)

    def restore(self, snap: ArenaSnapshot) -> None:
        """Go back to a :meth:`snapshot`: the same actions then give the same steps.

        The snapshot may come from another env of the same arena config (branches side by side):
        the soldiers of its episode are placed here first.
        """
        fields = snap.fields
        if fields["layout"] is not self._layout:
            self._layout = fields["layout"]
            self.soldier_x, self.soldier_y, self.soldier_side = self._layout
            self._n_enemies = int(np.sum(self.soldier_side == 0))
            self.alive = np.ones(len(self.soldier_x), dtype=np.bool_)
            self._build_space(fields["agent"][:2])
        for name in self._BRANCH_FIELDS:
            setattr(self, name, fields[name])
        self.stats = replace(fields["stats"])
        for j in np.flatnonzero(self.alive != fields["alive"]):
            (self.space.add if fields["alive"][j] else self.space.remove)(self._soldier_shapes[j])
        self.alive = fields["alive"].copy()
        # A new body: the old one's contacts go with it, and so does the bias velocity its last
        # contact left (Chipmunk moves a body by it at the next step and exposes no setter).
        self.space.remove(self.agent, self._agent_shape)
        x, y, vx, vy = fields["agent"]
        self._add_agent((x, y), (vx, vy))
        self._clean, self._since_clean = fields, []
        for decision in snap.replay:
            self._decide(*decision)

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Place the soldiers and the agent from the seeded generator; return (obs, info).

        ``options`` can script a scenario instead (tests, tutorials, designers' test cases):
        ``soldiers`` a list of ``(x, y, "enemy" | "friendly")``, ``agent_position`` ``(x, y)``,
        ``agent_heading`` in degrees.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"soldiers", "agent_position", "agent_heading"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; known: soldiers, agent_position, agent_heading"
            )
        self._place_soldiers()
        self.heading = float(self.np_random.uniform(-math.pi, math.pi))
        if "soldiers" in options:
            scripted = list(options["soldiers"])
            self.soldier_x = np.array([float(x) for x, _, _ in scripted])
            self.soldier_y = np.array([float(y) for _, y, _ in scripted])
            self.soldier_side = np.array(
                [{"enemy": 0, "friendly": 1}[side] for _, _, side in scripted], np.int64
            )
        if "agent_heading" in options:
            self.heading = math.radians(float(options["agent_heading"]))
        self._n_enemies = int(np.sum(self.soldier_side == 0))
        self.alive = np.ones(len(self.soldier_x), dtype=np.bool_)
        # The episode's soldiers, one object: restore knows a snapshot of another episode by it.
        self._layout = (self.soldier_x, self.soldier_y, self.soldier_side)
        centre = self.config.size / 2
        self._build_space(tuple(options.get("agent_position", (centre, centre))))
        self.ammo = self.config.weapon.magazine
        self.shots_since_reload = 0
        self.enemies_left = self._n_enemies
        self.stats = EpisodeStats()
        self.last_events = 0
        self.last_shot = None
        self._new_wall_contacts = 0
        self._clean, self._since_clean = None, []
        self._clean = self.snapshot().fields
        return self._observe(), {}

    # What a decision changes besides the physics, the magazine's arrays and the stats (restore
    # copies those); everything else is fixed by the config or set at reset.
    _BRANCH_FIELDS = (
        "heading",
        "ammo",
        "shots_since_reload",
        "enemies_left",
        "last_events",
        "last_shot",
    )

    def _observe(self) -> np.ndarray:
        c = self.config
        p = _chipmunk.cpBodyGetPosition(self._cp_body)
        obs = self._obs
        sense(
            p.x,
            p.y,
            self.heading,
            self._offsets,
            c.sensor.range,
            self.soldier_x,
            self.soldier_y,
            self.alive,
            self.soldier_side,
            c.soldiers.radius,
            self._walls,
            obs,
        )
        obs[MAGAZINE] = self.ammo / c.weapon.magazine
        obs[-1] = 1.0 if self.shots_since_reload else 0.0
        return obs.copy()

    def _fire(self) -> float:
        c, st = self.config, self.stats
        if self.ammo == 0:
            st.dry_fires += 1
            self.last_events |= EVENT_DRY_FIRE
            return c.rewards.miss
        self.ammo -= 1
        self.shots_since_reload += 1
        p = self.agent.position
        dx, dy = math.cos(self.heading), math.sin(self.heading)
        t, j, _ = first_hit(
            p.x,
            p.y,
            dx,
            dy,
            c.weapon.range,
            self.soldier_x,
            self.soldier_y,
            self.alive,
            c.soldiers.radius,
            self._walls,
        )
        self.last_shot = (p.x, p.y, p.x + t * dx, p.y + t * dy)
        if j < 0:
            st.misses += 1
            self.last_events |= EVENT_MISS
            return c.rewards.miss
        self.alive[j] = False
        self.space.remove(self._soldier_shapes[j])
        if self.soldier_side[j] == 0:
            self.enemies_left -= 1
            st.kills += 1
            self.last_events |= EVENT_KILL
            return c.rewards.enemy_kill
        st.friendly_kills += 1
        self.last_events |= EVENT_FRIENDLY_KILL
        return c.rewards.friendly_kill

    def _reload(self) -> float:
        c = self.config
        self.stats.reloads += 1
        shots, self.shots_since_reload, self.ammo = self.shots_since_reload, 0, c.weapon.magazine
        if shots:
            self.last_events |= EVENT_RELOAD
            return c.rewards.reload_with_shots
        self.last_events |= EVENT_BAD_RELOAD
        return c.rewards.reload_without_shots

    def step(self, action: int):
        """Carry out one decision; return (obs, reward, terminated, truncated, info)."""
        a = int(action)
        if not 0 <= a < len(ACTIONS):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        speed, turn = self._motion[a]
        return self._decide(a == FIRE, a == RELOAD, speed, turn)

    def _decide(self, fire: bool, reload: bool, speed: float, turn: float):
        """One decision of any action space: fire or reload, then move at ``speed`` m/s along the
        heading, turning ``turn`` radians per physics substep (the continuous kill-box shares it)."""
        c = self.config
        self._since_clean.append((fire, reload, speed, turn))
        self.last_events = 0
        self.last_shot = None
        reward = self._fire() if fire else self._reload() if reload else 0.0
        body, space, dt = self._cp_body, self._cp_space, c.dt
        set_velocity, space_step = _chipmunk.cpBodySetVelocity, _chipmunk.cpSpaceStep
        self._new_wall_contacts = 0
        heading = self.heading
        for _ in range(c.process_interval):
            heading += turn
            set_velocity(body, (speed * math.cos(heading), speed * math.sin(heading)))
            space_step(space, dt)
        self.heading = math.remainder(heading, math.tau)
        if self._new_wall_contacts:
            reward += c.rewards.wall_hit * self._new_wall_contacts
            self.stats.wall_hits += self._new_wall_contacts
            self.last_events |= EVENT_WALL_HIT
        st = self.stats
        st.steps += 1
        st.episode_return += reward
        terminated = self._n_enemies > 0 and self.enemies_left == 0
        truncated = not terminated and st.steps >= c.episode_steps
        info = {"episode_stats": asdict(st)} if terminated or truncated else {}
        return self._observe(), reward, terminated, truncated, info

    # -- for behaviors and inspection ----------------------------------------------------------
    def percepts(self, obs: np.ndarray) -> dict[str, float]:
        """The named percepts of an observation of this arena."""
        return self.percept_reader.as_dict(obs)

    @property
    def agent_pose(self) -> tuple[float, float, float]:
        """The agent's (x, y, heading in radians)."""
        p = self.agent.position
        return p.x, p.y, self.heading
