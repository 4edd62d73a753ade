"""Recording speed: 1M steps of the reference state machine, writing included, beside the bare loop.

    python tools/bench/record.py [--steps 1000000] [--workers 2]

Records into a temporary directory with ``record_dataset`` (process start, rollouts, checksums,
fsync'd atomic shard writes and metadata all inside the timed span), loads it back with every
checksum verified, then runs ``../shared/bench/bare_pymunk.py --procs WORKERS`` with the default
arena's ray and soldier counts in the same command, and prints one line:
``record steps=... workers=... wall_s=... cpu_s=... steps_per_s=... bare_steps_per_s=...
ratio=... load_s=... peak_rss_mb=... dataset_mb=...``. ``cpu_s`` is the CPU time of the recorder
and its workers (what the wall time would be times ``workers`` on an idle machine, and a figure
that other load on the machine barely moves); ``peak_rss_mb`` is an upper bound on the whole
process tree: the recorder's peak plus ``workers`` times the largest worker's peak.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from opfor.arena import ArenaConfig
from opfor.data import load_dataset, record_dataset

ROOT = Path(__file__).resolve().parents[2]
BARE = ROOT.parent / "shared" / "bench" / "bare_pymunk.py"
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"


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


def main() -> None:
    """Run the recording and the bare loop; print one line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if not BARE.exists():
        sys.exit(
            f"error: {BARE} not found; the bare reference loop lives in ../shared/bench/ beside the repo"
        )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        cpu0 = cpu_seconds()
        start = time.perf_counter()
        record_dataset(FSM, out, steps=args.steps, workers=args.workers, progress=False)
        wall = time.perf_counter() - start
        cpu = cpu_seconds() - cpu0
        start = time.perf_counter()
        ds = load_dataset(out)
        load_s = time.perf_counter() - start
        size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
        steps = ds.num_steps
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kb += args.workers * resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    bare = bare_rate(args.workers)
    rate = steps / wall
    print(
        f"record steps={steps} workers={args.workers} wall_s={wall:.2f} cpu_s={cpu:.2f} "
        f"steps_per_s={rate:.0f} bare_steps_per_s={bare:.0f} ratio={rate / bare:.2f} load_s={load_s:.2f} "
        f"peak_rss_mb={kb / 1024:.0f} dataset_mb={size_mb:.0f}"
    )


if __name__ == "__main__":
    main()
