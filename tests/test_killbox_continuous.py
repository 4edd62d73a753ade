"""The continuous kill-box: env checkers, determinism, and the mapping that makes any authored behavior
a continuous demonstrator by reproducing the discrete kill-box's trajectory bit for bit."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from opfor.arena import ACTIONS, CONTINUOUS_ENV_ID, VOCABULARY, KillBoxEnv, episode_seed, register_envs
from opfor.arena.continuous import DISCRETE_TO_CONTINUOUS, KillBoxContinuousEnv, continuous_actions
from opfor.behavior import load_behavior

SOLDIERS = [(57.0, 50.0, "enemy"), (50.0, 60.0, "friendly"), (40.0, 45.0, "enemy")]


def test_registered_beside_the_discrete_kill_box():
    register_envs()
    env = gym.make(CONTINUOUS_ENV_ID)
    assert isinstance(env.unwrapped, KillBoxContinuousEnv)
    assert env.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    assert env.observation_space == KillBoxEnv().observation_space
    assert env.unwrapped.action_names == ("turn", "speed", "trigger", "reload")


def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    register_envs()
    check_env(gym.make(CONTINUOUS_ENV_ID, render_mode="rgb_array").unwrapped)


def test_sb3_env_checker():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(KillBoxContinuousEnv(), warn=True)


def _roll(env: gym.Env, actions: np.ndarray, seed: int) -> tuple[np.ndarray, list[float]]:
    obs, _ = env.reset(seed=seed)
    seen, rewards = [obs], []
    for a in actions:
        obs, r, terminated, truncated, _ = env.step(a)
        seen.append(obs)
        rewards.append(r)
        if terminated or truncated:
            break
    return np.array(seen), rewards


def test_deterministic(small_arena):
    actions = np.random.default_rng(0).uniform(-1, 1, (150, 4)).astype(np.float32)
    a = _roll(KillBoxContinuousEnv(config=small_arena), actions, seed=5)
    b = _roll(KillBoxContinuousEnv(config=small_arena), actions, seed=5)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    c = _roll(KillBoxContinuousEnv(config=small_arena), actions, seed=6)
    assert not np.array_equal(a[0][:1], c[0][:1])


@pytest.mark.parametrize("seed", [0, 1])
def test_mapping_reproduces_the_reference_state_machine(fsm, small_arena, seed):
    """The reference behavior through the mapping: same observations, rewards, events and pose each step."""
    discrete, continuous = KillBoxEnv(config=small_arena), KillBoxContinuousEnv(config=small_arena)
    s = episode_seed(seed, 0)
    o1, _ = discrete.reset(seed=s)
    o2, _ = continuous.reset(seed=s)
    fsm.reset()
    used = set()
    for _ in range(small_arena.episode_steps):
        a = fsm.act(discrete.percept_reader.read(o1))
        used.add(a)
        o1, r1, te1, tr1, i1 = discrete.step(a)
        o2, r2, te2, tr2, i2 = continuous.step(continuous_actions(a))
        assert np.array_equal(o1, o2) and r1 == r2 and (te1, tr1) == (te2, tr2)
        assert discrete.last_events == continuous.last_events
        assert discrete.agent_pose == continuous.agent_pose
        if te1 or tr1:
            assert i1 == i2
            break
    assert len(used) >= 5  # the episode exercised most of the actions


def test_every_discrete_action_maps_exactly():
    """Each action from a scripted scene, including fire (a kill), reload and walking into soldiers."""
    for a in range(len(ACTIONS)):
        envs = KillBoxEnv(), KillBoxContinuousEnv()
        obs = [e.reset(seed=3, options={"soldiers": SOLDIERS, "agent_heading": 0.0})[0] for e in envs]
        for _ in range(12):
            d, c = envs[0].step(a), envs[1].step(DISCRETE_TO_CONTINUOUS[a])
            assert np.array_equal(d[0], c[0]) and d[1:4] == c[1:4], ACTIONS[a]
        assert envs[0].stats == envs[1].stats
    assert np.array_equal(obs[0], obs[1])


def test_continuous_control_moves_turns_and_shoots_at_once():
    env = KillBoxContinuousEnv()
    env.reset(seed=0, options={"soldiers": SOLDIERS, "agent_heading": 0.0})
    _, reward, *_ = env.step(np.array([0.5, 0.5, 1.0, -1.0], np.float32))
    assert reward == env.config.rewards.enemy_kill  # the enemy straight ahead, at 7 m
    x, _, heading = env.agent_pose
    c = env.config
    t = c.decision_seconds
    assert heading == pytest.approx(np.radians(0.5 * c.agent.turn_rate) * t)
    assert x - 50.0 == pytest.approx(0.5 * c.agent.forward_speed * t, rel=0.05)
    # Half speed backwards is half of backward_speed; trigger and reload together: the larger acts.
    env.step(np.array([0.0, -0.5, -1.0, -1.0], np.float32))
    assert env.agent_pose[0] < x
    _, reward, *_ = env.step(np.array([0.0, 0.0, 0.2, 0.9], np.float32))
    assert reward == c.rewards.reload_with_shots and env.ammo == c.weapon.magazine


def test_out_of_range_actions_clip_and_malformed_ones_are_refused():
    env = KillBoxContinuousEnv()
    env.reset(seed=0)
    other = KillBoxContinuousEnv()
    other.reset(seed=0)
    assert np.array_equal(
        env.step(np.array([3.0, 9.0, -5, -5]))[0], other.step(np.array([1.0, 1.0, -1, -1]))[0]
    )
    with pytest.raises(ValueError, match="not in"):
        env.step(np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="not in"):
        env.step(np.array([np.nan, 0, 0, 0]))


def test_render_draws_the_arena():
    env = KillBoxContinuousEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (640, 640, 3) and frame.dtype == np.uint8
    reds = np.sum((frame[..., 0] > 180) & (frame[..., 1] < 80) & (frame[..., 2] < 80))
    assert reds > 50 * 20  # fifty enemy discs
    assert KillBoxContinuousEnv().render() is None


def test_any_authored_behavior_seeds_continuous_control(small_arena, tmp_path):
    """The behavior tree too: its recording's actions, mapped, replay its continuous episode."""
    from tests.conftest import ROOT

    bt = load_behavior(ROOT / "behaviors" / "killbox_bt.yaml", VOCABULARY)
    discrete, continuous = KillBoxEnv(config=small_arena), KillBoxContinuousEnv(config=small_arena)
    o1, _ = discrete.reset(seed=9)
    continuous.reset(seed=9)
    bt.reset()
    for _ in range(small_arena.episode_steps):
        a = bt.act(discrete.percept_reader.read(o1))
        o1, r1, te, tr, _ = discrete.step(a)
        o2, r2, *_ = continuous.step(continuous_actions(a))
        assert np.array_equal(o1, o2) and r1 == r2
        if te or tr:
            break
