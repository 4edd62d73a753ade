"""KillBoxEnv.snapshot / restore: a restored episode goes on bit for bit as the original did."""

from __future__ import annotations

import numpy as np

from opfor.arena import KillBoxEnv, episode_seed
from opfor.arena.killbox import EVENT_KILL, EVENT_WALL_HIT, FORWARD


def _play(env: KillBoxEnv, actions: np.ndarray):
    """Step through ``actions`` (until the episode ends); per step its snapshot before and outcome."""
    snaps, steps = [], []
    for a in actions:
        snaps.append(env.snapshot())
        obs, reward, terminated, truncated, _ = env.step(int(a))
        steps.append((obs, reward, env.last_events, terminated, truncated, env.stats.wall_hits))
        if terminated or truncated:
            break
    return snaps, steps


def test_restore_then_the_same_actions_give_the_same_steps():
    env = KillBoxEnv()
    rng = np.random.default_rng(0)
    branched = in_contact = events = 0
    for episode in range(4):
        env.reset(seed=episode_seed(7, episode))
        actions = rng.integers(0, 7, 500)
        actions[rng.random(500) < 0.5] = FORWARD  # into walls and soldiers, often
        snaps, steps = _play(env, actions)
        for t in range(0, len(steps), 5):
            env.restore(snaps[t])
            in_contact += bool(snaps[t].replay)
            for k in range(t, min(len(steps), t + 25)):
                obs, reward, terminated, truncated, _ = env.step(int(actions[k]))
                outcome = (reward, env.last_events, terminated, truncated, env.stats.wall_hits)
                assert outcome == steps[k][1:], (episode, t, k)
                assert np.array_equal(obs, steps[k][0]), (episode, t, k)
                events |= env.last_events
            branched += 1
    # The branches went through what makes the physics hard to copy: contacts and kills.
    assert in_contact > 20 and events & EVENT_WALL_HIT and events & EVENT_KILL
    assert branched > 300


def test_a_snapshot_restores_any_number_of_times_after_other_branches():
    env = KillBoxEnv()
    obs0, _ = env.reset(seed=episode_seed(3, 0))
    snap = env.snapshot()
    outcomes = []
    for branch in (FORWARD, 4, FORWARD):
        env.restore(snap)
        for _ in range(200):  # long enough to reach a wall
            obs, *_ = env.step(branch)
        outcomes.append((obs, env.stats.wall_hits, env.stats.episode_return))
    assert np.array_equal(outcomes[0][0], outcomes[2][0]) and outcomes[0][1:] == outcomes[2][1:]
    assert outcomes[0][1] > 0  # the forward branch hit a wall
    env.restore(snap)
    assert env.stats.steps == 0 and np.array_equal(env._observe(), obs0)


def test_a_snapshot_restores_into_another_env_of_the_arena():
    played, other = KillBoxEnv(), KillBoxEnv()
    played.reset(seed=episode_seed(5, 0))
    other.reset(seed=episode_seed(5, 1))  # another episode's soldiers
    for _ in range(30):
        played.step(FORWARD)
    snap = played.snapshot()
    other.restore(snap)
    for action in [FORWARD] * 80 + [4, 5, 5, 6] * 10:
        a, b = played.step(action), other.step(action)
        assert np.array_equal(a[0], b[0]) and a[1:4] == b[1:4]
    assert played.stats == other.stats and played.stats.wall_hits + played.stats.kills > 0
