"""Cloning speed: opfor's training loop against a bare torch loop over the same model and batches.

    python tools/bench/clone.py [--dataset DIR] [--steps 200000] [--batches 300] [--threads 1]

For each default policy (mlp, mlp-fs, gpt2) it times ``opfor.clone.train_epoch`` over
``--batches`` batches drawn by ``epoch_batches`` from the memory-mapped dataset (the gathering
of windows, the loss, progress bookkeeping and TensorBoard-free logging all inside the timed
span), then a bare loop of forward, loss, backward and Adam step over the *same* batches held
in memory, on a second copy of the same initial weights, alternating three times; the median of
each is kept. Without ``--dataset`` it records ``--steps`` steps of the reference state machine
into a temporary directory first. Prints one line
``clone threads=... <kind>_sps=... <kind>_bare_sps=... <kind>_ratio=... <kind>_epoch_s=...``:
samples (labelled steps) per second of CPU time, the ratio of the two, and the CPU seconds an
epoch of this dataset's train episodes takes at that rate (a 1M-step dataset has 900k). For
``gpt2`` it also times the same loop with a window per label (``sequence_steps`` 1, what each
label costs without runs of consecutive steps: ``gpt2_windows_sps``) and prints ``gpt2_runs_ratio``,
runs over windows. CPU time
(not wall) is timed so that other load on the machine barely moves the figures; with one thread
it is the wall time of an idle machine.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from opfor.clone import CloneConfig, WindowSource, batch_loss, epoch_batches, train_epoch
from opfor.data import load_dataset, record_dataset
from opfor.policies import KINDS, PolicyConfig, build_policy

ROOT = Path(__file__).resolve().parents[2]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"


def bare_loop(policy, optimizer, batches, value_coef: float) -> int:
    """Forward, loss, backward, step over in-memory batches; the samples seen."""
    policy.set_training_mode(True)
    n = 0
    for batch in batches:
        loss, *_ = batch_loss(policy, batch, value_coef)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        n += batch.samples
    return n


def bench_kind(dataset, kind: str, batches: int, cfg: CloneConfig) -> dict[str, float]:
    """CPU-time samples/s of opfor's loop and the bare loop for one policy kind."""
    pcfg = PolicyConfig(kind=kind).resolved()
    source = WindowSource(dataset, pcfg.frames, cfg.gamma)
    train_rows = source.rows(dataset.train_episodes)
    sequence = kind == "gpt2"

    def draw():
        rng = np.random.default_rng([cfg.seed, 0])
        steps = cfg.sequence_steps
        return itertools.islice(
            epoch_batches(source, train_rows, sequence, cfg.batch_size, rng, steps), batches
        )

    torch.manual_seed(cfg.seed)
    ours = build_policy(pcfg, dataset.observation_space, dataset.action_space)
    bare = copy.deepcopy(ours)
    opt_ours = torch.optim.Adam(ours.parameters(), lr=cfg.lr, eps=1e-5)
    opt_bare = torch.optim.Adam(bare.parameters(), lr=cfg.lr, eps=1e-5)
    sched = torch.optim.lr_scheduler.LambdaLR(opt_ours, lambda s: 1.0)
    in_memory = list(draw())
    rates: dict[str, list[float]] = {"ours": [], "bare": []}
    for _ in range(3):
        t = time.process_time()
        n = train_epoch(ours, opt_ours, sched, draw(), cfg.value_coef, on_batch=lambda *a: None)["samples"]
        rates["ours"].append(n / (time.process_time() - t))
        t = time.process_time()
        n = bare_loop(bare, opt_bare, in_memory, cfg.value_coef)
        rates["bare"].append(n / (time.process_time() - t))
    ours_sps, bare_sps = statistics.median(rates["ours"]), statistics.median(rates["bare"])
    return {
        "sps": ours_sps,
        "bare_sps": bare_sps,
        "ratio": ours_sps / bare_sps,
        "epoch_s": len(train_rows) / ours_sps,
    }


def main() -> None:
    """Time every policy kind; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", help="a recorded dataset (default: record --steps into a temp dir)")
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--batches", type=int, default=300, help="batches per timed loop")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = CloneConfig()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.dataset
        if path is None:
            path = Path(tmp) / "ds"
            record_dataset(FSM, path, steps=args.steps, workers=2, progress=False)
        dataset = load_dataset(path)
        fields = [
            f"threads={args.threads}",
            f"train_steps={len(dataset.episode_rows(dataset.train_episodes))}",
        ]
        runs = []
        for kind in KINDS:
            runs.append((kind.replace("-", ""), bench_kind(dataset, kind, args.batches, cfg)))
        # gpt2 trained a window per label (one run of one step): what each label costs without runs.
        windows = bench_kind(dataset, "gpt2", max(1, args.batches // 16), replace(cfg, sequence_steps=1))
        gpt2 = dict(runs)["gpt2"]
        runs.append(("gpt2_windows", {"sps": windows["sps"], "epoch_s": windows["epoch_s"]}))
        runs.append(("gpt2_runs", {"ratio": gpt2["sps"] / windows["sps"]}))
        for name, figures in runs:
            for key, value in figures.items():
                fields.append(f"{name}_{key}={value:.3g}" if key == "ratio" else f"{name}_{key}={value:.0f}")
    print("clone " + " ".join(fields))


if __name__ == "__main__":
    main()
