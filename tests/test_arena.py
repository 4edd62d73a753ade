"""The kill-box env: API conformance, determinism, the reward table row by row, sensor geometry."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pymunk
import pytest

from opfor.arena import ACTIONS, ENV_ID, ArenaConfig, KillBoxEnv, episode_seed, load_arena
from opfor.arena.killbox import BACKWARD, FIRE, FORWARD, NOOP, RELOAD, TURN_LEFT
from opfor.arena.raycast import (
    HIT_ENEMY,
    HIT_FRIENDLY,
    HIT_NONE,
    HIT_WALL,
    box_walls,
    first_hit,
    ray_offsets,
    sense,
)

ARENA_PATH = Path(__file__).resolve().parents[1] / "arenas" / "killbox.yaml"


def test_shipped_arena_is_the_default_config():
    assert load_arena(ARENA_PATH) == ArenaConfig()


def test_gymnasium_check_env_passes_without_warnings():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(KillBoxEnv(), skip_render_check=True)


def test_sb3_check_env_passes_without_warnings():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(KillBoxEnv(), warn=True)


def test_registered_id_makes_the_env():
    env = gym.make(ENV_ID, arena=str(ARENA_PATH))
    obs, _ = env.reset(seed=1)
    assert obs.shape == (5 * ArenaConfig().sensor.rays + 2,)
    assert env.action_space.n == len(ACTIONS) == 7


def _trajectory(seed: int, steps: int = 400):
    env = KillBoxEnv()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs]
    for a in rng.integers(0, 7, size=steps):
        obs, r, term, trunc, _ = env.step(int(a))
        out.append(np.append(obs, [r, term, trunc, *env.agent_pose]))
        if term or trunc:
            break
    return out


def test_same_seed_same_trajectory_bit_for_bit():
    a, b = _trajectory(7), _trajectory(7)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.tobytes() == y.tobytes()


def test_different_seeds_differ():
    assert _trajectory(1)[0].tobytes() != _trajectory(2)[0].tobytes()


def test_episode_seed_is_stable_and_distinct():
    assert episode_seed(0, 0) == episode_seed(0, 0)
    assert len({episode_seed(s, k) for s in range(3) for k in range(50)}) == 150


def test_soldier_placement_respects_spacing_and_clearance():
    cfg = ArenaConfig()
    env = KillBoxEnv(cfg)
    env.reset(seed=3)
    xy = np.stack([env.soldier_x, env.soldier_y], axis=1)
    assert len(xy) == 100 and int(np.sum(env.soldier_side == 0)) == 50
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
    assert d.min() >= cfg.soldiers.min_spacing
    assert np.linalg.norm(xy - 50.0, axis=1).min() >= cfg.soldiers.spawn_clearance
    assert xy.min() >= cfg.soldiers.wall_margin and xy.max() <= 100 - cfg.soldiers.wall_margin


def scenario(soldiers, heading=0.0, position=(50.0, 50.0), **config_changes):
    env = KillBoxEnv(replace(ArenaConfig(), **config_changes))
    obs, _ = env.reset(
        seed=0, options={"soldiers": soldiers, "agent_heading": heading, "agent_position": position}
    )
    return env, obs


# -- Table 1, row by row ----------------------------------------------------------------------


def test_shooting_an_enemy_is_plus_one_and_removes_it():
    env, obs = scenario([(60, 50, "enemy"), (70, 70, "enemy")])
    assert env.percepts(obs)["enemy_ahead"] == 1.0
    obs, r, term, _, _ = env.step(FIRE)
    assert r == 1.0 and not term and env.stats.kills == 1 and not env.alive[0]
    assert env.percepts(obs)["enemy_ahead"] == 0.0  # it left the arena: the ray no longer sees it


def test_shooting_an_ally_is_minus_four():
    env, _ = scenario([(60, 50, "friendly"), (10, 10, "enemy")])
    _, r, _, _, _ = env.step(FIRE)
    assert r == -4.0 and env.stats.friendly_kills == 1


def test_firing_at_nothing_is_minus_two():
    env, _ = scenario([(50, 80, "enemy")], heading=0.0)
    _, r, _, _, _ = env.step(FIRE)
    assert r == -2.0 and env.stats.misses == 1


def test_dry_fire_is_minus_two():
    env, _ = scenario([(50, 80, "enemy")], weapon=replace(ArenaConfig().weapon, magazine=1))
    env.step(FIRE)
    _, r, _, _, _ = env.step(FIRE)
    assert r == -2.0 and env.stats.dry_fires == 1 and env.stats.misses == 1


def test_reload_with_shots_fired_is_plus_one():
    env, _ = scenario([(50, 80, "enemy")])
    env.step(FIRE)
    obs, r, _, _, _ = env.step(RELOAD)
    assert r == 1.0
    assert env.percepts(obs)["magazine_full"] == 1.0 and env.percepts(obs)["shots_fired"] == 0.0


def test_reload_with_no_shots_fired_is_minus_two():
    env, _ = scenario([(50, 80, "enemy")])
    _, r, _, _, _ = env.step(RELOAD)
    assert r == -2.0


def test_wall_hit_is_minus_ten_once_per_contact():
    env, _ = scenario([(50, 80, "enemy")], position=(97.0, 50.0), heading=0.0)
    rewards = [env.step(FORWARD)[1] for _ in range(20)]
    assert rewards.count(-10.0) == 1, rewards  # pressing on for many decisions is one contact
    assert env.stats.wall_hits == 1
    for _ in range(5):
        env.step(BACKWARD)
    rewards = [env.step(FORWARD)[1] for _ in range(10)]
    assert rewards.count(-10.0) == 1  # leaving and touching again is a new contact
    assert env.stats.wall_hits == 2


def test_other_actions_are_free():
    env, _ = scenario([(50, 80, "enemy")])
    for a in (NOOP, FORWARD, BACKWARD, TURN_LEFT):
        assert env.step(a)[1] == 0.0


def test_terminates_when_every_enemy_is_dead_with_stats():
    env, _ = scenario([(60, 50, "enemy"), (50, 80, "friendly")])
    _, _, term, trunc, info = env.step(FIRE)
    assert term and not trunc
    assert info["episode_stats"]["kills"] == 1 and info["episode_stats"]["steps"] == 1


def test_truncates_at_episode_steps():
    env = KillBoxEnv(replace(ArenaConfig(), episode_steps=5))
    env.reset(seed=0)
    flags = [env.step(NOOP)[2:4] for _ in range(5)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_turning_follows_turn_rate_and_process_interval():
    cfg = ArenaConfig()
    env, _ = scenario([(10, 10, "enemy")], heading=0.0)
    env.step(TURN_LEFT)
    assert env.agent_pose[2] == pytest.approx(
        math.radians(cfg.agent.turn_rate) * cfg.dt * cfg.process_interval
    )


# -- sensor -----------------------------------------------------------------------------------


def test_observation_layout_matches_the_docstring():
    _, obs = scenario([(60, 50, "enemy"), (50, 60, "friendly")], heading=0.0)
    rays = ArenaConfig().sensor.rays
    centre = rays // 2
    assert obs[5 * centre] == pytest.approx((10 - 0.75) / 30)
    assert obs[5 * centre + 1 : 5 * centre + 5].tolist() == [0, 1, 0, 0]
    assert obs[5 * rays] == 1.0 and obs[5 * rays + 1] == 0.0
    assert set(obs[: 5 * rays].reshape(rays, 5)[:, 1:].sum(axis=1).tolist()) == {1.0}  # one-hot per ray


def test_ray_kernel_agrees_with_pymunk_segment_queries():
    rng = np.random.default_rng(0)
    walls = box_walls(100.0)
    for trial in range(30):
        n = 40
        sx, sy = rng.uniform(5, 95, n), rng.uniform(5, 95, n)
        alive = rng.random(n) > 0.2
        space = pymunk.Space()
        shapes = {}
        for j in range(n):
            if alive[j]:
                shapes[pymunk.Circle(space.static_body, 0.75, offset=(sx[j], sy[j]))] = j
        for x0, y0, x1, y1 in walls.tolist():
            shapes[pymunk.Segment(space.static_body, (x0, y0), (x1, y1), 0.0)] = -1
        space.add(*shapes)
        px, py = rng.uniform(10, 90, 2)
        for a in ray_offsets(11, 120.0) + rng.uniform(-np.pi, np.pi):
            dx, dy = math.cos(a), math.sin(a)
            t, j, wall = first_hit(px, py, dx, dy, 30.0, sx, sy, alive, 0.75, walls)
            q = space.segment_query_first((px, py), (px + 30 * dx, py + 30 * dy), 0.0, pymunk.ShapeFilter())
            if q is None:
                assert j == -1 and not wall and t == 30.0
            else:
                assert shapes[q.shape] == (j if j >= 0 else -1), trial
                assert t == pytest.approx(q.alpha * 30.0, abs=1e-6)
                assert wall == (shapes[q.shape] == -1)


@pytest.mark.parametrize("rays,fov", [(41, 120.0), (11, 120.0), (1, 0.0), (64, 360.0), (7, 300.0)])
def test_sensor_answers_what_each_ray_hits_first(rays, fov):
    # sense() skips soldiers a ray cannot reach; it must answer exactly what first_hit answers
    # per ray, including soldiers at the edge of the range, crowds, and an agent inside a soldier.
    rng = np.random.default_rng(rays)
    walls = box_walls(100.0)
    offsets = ray_offsets(rays, fov)
    side = np.array([0, 1] * 60)
    for trial in range(200):
        px, py = rng.uniform(2, 98, 2)
        heading = rng.uniform(-2 * np.pi, 2 * np.pi)
        r = rng.uniform(5, 40, 120) if trial % 2 else np.full(120, 30.75 + rng.uniform(-0.01, 0.01))
        a = rng.uniform(-np.pi, np.pi, 120)
        sx, sy = px + r * np.cos(a), py + r * np.sin(a)
        sx[0], sy[0] = px + 0.3, py
        alive = rng.random(120) > 0.3
        out = np.zeros(5 * rays + 2, dtype=np.float32)
        sense(px, py, heading, offsets, 30.0, sx, sy, alive, side, 0.75, walls, out)
        for i, off in enumerate(offsets):
            t, j, wall = first_hit(
                px, py, math.cos(heading + off), math.sin(heading + off), 30.0, sx, sy, alive, 0.75, walls
            )
            expected = np.zeros(5, dtype=np.float32)
            expected[0] = t / 30.0
            expected[4 if wall else (2 + side[j] if j >= 0 else 1)] = 1.0
            np.testing.assert_array_equal(out[5 * i : 5 * i + 5], expected, err_msg=f"trial {trial} ray {i}")


def test_hit_classes_constants_match_one_hot_order():
    assert (HIT_NONE, HIT_ENEMY, HIT_FRIENDLY, HIT_WALL) == (0, 1, 2, 3)


def test_percepts_left_right_and_blocked():
    env, obs = scenario([(55, 55, "enemy"), (55, 45, "friendly")], heading=0.0)
    p = env.percepts(obs)
    assert p["enemy_left"] == 1.0 and p["enemy_right"] == 0.0
    assert p["friendly_right"] == 1.0 and p["friendly_left"] == 0.0
    assert p["blocked_ahead"] == 0.0 and p["ammo"] == 10.0
    env, obs = scenario([(52.5, 50, "friendly"), (10, 10, "enemy")], heading=0.0)
    p = env.percepts(obs)
    assert p["blocked_ahead"] == 1.0 and p["friendly_ahead"] == 1.0
    assert p["ahead_distance"] == pytest.approx(1.75)


def test_blocked_ahead_looks_only_within_block_angle():
    """A soldier 2.8 m away, 25 degrees off the heading: inside a 12-degree cone, outside a 6-degree one."""
    a = math.radians(25)
    soldiers = [(50 + 2.8 * math.cos(a), 50 + 2.8 * math.sin(a), "friendly"), (10, 10, "enemy")]
    narrow = replace(ArenaConfig().sensor, block_angle=6.0)
    wide = replace(ArenaConfig().sensor, block_angle=12.0)
    assert (narrow.block_rays, wide.block_rays) == (2, 4)  # rays 3 degrees apart
    assert replace(wide, rays=11).block_rays == 1  # rays 12 degrees apart: the three central ones
    for sensor, blocked in ((narrow, 0.0), (wide, 1.0)):
        env, obs = scenario(soldiers, heading=0.0, sensor=sensor)
        assert env.percepts(obs)["blocked_ahead"] == blocked


def test_bad_reset_option_is_refused():
    with pytest.raises(ValueError, match="unknown reset options"):
        KillBoxEnv().reset(seed=0, options={"agent_speed": 3})
