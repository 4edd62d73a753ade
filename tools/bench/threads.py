"""Thread defaults: torch on one thread against every core, idle and beside one other CPU-bound job.

    python tools/bench/threads.py [--steps 20000]

Records a small dataset of the reference state machine, then times, with torch on 1 thread and on
every core (``--threads 0``), each with the machine as it is and again beside one competing
CPU-bound process that the benchmark starts itself (a pure-Python busy loop, i.e. one other job):

- ``clone_mlp``, ``clone_mlpfs``, ``clone_gpt2``: training samples/s of ``opfor clone``'s own epoch
  loop (``train_epoch`` over ``epoch_batches``) with the default network sizes;
- ``eval``: decisions/s of a ``mlp-fs`` policy acting through ``PolicyAgent`` in the kill-box
  (what ``opfor eval``, ``retention`` and ``inspect`` do);
- ``onnx``: decisions/s of batch-1 onnxruntime inference of the exported ``mlp-fs`` policy, our
  session (:func:`opfor.threads.onnx_session`) against onnxruntime's default one.

Prints one line ``threads cores=... KEY_1=... KEY_all=... KEY_busy_1=... KEY_busy_all=...
KEY_busy_ratio=...`` where ``KEY_busy_ratio`` is the one-thread rate over the every-core rate
beside the other job (how much faster the default is on a busy machine).
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from opfor.arena import KillBoxEnv, episode_seed
from opfor.clone import WindowSource, epoch_batches, train_epoch
from opfor.data import load_dataset, record_dataset
from opfor.export import export_onnx
from opfor.policies import PolicyAgent, PolicyConfig, build_policy, save_run
from opfor.threads import onnx_session, use_torch_threads

ROOT = Path(__file__).resolve().parents[2]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"


def _spin() -> None:
    while True:
        pass


def clone_rate(dataset, kind: str, batches: int) -> float:
    """Training samples/s of the clone loop over ``batches`` batches of 512 labelled steps."""
    cfg = PolicyConfig(kind=kind).resolved()
    torch.manual_seed(0)
    net = build_policy(cfg, dataset.observation_space, dataset.action_space, 1e-3)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-5)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    source = WindowSource(dataset, cfg.frames, 0.99)
    rows = source.rows(dataset.train_episodes)
    rng = np.random.default_rng(0)
    data = list(itertools.islice(epoch_batches(source, rows, kind == "gpt2", 512, rng), batches + 1))
    train_epoch(net, opt, sched, data[:1], 0.5)  # warm-up
    start = time.perf_counter()
    stats = train_epoch(net, opt, sched, data[1:], 0.5)
    return stats["samples"] / (time.perf_counter() - start)


def eval_rate(run, decisions: int) -> float:
    """Decisions/s of a policy acting through PolicyAgent in the kill-box, env steps included."""
    agent = PolicyAgent(run)
    env = KillBoxEnv(config=run.arena)
    obs, _ = env.reset(seed=episode_seed(0, 0))
    agent.reset()
    start = time.perf_counter()
    for _ in range(decisions):
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        if terminated or truncated:
            obs, _ = env.reset(seed=episode_seed(0, 1))
            agent.reset()
    return decisions / (time.perf_counter() - start)


def onnx_rate(session, frames: int, obs_dim: int, decisions: int) -> float:
    """Decisions/s of batch-1 inference in an onnxruntime session."""
    window = np.zeros((1, frames, obs_dim), np.float32)
    for _ in range(20):
        session.run(["action"], {"window": window})
    start = time.perf_counter()
    for _ in range(decisions):
        session.run(["action"], {"window": window})
    return decisions / (time.perf_counter() - start)


def main() -> None:
    """Time every workload four ways; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="steps of the recorded dataset")
    ap.add_argument("--batches", type=int, default=40, help="timed mlp batches (mlp-fs: /2, gpt2: /8)")
    ap.add_argument("--decisions", type=int, default=2000, help="timed eval and onnx decisions")
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory() as tmp:
        record_dataset(FSM, Path(tmp) / "ds", steps=args.steps, workers=1, progress=False)
        dataset = load_dataset(Path(tmp) / "ds")
        torch.manual_seed(0)
        cfg = PolicyConfig(kind="mlp-fs").resolved()
        net = build_policy(cfg, dataset.observation_space, dataset.action_space, 1e-3)
        run = save_run(Path(tmp) / "run", net, dataset.arena, config={}, metrics={})
        onnx_path = str(export_onnx(run, Path(tmp) / "mlp-fs.onnx"))
        frames, obs_dim = run.policy.observation_space.shape
        import onnxruntime as ort

        work: dict[str, Callable[[], float]] = {
            "clone_mlp": lambda: clone_rate(dataset, "mlp", args.batches),
            "clone_mlpfs": lambda: clone_rate(dataset, "mlp-fs", max(2, args.batches // 2)),
            "clone_gpt2": lambda: clone_rate(dataset, "gpt2", max(2, args.batches // 8)),
            "eval": lambda: eval_rate(run, args.decisions),
        }
        sessions = {
            "1": onnx_session(onnx_path),
            "all": ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"]),
        }
        fields: dict[str, float] = {}
        for busy in (False, True):
            rival = None
            if busy:
                rival = mp.get_context("spawn").Process(target=_spin, daemon=True)
                rival.start()
                time.sleep(0.5)
            try:
                tag = "_busy" if busy else ""
                for name, measure in work.items():
                    for threads, label in ((1, "1"), (0, "all")):
                        use_torch_threads(threads)
                        fields[f"{name}{tag}_{label}"] = measure()
                use_torch_threads(1)
                for label, session in sessions.items():
                    fields[f"onnx{tag}_{label}"] = onnx_rate(session, frames, obs_dim, args.decisions)
            finally:
                if rival is not None:
                    rival.terminate()
                    rival.join()
    names = [*work, "onnx"]
    parts = [f"threads cores={cores} load1={os.getloadavg()[0]:.1f}"]
    for n in names:
        parts += [f"{k}={fields[k]:.0f}" for k in (f"{n}_1", f"{n}_all", f"{n}_busy_1", f"{n}_busy_all")]
        parts.append(f"{n}_busy_ratio={fields[f'{n}_busy_1'] / fields[f'{n}_busy_all']:.2f}")
    print(" ".join(parts))


if __name__ == "__main__":
    main()
