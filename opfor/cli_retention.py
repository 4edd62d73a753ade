"""``opfor retention``: check a policy (or another behavior) against an authored behavior; write the report.

Exit status: 0 when every checked source meets every rule, 3 when one does not (a gate for a
designer's CI), 1 on bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from opfor.cli_authoring import check_episodes, check_out_dir, check_seed, load_checked_behavior
from opfor.errors import OpforError
from opfor.retention.rules import apply_thresholds, format_rate, load_rules, parse_retain

EXIT_RULE_FAILED = 3


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``opfor retention``."""
    p = sub.add_parser(
        "retention",
        help="check that a policy kept an authored behavior's rules; write report.md/.html/retention.json",
        description=(
            "Roll POLICY (a run directory or another behavior file) out beside the authored behavior, "
            "check the behavior's retention rules, shadow agreement and action-transition fingerprint, "
            "and write DIR/report.md, DIR/report.html and DIR/retention.json. Exit 0 when every rule "
            "meets its threshold, 3 when one does not, 1 on bad input."
        ),
    )
    p.add_argument("policy", metavar="POLICY", help="a policy run directory or a behavior file")
    p.add_argument(
        "--behavior", required=True, metavar="FILE", help="the authored behavior (its retention: rules)"
    )
    p.add_argument(
        "--rules",
        action="append",
        default=[],
        metavar="FILE",
        help="a rules file (kind: retention) checked too, beside the behavior's own rules (repeatable)",
    )
    p.add_argument(
        "--against", metavar="OTHER", help="a second run dir or behavior file, side by side in the report"
    )
    p.add_argument(
        "--episodes", type=int, default=50, help="episodes per source (default 50, the paper's count)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k)")
    p.add_argument("--out", required=True, metavar="DIR", help="report directory (created if needed)")
    p.add_argument(
        "--retain",
        action="append",
        default=[],
        metavar="RULE>=X",
        help="override a rule's threshold, e.g. reload-on-forward>=0.99 (repeatable)",
    )
    p.add_argument(
        "--arena",
        metavar="PATH",
        help="arena YAML (default: the arena the policy run was made for, else the built-in kill-box)",
    )
    p.add_argument(
        "--stochastic",
        action="store_true",
        help="policies sample their actions (seeded by --seed) instead of taking the most probable",
    )
    p.add_argument(
        "--shield",
        action="append",
        default=[],
        metavar="RULE",
        help="POLICY plays through a shield of this per-decision rule of --behavior, as "
        "'opfor export --shield' ships it (repeatable); the overrides are printed",
    )
    p.set_defaults(func=cmd_retention)


def cmd_retention(args: argparse.Namespace) -> int:
    """Build and write the report; print the rule table; return 0 or 3."""
    check_episodes(args.episodes)
    check_seed(args.seed)
    check_out_dir(args.out)
    from opfor.retention.report import build_report, write_report

    thresholds = dict(parse_retain(text) for text in args.retain)
    behavior = load_checked_behavior(args.behavior)
    rules = apply_thresholds(load_rules(behavior, args.rules), thresholds)
    if any(path and Path(path).is_dir() for path in (args.policy, args.against)):
        from opfor.threads import use_torch_threads

        use_torch_threads()  # a rollout asks for one action at a time: more threads only wait
    from opfor.retention.check import load_source

    def source(spec: str | None):
        return None if spec is None else load_source(spec, stochastic=args.stochastic, seed=args.seed)

    checked = source(args.policy)
    if args.shield:
        checked = _shielded(checked, behavior, args.shield)
    report = build_report(
        checked,
        behavior,
        against=source(args.against),
        arena=args.arena,
        episodes=args.episodes,
        seed=args.seed,
        rules=rules,
    )
    paths = write_report(report, args.out)
    for w in report.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print_rule_table(report)
    if args.shield:
        st = checked.agent.stats
        print(
            f"shield: {st.overrides:,} overrides in {st.decisions:,} decisions "
            f"({st.overrides / max(1, st.decisions):.2%}; {st.overrides / args.episodes:.1f} an episode)"
        )
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0 if report.passed else EXIT_RULE_FAILED


def _shielded(source, behavior, names: list[str]):
    """``source`` (a policy run) acting through a ShieldedAgent of ``names``, renamed to say so."""
    from dataclasses import replace

    from opfor.refinement.shield import ShieldedAgent, shield_rules

    if source.kind != "policy":
        raise OpforError(f"{source.path}: --shield wraps a policy run; this is a {source.kind}")
    agent = ShieldedAgent(source.agent, behavior, shield_rules(behavior, names))
    return replace(source, name=f"{source.name} + shield", agent=agent)


def print_rule_table(report) -> None:
    """The rules table of a report, one column per source, with the verdict."""
    table = Table(title=f"retention against {report.reference.behavior.name}")
    table.add_column("rule")
    table.add_column("threshold", justify="right")
    for r in report.results:
        table.add_column(r.source.name, justify="right")
    for rule in report.rules:
        cells = []
        for r in report.results:
            rr = r.rule(rule.name)
            rate = "never triggered" if rr.rate is None else format_rate(rr.rate, rr.threshold)
            cells.append(f"[{'green' if rr.passed else 'red'}]{rate}[/]")
        table.add_row(rule.name, f"{rule.threshold:.1%}", *cells)
    table.add_section()
    table.add_row("agreement", "", "", *(f"{s.agreement.overall:.1%}" for s in report.subjects))
    table.add_row("mean return", "", *(f"{r.summary['mean']:.2f}" for r in report.results))
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(table)
    for s in report.subjects:
        verdict = "[green]PASS[/]" if s.passed else f"[red]FAIL[/] ({', '.join(s.failures)})"
        console.print(f"{s.source.name}: {verdict}")
