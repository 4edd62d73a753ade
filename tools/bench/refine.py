"""PPO decisions per second on the kill-box against SB3 PPO on CartPole-v1, same settings, same run.

    python tools/bench/refine.py [--steps 32768] [--gpt2-steps 4096] [--repeats 3]

Both sides are SB3's PPO loop with ``opfor refine``'s default hyperparameters (8 envs in a
DummyVecEnv, n_steps 256, batch 256, 4 epochs) and the same network: the ``mlp`` policy's base
(2 ReLU layers of 256, shared) and heads (one layer of 128 each). The kill-box side is
:class:`opfor.refinement.ppo.RefinePPO` with the :class:`~opfor.policies.OpforPolicy` over
:func:`opfor.policies.make_env` (the history wrapper included); the CartPole side is SB3's
``MlpPolicy`` with :class:`opfor.policies.networks.MlpBase` as its features extractor. torch
runs on one thread. The two are timed alternately ``--repeats`` times and the best of each is
kept, so load from other processes hits both alike. ``gpt2`` is timed the same way against itself
with ``run_steps 0`` (SB3's minibatches of random decisions, a window each: the update before
runs of consecutive decisions). Prints one line:
``refine cartpole_steps_per_s=... mlp_steps_per_s=... ratio=... mlp_fs_steps_per_s=... gpt2_steps_per_s=...
gpt2_windows_steps_per_s=... gpt2_ratio=... gpt2_cpu_steps_per_s=...`` (the last per second of this
process's CPU time: what an idle core would give, where the wall-clock rates of a busy machine
are not).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from torch import nn

from opfor.policies import OpforPolicy, PolicyConfig, make_env
from opfor.policies.networks import MlpBase
from opfor.refinement import RefineConfig
from opfor.refinement.ppo import RefinePPO

DEFAULTS = RefineConfig()
PPO_SETTINGS = {
    "n_steps": DEFAULTS.ppo.n_steps,
    "batch_size": DEFAULTS.ppo.batch_size,
    "n_epochs": DEFAULTS.ppo.n_epochs,
    "learning_rate": DEFAULTS.ppo.learning_rate,
    "device": "cpu",
    "seed": 0,
    "verbose": 0,
}


def rate(model: PPO, steps: int, clock=time.perf_counter) -> float:
    """Decisions per second of ``model.learn(steps)`` after one warm-up rollout (per ``clock`` second)."""
    model.learn(model.n_steps * model.n_envs)
    t = clock()
    model.learn(steps, reset_num_timesteps=False)
    return (model.num_timesteps - model.n_steps * model.n_envs) / (clock() - t)


def cartpole(envs: int) -> PPO:
    """SB3 PPO on CartPole-v1 with the mlp policy's network."""
    cfg = PolicyConfig(kind="mlp")
    vec = make_vec_env(lambda: gym.make("CartPole-v1"), n_envs=envs, seed=0)
    kwargs = {
        "features_extractor_class": MlpBase,
        "features_extractor_kwargs": {"hidden": cfg.hidden, "layers": cfg.layers},
        "net_arch": {"pi": [cfg.head_hidden] * cfg.head_layers, "vf": [cfg.head_hidden] * cfg.head_layers},
        "activation_fn": nn.ReLU,
        "share_features_extractor": True,
    }
    return PPO("MlpPolicy", vec, policy_kwargs=kwargs, **PPO_SETTINGS)


def killbox(kind: str, envs: int, run_steps: int = DEFAULTS.ppo.run_steps) -> PPO:
    """``opfor refine``'s PPO on the kill-box with a fresh ``kind`` policy."""
    cfg = PolicyConfig(kind=kind).resolved()
    vec = make_env(cfg, envs, seed=0)
    return RefinePPO(
        OpforPolicy,
        vec,
        policy_kwargs={"policy_config": cfg.to_dict()},
        run_steps=run_steps,
        **PPO_SETTINGS,
    )


def main() -> None:
    """Run the comparison and print the line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=32_768, help="timed decisions per measurement")
    parser.add_argument("--gpt2-steps", type=int, default=4096, help="timed decisions for gpt2")
    parser.add_argument("--repeats", type=int, default=3, help="alternating measurements of each side")
    args = parser.parse_args()
    torch.set_num_threads(1)
    envs = DEFAULTS.envs
    cart, mlp = [], []
    for _ in range(args.repeats):
        cart.append(rate(cartpole(envs), args.steps))
        mlp.append(rate(killbox("mlp", envs), args.steps))
    mlp_fs = rate(killbox("mlp-fs", envs), args.steps)
    gpt2, gpt2_windows, gpt2_cpu = [], [], []
    for _ in range(args.repeats):
        gpt2.append(rate(killbox("gpt2", envs), args.gpt2_steps))
        gpt2_windows.append(rate(killbox("gpt2", envs, run_steps=0), args.gpt2_steps))
        gpt2_cpu.append(rate(killbox("gpt2", envs), args.gpt2_steps, time.process_time))
    print(
        f"refine cartpole_steps_per_s={max(cart):.0f} mlp_steps_per_s={max(mlp):.0f} "
        f"ratio={max(mlp) / max(cart):.2f} mlp_fs_steps_per_s={mlp_fs:.0f} gpt2_steps_per_s={max(gpt2):.0f} "
        f"gpt2_windows_steps_per_s={max(gpt2_windows):.0f} gpt2_ratio={max(gpt2) / max(gpt2_windows):.2f} "
        f"gpt2_cpu_steps_per_s={max(gpt2_cpu):.0f}"
    )


if __name__ == "__main__":
    main()
