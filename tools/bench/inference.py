"""Many NPCs per frame: µs per frame of ``opfor.runtime`` for N agents, each kind, on one core.

    python tools/bench/inference.py [--agents 1,16,64,256] [--kinds mlp,mlp-fs,mlp-fs-raw,gpt2]
                                    [--seconds 0.5]

Exports a default-size policy of each kind, pins this process to one core, and times one frame
of :class:`opfor.runtime.PolicyRuntime` for N agents with its defaults (ring writes, window
gathering, one onnxruntime call on one thread; ``mlp-fs`` (its default 32-feature frame encoder)
from each agent's kept frame codes, gpt2 from each agent's KV cache, ``mlp-fs-raw`` (``mlp-fs``
with ``--frame-features 0``: the raw window) with its factored first layer), each agent playing
its own recorded episode of the reference machine (a fresh 50k-step recording), and beside them
``mlpfs_window``, ``gpt2_window`` (``cached=False``), ``mlpfsraw_full`` (``factored=False``: the
whole window graph), ``mlpfsraw_int8`` (``int8=True``; ``_checked``: the share of decisions the
float graph took again), ``mlpfsraw_values`` (``values=True``: the value head too, which acting
does not need). How many decisions int8 leaves to the float graph depends on how sure the policy
is, so ``mlp-fs-raw`` is cloned for two epochs on that recording first; the other kinds' costs do
not depend on their weights, which are fresh. In the same command, for
each kind and N, the baseline is what ``opfor eval`` does per agent: ``PolicyAgent.act`` (torch,
one thread) once for each of the N agents.
Every frame is timed alone; ``_us`` is the median frame's wall time, ``_min_us`` the fastest,
``_cpu_us`` the median frame's CPU time on this thread (onnxruntime runs on it): what the frame
costs a core of its own, which other jobs on the machine barely move while they stretch the wall
time of a long frame. Prints one line ``inference KIND_N_agent_us=... KIND_N_agent_cpu_us=...
KIND_N_us=... KIND_N_min_us=... KIND_N_cpu_us=... KIND_N_speedup=... ...`` (``mlpfs`` for
``mlp-fs``, ``mlpfsraw`` for ``mlp-fs-raw``; speedup = the per-agent baseline's CPU time over the
runtime's), then the load.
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

from opfor.arena import ArenaConfig, KillBoxEnv
from opfor.clone import CloneConfig, clone
from opfor.data import load_dataset, record_dataset
from opfor.export import export_onnx
from opfor.policies import PolicyAgent, PolicyConfig, build_policy, save_run
from opfor.runtime import PolicyRuntime

FSM = Path(__file__).resolve().parents[2] / "behaviors" / "killbox_fsm.yaml"
FRAMES = 200  # consecutive recorded steps each agent plays, then again from the first
# Beside each kind's default runtime: mlp-fs and gpt2 from their windows instead of their kept
# codes / KV caches; the raw window with its value head, whole, and in checked int8.
VARIANTS = {
    "mlp-fs": [("", {}), ("_window", {"cached": False})],
    "gpt2": [("", {}), ("_window", {"cached": False})],
    "mlp-fs-raw": [
        ("", {}),
        ("_values", {"values": True}),
        ("_full", {"factored": False}),
        ("_int8", {"int8": True}),
    ],
}
# Benchmark names that are not policy kinds: the PolicyConfig they stand for.
CONFIGS = {"mlp-fs-raw": {"kind": "mlp-fs", "frame_features": 0}}


def episode_frames(dataset, agents: int, frames: int) -> np.ndarray:
    """Observations ``(frames, agents, obs_dim)``: agent j plays ``frames`` consecutive recorded steps
    of episode ``j mod E`` (from step ``200 * (j // E)``), so each one's history is a real one."""
    refs = dataset.episodes
    starts = [dataset.offsets[refs[j % len(refs)].shard] + refs[j % len(refs)].start for j in range(agents)]
    rows = np.array(starts) + 200 * (np.arange(agents) // len(refs))
    return np.stack([dataset.take("obs", rows + f) for f in range(frames)])


def frame_us(frame: Callable[[], object], seconds: float) -> tuple[float, float, float]:
    """Median and fastest wall µs of one call of ``frame``, and its median CPU µs (this thread's
    time: what the call costs a core of its own), each call timed alone, over about ``seconds``."""
    frame()
    wall, cpu = [], []
    end = time.perf_counter() + seconds
    while len(wall) < 5 or time.perf_counter() < end:
        c0, t0 = time.thread_time(), time.perf_counter()
        frame()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return float(np.median(wall)) * 1e6, min(wall) * 1e6, float(np.median(cpu)) * 1e6


def main() -> None:
    """Time every kind at every N; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", default="1,16,64,256")
    ap.add_argument("--kinds", default="mlp,mlp-fs,mlp-fs-raw,gpt2")
    ap.add_argument("--seconds", type=float, default=0.5, help="timing per figure")
    args = ap.parse_args()
    counts = [int(n) for n in args.agents.split(",")]
    core = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    env = KillBoxEnv(ArenaConfig())
    fields: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        data = load_dataset(record_dataset(FSM, Path(tmp) / "data", steps=50_000, workers=1, progress=False))
        pool = episode_frames(data, max(counts), FRAMES)
        for kind in args.kinds.split(","):
            policy = PolicyConfig(**CONFIGS.get(kind, {"kind": kind}))
            if kind == "mlp-fs-raw":
                config = CloneConfig(epochs=2, eval_steps=1000)
                run = clone(data, Path(tmp) / kind, policy, config, progress=False)
            else:
                torch.manual_seed(0)
                net = build_policy(policy, env.observation_space, env.action_space)
                # As a clone of the reference machine ships: the runtime redraws a second reload.
                run = save_run(
                    Path(tmp) / kind, net, ArenaConfig(), config={}, metrics={}, void_repeated_reload=True
                )
            path = export_onnx(run, Path(tmp) / f"{kind}.onnx")
            name = kind.replace("-", "")
            for n in counts:
                tick = iter(range(1 << 62))
                agents = [PolicyAgent(run) for _ in range(n)]

                def agent_frame(agents=agents, n=n, tick=tick):
                    t = next(tick)
                    return [a.act(o) for a, o in zip(agents, pool[t % FRAMES, :n], strict=True)]

                base, _, base_cpu = frame_us(agent_frame, args.seconds)
                fields.append(f"{name}_{n}_agent_us={base:.0f}")
                fields.append(f"{name}_{n}_agent_cpu_us={base_cpu:.0f}")
                for label, options in VARIANTS.get(kind, [("", {})]):
                    runtime = PolicyRuntime(path, max_agents=n, **options)
                    ids = np.array([runtime.add() for _ in range(n)])
                    checked: list[float] = []

                    def runtime_frame(runtime=runtime, ids=ids, n=n, tick=tick, checked=checked):
                        t = next(tick)
                        actions = runtime.act(ids, pool[t % FRAMES, :n])
                        checked.append(runtime.checked / n)
                        return actions

                    us, fastest, cpu = frame_us(runtime_frame, args.seconds)
                    key = f"{name}{label}_{n}"
                    fields += [f"{key}_us={us:.0f}", f"{key}_min_us={fastest:.0f}", f"{key}_cpu_us={cpu:.0f}"]
                    fields.append(f"{key}_speedup={base_cpu / cpu:.1f}")
                    if options.get("int8"):
                        fields.append(f"{key}_checked={np.mean(checked):.3f}")
    print(f"inference core={core} " + " ".join(fields) + f" load1={os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
