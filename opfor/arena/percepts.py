"""Percepts: the named facts a designer's conditions read, computed from the observation alone.

Because a behavior decides only from percepts, and percepts only from the observation, a policy
that sees the observation can in principle learn any behavior written in this vocabulary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from opfor.arena.config import ArenaConfig


@dataclass(frozen=True)
class Percept:
    """One named percept: its kind (bool or number), unit and meaning."""

    name: str
    kind: str
    description: str


PERCEPTS: tuple[Percept, ...] = (
    Percept("enemy_ahead", "bool", "the ray on the heading (the line of fire) hits an enemy first"),
    Percept("friendly_ahead", "bool", "the ray on the heading hits a friendly soldier first"),
    Percept("wall_ahead", "bool", "the ray on the heading hits a wall within sensor range"),
    Percept(
        "blocked_ahead",
        "bool",
        "a ray within block_angle of the heading hits anything closer than block_distance",
    ),
    Percept("enemy_left", "bool", "a ray left of the heading sees an enemy"),
    Percept("enemy_right", "bool", "a ray right of the heading sees an enemy"),
    Percept("friendly_left", "bool", "a ray left of the heading sees a friendly soldier"),
    Percept("friendly_right", "bool", "a ray right of the heading sees a friendly soldier"),
    Percept("enemies_visible", "number", "how many rays see an enemy"),
    Percept("friendlies_visible", "number", "how many rays see a friendly soldier"),
    Percept("enemy_distance", "number", "metres to the nearest enemy any ray sees (sensor range if none)"),
    Percept(
        "ahead_distance", "number", "metres to whatever the ray on the heading hits (sensor range if none)"
    ),
    Percept("ammo", "number", "rounds left in the magazine"),
    Percept("magazine_empty", "bool", "no rounds left"),
    Percept("magazine_full", "bool", "the magazine is full"),
    Percept("shots_fired", "bool", "a shot was fired since the last reload"),
)
PERCEPT_NAMES: tuple[str, ...] = tuple(p.name for p in PERCEPTS)


@njit(cache=True)
def _percepts(obs, rays, sensor_range, block_frac, block_rays, magazine, out):  # pragma: no cover - compiled
    centre = rays // 2
    c = 5 * centre
    out[0] = obs[c + 2]
    out[1] = obs[c + 3]
    out[2] = obs[c + 4]
    blocked = 0.0
    for i in range(centre - block_rays, centre + block_rays + 1):
        if obs[5 * i + 1] == 0.0 and obs[5 * i] < block_frac:
            blocked = 1.0
    out[3] = blocked
    el = er = fl = fr = 0.0
    ne = nf = 0.0
    nearest = 1.0
    for i in range(rays):
        e = obs[5 * i + 2]
        f = obs[5 * i + 3]
        ne += e
        nf += f
        if e > 0.0 and obs[5 * i] < nearest:
            nearest = obs[5 * i]
        if i < centre:
            el = max(el, e)
            fl = max(fl, f)
        elif i > centre:
            er = max(er, e)
            fr = max(fr, f)
    out[4] = el
    out[5] = er
    out[6] = fl
    out[7] = fr
    out[8] = ne
    out[9] = nf
    out[10] = nearest * sensor_range
    out[11] = obs[c] * sensor_range
    ammo = round(obs[5 * rays] * magazine)
    out[12] = ammo
    out[13] = 1.0 if ammo == 0 else 0.0
    out[14] = 1.0 if ammo == magazine else 0.0
    out[15] = obs[5 * rays + 1]


class PerceptReader:
    """Turns observations of one arena into percept values, in the order of :data:`PERCEPT_NAMES`."""

    names: tuple[str, ...] = PERCEPT_NAMES

    def __init__(self, config: ArenaConfig):
        s = config.sensor
        self._args = (s.rays, s.range, s.block_distance / s.range, s.block_rays, config.weapon.magazine)
        self._out = np.zeros(len(PERCEPTS))

    def read(self, obs: np.ndarray) -> list[float]:
        """Percept values of one observation, as a list indexed like :data:`PERCEPT_NAMES`."""
        _percepts(obs, *self._args, self._out)
        return self._out.tolist()

    def as_dict(self, obs: np.ndarray) -> dict[str, float]:
        """Percept values of one observation by name."""
        return dict(zip(self.names, self.read(obs), strict=True))
