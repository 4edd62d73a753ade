"""What inspection costs: the reference state machine rolled out bare, then logged into an .rrd.

    python tools/bench/inspection.py [--episodes 5]

Plays the same seeded episodes of the default kill-box twice, once through
:func:`opfor.evaluate.rollout` (no logging) and once through :func:`opfor.inspect.inspect_sources`
into a temporary ``.rrd`` file (writing included), and prints one line:
``inspect rollout_steps_per_s=... logged_steps_per_s=... logging_us_per_step=... rrd_kb_per_1k_steps=...``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior
from opfor.evaluate import BehaviorAgent, rollout
from opfor.inspect import inspect_sources

ROOT = Path(__file__).resolve().parents[2]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"


def main() -> None:
    """Time both loops and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    args = parser.parse_args()
    arena = ArenaConfig()
    agent = BehaviorAgent(load_behavior(FSM, VOCABULARY))
    rollout(agent, arena, 1, seed=99)  # compile the numba kernels outside the timings

    t0 = time.perf_counter()
    bare = rollout(agent, arena, args.episodes, seed=0)
    bare_s = time.perf_counter() - t0
    steps = sum(r.steps for r in bare)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.rrd"
        t0 = time.perf_counter()
        done = inspect_sources(FSM, arena=arena, episodes=args.episodes, seed=0, out=out)
        logged_s = time.perf_counter() - t0
        size = out.stat().st_size
    assert done.results[0] == bare, "the logged rollout must play the same episodes"
    print(
        f"inspect rollout_steps_per_s={steps / bare_s:.0f} logged_steps_per_s={steps / logged_s:.0f} "
        f"logging_us_per_step={(logged_s - bare_s) / steps * 1e6:.0f} "
        f"rrd_kb_per_1k_steps={size / 1024 / (steps / 1000):.0f} steps={steps}"
    )


if __name__ == "__main__":
    main()
