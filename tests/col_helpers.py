"""Demonstrations for the CoL tests, built directly: random-action Pendulum, a noisy heuristic lander."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from opfor.col.demos import Demonstrations


def play(env: gym.Env, policy, episodes: int, seed: int, source: str = "test") -> Demonstrations:
    """``episodes`` episodes of ``policy(obs, rng)`` in ``env`` as Demonstrations."""
    cols: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "term", "trunc", "ep")}
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        while True:
            act = np.asarray(policy(obs, rng), dtype=np.float32)
            nxt, rew, term, trunc, _ = env.step(act)
            for k, v in zip(cols, (obs, act, rew, nxt, term, trunc, ep), strict=True):
                cols[k].append(v)
            obs = nxt
            if term or trunc:
                break
    return Demonstrations(
        observations=np.asarray(cols["obs"], np.float32),
        actions=np.asarray(cols["act"], np.float32),
        rewards=np.asarray(cols["rew"], np.float32),
        next_observations=np.asarray(cols["next"], np.float32),
        terminated=np.asarray(cols["term"], bool),
        truncated=np.asarray(cols["trunc"], bool),
        episode=np.asarray(cols["ep"], np.int64),
        observation_space=env.observation_space,
        action_space=env.action_space,
        source=source,
    )


def pendulum_demos(episodes: int = 2, seed: int = 0) -> Demonstrations:
    """Random-action Pendulum episodes (200 steps each): cheap demonstrations for plumbing tests."""
    env = gym.make("Pendulum-v1")
    return play(env, lambda obs, rng: rng.uniform(-2, 2, 1), episodes, seed)


def lander_demos(episodes: int, seed: int, noise: float = 0.3) -> Demonstrations:
    """LunarLander's heuristic with Gaussian action noise."""
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = gym.make("LunarLanderContinuous-v3")
    return play(
        env,
        lambda obs, rng: np.clip(heuristic(env.unwrapped, obs) + rng.normal(0, noise, 2), -1, 1),
        episodes,
        seed,
    )
