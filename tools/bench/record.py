"""Recording speed: 1M steps of the reference state machine, writing included, beside the bare loop.

    python tools/bench/record.py [--steps 1000000] [--workers 2]
    python tools/bench/record.py --scaling [--steps 20000]

Records into a temporary directory with ``record_dataset`` (worker start, rollouts, checksums,
fsync'd atomic shard writes and metadata all inside the timed span), loads it back with every
checksum verified, then runs ``../shared/bench/bare_pymunk.py --procs WORKERS`` with the default
arena's ray and soldier counts in the same command, and prints one line:
``record steps=... workers=... wall_s=... cpu_s=... cpu_us_per_step=... steps_per_s=...
bare_steps_per_s=... ratio=... load_s=... peak_rss_mb=... dataset_mb=... same_as_reference=...``.
``cpu_s`` is the CPU time of the recorder and its workers (a figure that other load on the
machine barely moves); ``peak_rss_mb`` is an upper bound on the whole process tree: the
recorder's peak plus ``workers`` times the largest worker's peak. At the default size the
dataset *is* the reference recording (seed 0, default arena), so ``same_as_reference=1`` says its
sha256 is the one it had before any speed work.

``--scaling`` answers "does a second worker slow the first one down": it runs the recorder's
loop (one shard of the reference machine, in-process, writing included) alone and then as two
processes at once, each pinned to its own core, and the same for a pure-Python busy loop (which
touches no memory to speak of), and prints ``record_scaling alone_us=... pair_us=...
slowdown=... spin_slowdown=... threads=...``: µs of wall time per step alone and per process in
the pair, and the worker's thread count (numba starts no pool for these kernels).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from opfor.arena import ArenaConfig
from opfor.data import load_dataset, record_dataset

ROOT = Path(__file__).resolve().parents[2]
# ../shared/bench beside the checkout (a worktree one level deeper finds it one level up).
BARE = next(
    (p for p in (d / "shared" / "bench" / "bare_pymunk.py" for d in ROOT.parents[:2]) if p.exists()),
    ROOT.parent / "shared" / "bench" / "bare_pymunk.py",
)
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
# The reference recording's sha256 before the speed work (1M steps, seed 0, default arena).
REFERENCE_SHA256 = "0c9f42818385270ed7fdc0504b6ef80fb93ced251028d0fce30955d78e3d40ff"


def bare_rate(procs: int) -> float:
    """Aggregate steps/s of the bare pymunk loop over ``procs`` processes, with the arena's counts."""
    config = ArenaConfig()
    rays, soldiers = str(config.sensor.rays), str(config.soldiers.count)
    out = subprocess.run(
        [sys.executable, str(BARE), "--procs", str(procs), "--rays", rays, "--soldiers", soldiers],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return float(out.split("steps_per_s=")[1].split()[0])


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _recorder_us(steps: int, core: int | None, start: float) -> tuple[float, int]:
    """Wall µs per step of the recorder's loop (one shard of ``steps`` steps) and the thread count."""
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior
    from opfor.data.record import RecordingPlan, ShardRecorder

    if core is not None:
        os.sched_setaffinity(0, {core})
    config = ArenaConfig()
    episodes = max(1, steps // config.episode_steps)
    with tempfile.TemporaryDirectory() as tmp:
        plan = RecordingPlan(str(FSM), load_behavior(FSM, VOCABULARY).sha256, config, 0, episodes, tmp)
        recorder = ShardRecorder(plan)
        recorder.record(1)  # compiled kernels loaded, caches warm
        while time.time() < start:  # the pair starts together
            time.sleep(0.001)
        t0 = time.perf_counter()
        n = recorder.record(0)["steps"]
        us = (time.perf_counter() - t0) / n * 1e6
    return us, threading.active_count() + _native_threads()


def _native_threads() -> int:
    """Threads of this process that Python did not start (numba's, OpenMP's, ...)."""
    with open("/proc/self/status") as f:
        total = int(next(line for line in f if line.startswith("Threads:")).split()[1])
    return total - threading.active_count()


def _spin_us(n: int, core: int | None, start: float) -> tuple[float, int]:
    """Wall µs per 1000 iterations of a pure-Python arithmetic loop."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    while time.time() < start:
        time.sleep(0.001)
    t0 = time.perf_counter()
    x = 0
    for i in range(n * 1000):
        x += i * i
    return (time.perf_counter() - t0) / n * 1e6, 1


def _alone_and_pair(fn, n: int) -> tuple[float, float, int]:
    cores = sorted(os.sched_getaffinity(0))
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        alone, threads = pool.apply(fn, (n, cores[0], time.time() + 1.0))
        start = time.time() + 1.5
        pair = pool.starmap(fn, [(n, cores[0], start), (n, cores[-1], start)])
    return alone, sum(us for us, _ in pair) / 2, threads


def scaling(steps: int) -> None:
    """One worker alone against two at once, the recorder's loop and a busy loop; print one line."""
    alone, pair, threads = _alone_and_pair(_recorder_us, steps)
    spin_alone, spin_pair, _ = _alone_and_pair(_spin_us, 20_000)
    print(
        f"record_scaling steps={steps} alone_us={alone:.1f} pair_us={pair:.1f} slowdown={pair / alone:.2f} "
        f"spin_alone_us={spin_alone:.0f} spin_pair_us={spin_pair:.0f} "
        f"spin_slowdown={spin_pair / spin_alone:.2f} threads={threads} load1={os.getloadavg()[0]:.1f}"
    )


def main() -> None:
    """Run the recording and the bare loop; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=None, help="steps (default 1000000; --scaling: 20000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scaling", action="store_true", help="one worker alone against two at once")
    args = ap.parse_args()
    if args.scaling:
        scaling(args.steps or 20_000)
        return
    steps = args.steps or 1_000_000
    if not BARE.exists():
        sys.exit(
            f"error: {BARE} not found; the bare reference loop lives in ../shared/bench/ beside the repo"
        )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        cpu0 = cpu_seconds()
        start = time.perf_counter()
        record_dataset(FSM, out, steps=steps, workers=args.workers, progress=False)
        wall = time.perf_counter() - start
        cpu = cpu_seconds() - cpu0
        start = time.perf_counter()
        ds = load_dataset(out)
        load_s = time.perf_counter() - start
        size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
        recorded, sha = ds.num_steps, ds.sha256
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kb += args.workers * resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    bare = bare_rate(args.workers)
    rate = recorded / wall
    same = int(sha == REFERENCE_SHA256) if steps == 1_000_000 else "n/a"
    print(
        f"record steps={recorded} workers={args.workers} wall_s={wall:.2f} cpu_s={cpu:.2f} "
        f"cpu_us_per_step={cpu / recorded * 1e6:.1f} steps_per_s={rate:.0f} bare_steps_per_s={bare:.0f} "
        f"ratio={rate / bare:.2f} load_s={load_s:.2f} peak_rss_mb={kb / 1024:.0f} dataset_mb={size_mb:.0f} "
        f"same_as_reference={same} load1={os.getloadavg()[0]:.1f}"
    )


if __name__ == "__main__":
    main()
