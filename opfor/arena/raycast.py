"""Compiled geometry for the sensor and the rifle: exact ray/circle and ray/segment intersection.

pymunk moves the agent and resolves its contacts; these kernels answer "what does a ray from the
agent hit first". pymunk's own ``segment_query_first`` gives the same answers (a test checks it)
but costs ~2.7 us per ray through cffi, which made eleven rays most of a decision's time.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

HIT_NONE, HIT_ENEMY, HIT_FRIENDLY, HIT_WALL = 0, 1, 2, 3


@njit(cache=True, fastmath=False)
def circle_entry(ox, oy, dx, dy, radius, best):  # pragma: no cover - compiled
    """Distance along a ray to a circle centred (ox, oy) from its origin, if nearer than ``best``; else -1."""
    proj = ox * dx + oy * dy
    if proj <= 0.0 or proj - radius > best:
        return -1.0
    r2 = radius * radius
    perp2 = ox * ox + oy * oy - proj * proj
    if perp2 >= r2:
        return -1.0
    t = max(proj - math.sqrt(r2 - perp2), 0.0)
    return t if t < best else -1.0


@njit(cache=True, fastmath=False, error_model="numpy")
def wall_entry(px, py, dx, dy, walls, best):  # pragma: no cover - compiled
    """Distance along a ray to the nearest wall segment nearer than ``best``: (t, hit a wall)."""
    wall = False
    for k in range(walls.shape[0]):
        ax = walls[k, 0]
        ay = walls[k, 1]
        ex = walls[k, 2] - ax
        ey = walls[k, 3] - ay
        denom = dx * ey - dy * ex
        if denom == 0.0:
            continue
        qx = ax - px
        qy = ay - py
        t = (qx * ey - qy * ex) / denom
        if t >= 0.0 and t < best:
            u = (qx * dy - qy * dx) / denom
            if 0.0 <= u <= 1.0:
                best = t
                wall = True
    return best, wall


@njit(cache=True, fastmath=False)
def first_hit(px, py, dx, dy, max_range, sx, sy, alive, radius, walls):  # pragma: no cover - compiled
    """Distance and target of the first thing on a ray: (t, soldier index or -1, hit a wall)."""
    best = max_range
    best_j = -1
    for j in range(sx.shape[0]):
        if alive[j]:
            t = circle_entry(sx[j] - px, sy[j] - py, dx, dy, radius, best)
            if t >= 0.0:
                best = t
                best_j = j
    best, wall = wall_entry(px, py, dx, dy, walls, best)
    return best, -1 if wall else best_j, wall


@njit(cache=True, error_model="numpy")
def sense(px, py, heading, offsets, max_range, sx, sy, alive, side, radius, walls, out):  # pragma: no cover
    """Write each ray's [distance/range, none, enemy, friendly, wall] into ``out[5*i : 5*i+5]``.

    Same answers as :func:`first_hit` per ray, but each soldier is tested only against the rays
    that can reach it: one out of range never, one in range only on the rays within its angular
    radius (plus one ray of margin either side). With 41 rays and 100 soldiers that is a few
    hundred ray/circle tests instead of 4,100. Each ray's direction is computed once.
    """
    n = offsets.shape[0]
    cos_a = np.empty(n)
    sin_a = np.empty(n)
    for i in range(n):
        a = heading + offsets[i]
        cos_a[i] = math.cos(a)
        sin_a[i] = math.sin(a)
    best = np.full(n, max_range)
    best_j = np.full(n, -1)
    r2 = radius * radius
    # Margin on the cut: a soldier that far away cannot be hit before max_range, rounding included.
    reach = max_range + 2.0 * radius
    spacing = (offsets[0] - offsets[n - 1]) / (n - 1) if n > 1 else 0.0
    for j in range(sx.shape[0]):
        if not alive[j]:
            continue
        ox = sx[j] - px
        oy = sy[j] - py
        d2 = ox * ox + oy * oy
        if d2 > reach * reach:
            continue
        lo = 0
        hi = n - 1
        if spacing > 0.0 and d2 > r2:
            # The soldier's bearing relative to the heading, wrapped into [-pi, pi] (a rounding
            # error here moves the interval by far less than its one ray of margin).
            rel = math.atan2(oy, ox) - heading
            while rel > math.pi:
                rel -= 2.0 * math.pi
            while rel < -math.pi:
                rel += 2.0 * math.pi
            half_width = math.asin(radius / math.sqrt(d2))
            # Near the back of a wide field of view the interval could wrap: test every ray there.
            if abs(rel) + half_width + spacing < math.pi:
                lo = max(0, math.floor((offsets[0] - rel - half_width) / spacing) - 1)
                hi = min(n - 1, math.ceil((offsets[0] - rel + half_width) / spacing) + 1)
        for i in range(lo, hi + 1):
            t = circle_entry(ox, oy, cos_a[i], sin_a[i], radius, best[i])
            if t >= 0.0:
                best[i] = t
                best_j[i] = j
    for i in range(n):
        t, wall = wall_entry(px, py, cos_a[i], sin_a[i], walls, best[i])
        base = 5 * i
        out[base] = t / max_range
        out[base + 1] = 0.0
        out[base + 2] = 0.0
        out[base + 3] = 0.0
        out[base + 4] = 0.0
        if wall:
            out[base + 4] = 1.0
        elif best_j[i] >= 0:
            out[base + 2 + side[best_j[i]]] = 1.0
        else:
            out[base + 1] = 1.0


def ray_offsets(rays: int, fov_degrees: float) -> np.ndarray:
    """Angles of the rays relative to the heading, leftmost (counter-clockwise) first."""
    if rays == 1:
        return np.zeros(1)
    half = math.radians(fov_degrees) / 2
    return np.linspace(half, -half, rays)


def box_walls(size: float) -> np.ndarray:
    """The four boundary walls of a ``size`` x ``size`` square as segments (x0, y0, x1, y1)."""
    s = float(size)
    return np.array([[0, 0, s, 0], [s, 0, s, s], [s, s, 0, s], [0, s, 0, 0]], dtype=np.float64)
