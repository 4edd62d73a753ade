"""What retention checking costs: tracing beside a shadow, rules, measures, the gate call, the report.

    python tools/bench/retention.py [--episodes 50]

On the reference state machine in the default kill-box (1000-decision episodes), in one command:
a plain ``rollout`` (the baseline), the same rollout recorded with the behavior as its shadow,
the shipped rules and a rule set using every trace operator over that trace, agreement +
transitions + fingerprint, one ``evaluate_retention`` of 10 episodes (what the refinement gate
pays per evaluation point, minus the policy's own inference), and a full two-source report.
Prints one line ``retention ...``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior
from opfor.errors import Diagnostics
from opfor.evaluate import BehaviorAgent, rollout
from opfor.retention import evaluate_retention, evaluate_rules, load_rules, parse_rules, record_trace
from opfor.retention.check import shadow_of
from opfor.retention.measures import agreement, fingerprint, transitions
from opfor.retention.report import build_report, write_report
from opfor.yamlio import load_yaml_text

ROOT = Path(__file__).resolve().parents[2]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
EVERY_OPERATOR = """
retention:
  a:
    when: becomes(action == forward)
    expect: prev(action, 2) == reload or recently(3, reload_with_shots)
    threshold: 0.5
  b:
    when: changed(label)
    expect: within(5, action == shadow) and not throughout(3, wall_hit)
    threshold: 0.5
  c:
    when: in_state(engage) and next(kill)
    expect: ammo * 2 >= prev(ammo) - 1
    threshold: 0.5
  d:
    per_episode: count(kill) >= kills and rate(action == fire) < 0.5 and mean(enemy_distance) > 0
    threshold: 0.5
"""


def timed(fn, repeat: int = 1) -> tuple[float, object]:
    """Best wall time of ``repeat`` calls, and the last result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    """Run every measurement and print one line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args()
    arena, fsm = ArenaConfig(), load_behavior(FSM, VOCABULARY)
    n = args.episodes

    rollout(BehaviorAgent(fsm), arena, 1, 0)  # warm-up: compiled kernels load from numba's cache
    plain_s, results = timed(lambda: rollout(BehaviorAgent(fsm), arena, n, 0), repeat=2)
    steps = sum(r.steps for r in results)
    traced_s, trace = timed(
        lambda: record_trace(BehaviorAgent(fsm), shadow_of(fsm), arena, n, 0, own=fsm), repeat=2
    )
    shipped = load_rules(fsm)
    node = load_yaml_text(EVERY_OPERATOR, "bench.yaml")
    diags = Diagnostics()
    every = parse_rules(node["retention"], node.location, fsm, diags)
    diags.raise_if_errors()
    shipped_s, _ = timed(lambda: evaluate_rules(shipped, trace), repeat=5)
    every_s, _ = timed(lambda: evaluate_rules(every, trace), repeat=5)
    measures_s, _ = timed(lambda: fingerprint(transitions(trace), transitions(trace)) and agreement(trace), 5)
    gate_s, _ = timed(lambda: evaluate_retention(fsm, fsm, arena, 10, 0, rules=shipped))
    with tempfile.TemporaryDirectory() as tmp:
        build_s, report = timed(lambda: build_report(fsm, fsm, episodes=n))
        write_s, _ = timed(lambda: write_report(report, tmp))
    print(
        f"retention episodes={n} steps={steps} plain_steps_per_s={steps / plain_s:.0f} "
        f"traced_steps_per_s={steps / traced_s:.0f} trace_overhead={traced_s / plain_s:.2f}x "
        f"shipped_rules_ms={shipped_s * 1e3:.1f} every_operator_rules_ms={every_s * 1e3:.1f} "
        f"measures_ms={measures_s * 1e3:.1f} gate_10_episodes_s={gate_s:.2f} "
        f"report_build_s={build_s:.2f} report_write_s={write_s:.2f}"
    )


if __name__ == "__main__":
    main()
