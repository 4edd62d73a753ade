"""Cycle-of-Learning really learns: pre-training alone lifts LunarLander far above a random policy (slow)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from col_helpers import lander_demos

from opfor.col.methods import METHODS
from opfor.col.train import eval_seed, evaluate, make_model


@pytest.mark.slow
def test_pretraining_alone_lifts_lunar_lander_far_above_random():
    th.set_num_threads(1)
    env = gym.make("LunarLanderContinuous-v3")
    demos = lander_demos(episodes=5, seed=50)
    # opfor's defaults for col (DEVIATIONS), with a smaller batch and fewer updates for CI.
    model = make_model(
        METHODS["col"], env, demos, seed=0, overrides={"batch_size": 64, "pretrain_steps": 1500}
    )
    seeds = [eval_seed(0, k) for k in range(6)]
    before = evaluate(model, env, seeds)
    model.pretrain()
    after = evaluate(model, env, seeds)
    rng = np.random.default_rng(0)
    random_returns = []
    for s in seeds:
        env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            total, done = total + float(r), term or trunc
        random_returns.append(total)
    assert after.mean() > max(before.mean(), np.mean(random_returns)) + 150, (after, before, random_returns)
    assert after.mean() > 0
