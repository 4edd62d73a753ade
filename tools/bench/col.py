"""Cycle-of-Learning's gradient steps per second against SB3's TD3 with the same networks and batch, same run.

    python tools/bench/col.py [--updates 300] [--repeats 3] [--batch 512] [--full-run DIR]

Both sides train on LunarLanderContinuous-v3 transitions with the paper's networks (actor and
critic 3x128 ELU, no shared extractor) and batch (512): CoL's update is the combined loss on a
25/75 expert/agent batch (:class:`opfor.col.algorithm.CoL`); TD3's is SB3's own ``train`` with one
critic, no policy delay and no target smoothing, i.e. the same DDPG-shaped update without the BC
term. The two are timed alternately ``--repeats`` times and the best of each is kept, so load
from other processes hits both alike. The stacked RLPD ensemble (10 critics, 256-256, batch 256)
is timed against the same ensemble as ten separate modules. torch runs on one thread.

Prints ``col grad_steps_per_s=... td3_grad_steps_per_s=... ratio=... rlpd_stacked_updates_per_s=...
rlpd_modules_updates_per_s=... ensemble_ratio=... load=...``; with ``--full-run DIR`` it also runs
one 200k-step ``opfor col train`` into DIR (with the demonstrations of ``--demos``) and prints
``col_run wall_s=... steps=... updates=... load=...``.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.logger import configure

from opfor.col.algorithm import CoL
from opfor.col.rlpd import EnsembleCritic

NETS = {"net_arch": [128, 128, 128], "activation_fn": th.nn.ELU, "share_features_extractor": False}


def _fill(model, steps: int) -> None:
    """Random LunarLander transitions into the model's buffer (the agent memory for CoL)."""
    env = gym.make("LunarLanderContinuous-v3")
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        act = env.action_space.sample()
        nxt, rew, term, trunc, _ = env.step(act)
        if isinstance(model, CoL):
            model.table.add_agent(obs[None], act[None], [rew], nxt[None], [term])
            if model.table.n_expert < 2000:
                model.table.add_expert(obs[None], act[None], [rew], nxt[None], [term])
        else:
            model.replay_buffer.add(obs[None], nxt[None], act[None], np.array([rew]), np.array([term]), [{}])
        obs = nxt if not (term or trunc) else env.reset()[0]


def _rate(model, updates: int, batch: int) -> float:
    t = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=batch)
    return updates / (time.perf_counter() - t)


def _ensemble_rates(updates: int, repeats: int) -> tuple[float, float]:
    obs, act, target = th.randn(256, 8), th.randn(256, 2), th.randn(256, 1)
    stacked = EnsembleCritic(8, 2, [256, 256], members=10, layer_norm=True)
    modules = th.nn.ModuleList(
        th.nn.Sequential(
            th.nn.Linear(10, 256), th.nn.LayerNorm(256), th.nn.ReLU(),
            th.nn.Linear(256, 256), th.nn.LayerNorm(256), th.nn.ReLU(),
            th.nn.Linear(256, 1),
        )
        for _ in range(10)
    )  # fmt: skip
    opt_s = th.optim.Adam(stacked.parameters(), fused=True)
    opt_m = th.optim.Adam(modules.parameters(), fused=True)
    x = th.cat([obs, act], 1)

    def step_stacked() -> None:
        loss = ((stacked(obs, act) - target) ** 2).mean()
        opt_s.zero_grad()
        loss.backward()
        opt_s.step()

    def step_modules() -> None:
        loss = th.stack([((m(x) - target) ** 2).mean() for m in modules]).mean()
        opt_m.zero_grad()
        loss.backward()
        opt_m.step()

    best = [0.0, 0.0]
    for _ in range(repeats):
        for i, f in enumerate((step_stacked, step_modules)):
            f()
            t = time.perf_counter()
            for _ in range(updates):
                f()
            best[i] = max(best[i], updates / (time.perf_counter() - t))
    return best[0], best[1]


def main() -> None:
    """Time both, print one line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=300, help="gradient steps per timing (default 300)")
    parser.add_argument("--repeats", type=int, default=3, help="alternating timings of each (default 3)")
    parser.add_argument(
        "--batch", type=int, default=512, help="batch size of both (default 512, the paper's)"
    )
    parser.add_argument("--full-run", metavar="DIR", help="also time one 200k-step opfor col train into DIR")
    parser.add_argument("--demos", metavar="DIR", help="demonstrations of the full run")
    parser.add_argument("--steps", type=int, default=200_000, help="environment steps of the full run")
    args = parser.parse_args()
    th.set_num_threads(1)
    env = gym.make("LunarLanderContinuous-v3")
    col = CoL("MlpPolicy", env, None, batch_size=args.batch, policy_kwargs=dict(NETS), seed=0)
    td3 = TD3(
        "MlpPolicy",
        env,
        batch_size=args.batch,
        learning_rate=1e-3,
        policy_delay=1,
        target_policy_noise=0.0,
        policy_kwargs={**NETS, "n_critics": 1},
        seed=0,
        device="cpu",
    )
    for model in (col, td3):
        model.set_logger(configure(None, [""]))
        _fill(model, 5000)
    best = {"col": 0.0, "td3": 0.0}
    for _ in range(args.repeats):
        for name, model in (("col", col), ("td3", td3)):
            model.train(gradient_steps=5, batch_size=args.batch)  # warm-up
            best[name] = max(best[name], _rate(model, args.updates, args.batch))
    stacked, modules = _ensemble_rates(max(args.updates // 10, 10), args.repeats)
    load = os.getloadavg()[0]
    print(
        f"col grad_steps_per_s={best['col']:.1f} td3_grad_steps_per_s={best['td3']:.1f} "
        f"ratio={best['col'] / best['td3']:.2f} batch={args.batch} "
        f"rlpd_stacked_updates_per_s={stacked:.1f} rlpd_modules_updates_per_s={modules:.1f} "
        f"ensemble_ratio={stacked / modules:.2f} load={load:.1f}"
    )
    if args.full_run:
        from opfor.col.train import train_run

        t = time.perf_counter()
        run = train_run(
            "lunar-dense", "col", args.full_run, demos=args.demos, steps=args.steps, progress=False
        )
        import json

        final = json.loads((run / "run.json").read_text())["final"]
        print(
            f"col_run wall_s={time.perf_counter() - t:.0f} steps={final['steps']} updates={final['updates']} "
            f"return={final['mean_return']:.1f} load={os.getloadavg()[0]:.1f}"
        )


if __name__ == "__main__":
    main()
