"""Many NPCs per frame: µs per frame of ``opfor.runtime`` for N agents, each kind, on one core.

    python tools/bench/inference.py [--agents 1,16,64,256] [--kinds mlp,mlp-fs,gpt2] [--seconds 0.5]

Exports a default-size policy of each kind (fresh weights: the cost does not depend on them),
pins this process to one core, and times one frame of :class:`opfor.runtime.PolicyRuntime` for N
agents (ring writes, window gathering, one onnxruntime call on one thread) on observations of
the kill-box. In the same command, for each kind and N, the baseline is what ``opfor eval`` does
per agent: ``PolicyAgent.act`` (torch, one thread) once for each of the N agents. Every frame is
timed alone; ``_us`` is the median frame, ``_min_us`` the fastest (other jobs' time slices land
in few frames, so both hold on a busy machine better than a block's mean). Prints one line
``inference KIND_N_us=... KIND_N_min_us=... KIND_N_agent_us=... KIND_N_speedup=... ...``
(``mlpfs`` for ``mlp-fs``; speedup = the per-agent baseline's median over the runtime's), then
the machine's load.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from opfor.arena import ArenaConfig, KillBoxEnv, episode_seed
from opfor.export import export_onnx
from opfor.policies import PolicyAgent, PolicyConfig, build_policy, save_run
from opfor.runtime import PolicyRuntime


def observations(count: int) -> np.ndarray:
    """``count`` kill-box observations of random play (what agents' sensors return)."""
    env = KillBoxEnv(ArenaConfig())
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=episode_seed(0, 0))
    out = []
    for _ in range(count):
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        if terminated or truncated:
            obs, _ = env.reset(seed=episode_seed(0, len(out)))
    return np.stack(out)


def frame_us(frame: Callable[[], object], seconds: float) -> tuple[float, float]:
    """Median and fastest µs of one call of ``frame``, each call timed alone, over about ``seconds``.

    Timing calls one by one keeps other jobs' time slices out of all but a few of them.
    """
    frame()
    times = []
    end = time.perf_counter() + seconds
    while len(times) < 5 or time.perf_counter() < end:
        t0 = time.perf_counter()
        frame()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e6, min(times) * 1e6


def main() -> None:
    """Time every kind at every N; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="1,16,64,256")
    ap.add_argument("--kinds", default="mlp,mlp-fs,gpt2")
    ap.add_argument("--seconds", type=float, default=0.5, help="timing per figure")
    args = ap.parse_args()
    counts = [int(n) for n in args.agents.split(",")]
    core = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    env = KillBoxEnv(ArenaConfig())
    pool = observations(max(counts) * 8)
    fields: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.kinds.split(","):
            torch.manual_seed(0)
            net = build_policy(PolicyConfig(kind=kind), env.observation_space, env.action_space)
            run = save_run(Path(tmp) / kind, net, ArenaConfig(), config={}, metrics={})
            runtime = PolicyRuntime(export_onnx(run, Path(tmp) / f"{kind}.onnx"), max_agents=max(counts))
            name = kind.replace("-", "")
            for n in counts:
                ids = np.array([runtime.add() for _ in range(n)])
                agents = [PolicyAgent(run) for _ in range(n)]
                tick = iter(range(1 << 62))

                def runtime_frame(runtime=runtime, ids=ids, n=n, tick=tick):
                    t = next(tick) % 8
                    return runtime.act(ids, pool[t * n : (t + 1) * n])

                def agent_frame(agents=agents, n=n, tick=tick):
                    t = next(tick) % 8
                    return [a.act(o) for a, o in zip(agents, pool[t * n : (t + 1) * n], strict=True)]

                us, fastest = frame_us(runtime_frame, args.seconds)
                base, _ = frame_us(agent_frame, args.seconds)
                fields += [f"{name}_{n}_us={us:.0f}", f"{name}_{n}_min_us={fastest:.0f}"]
                fields += [f"{name}_{n}_agent_us={base:.0f}", f"{name}_{n}_speedup={base / us:.1f}"]
                if kind == "mlp-fs":
                    fast = PolicyRuntime(runtime.path, max_agents=n, int8=True)
                    fast_ids = np.array([fast.add() for _ in range(n)])
                    checked = []

                    def int8_frame(fast=fast, ids=fast_ids, n=n, tick=tick, checked=checked):
                        t = next(tick) % 8
                        out = fast.act(ids, pool[t * n : (t + 1) * n])
                        checked.append(fast.checked / n)
                        return out

                    us8, fastest8 = frame_us(int8_frame, args.seconds)
                    fields += [f"{name}_{n}_int8_us={us8:.0f}", f"{name}_{n}_int8_min_us={fastest8:.0f}"]
                    fields.append(f"{name}_{n}_int8_checked={np.mean(checked):.3f}")
                for a in ids:
                    runtime.remove(int(a))
    print(f"inference core={core} " + " ".join(fields) + f" load1={os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
