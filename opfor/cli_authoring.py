"""Commands over authored files: ``opfor validate``, ``opfor run`` and ``opfor show``."""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from rich.console import Console
from rich.table import Table

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.errors import Diagnostic, OpforError
from opfor.evaluate import BehaviorAgent, EpisodeResult, rollout, summarize
from opfor.yamlio import YMap, load_yaml_text, read_text


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register validate, run and show."""
    p = sub.add_parser("validate", help="check behavior and arena files; exit 0 when all are valid")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("run", help="roll a behavior out in the arena and print a table per episode")
    p.add_argument("behavior", metavar="BEHAVIOR")
    add_arena_option(p)
    p.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("show", help="print a behavior as a mermaid or graphviz diagram")
    p.add_argument("behavior", metavar="BEHAVIOR")
    p.add_argument("--format", choices=("mermaid", "dot"), default="mermaid")
    p.set_defaults(func=cmd_show)


def add_arena_option(parser: argparse.ArgumentParser) -> None:
    """The ``--arena PATH`` option shared by every command that rolls out."""
    parser.add_argument("--arena", metavar="PATH", help="arena YAML (default: the built-in kill-box)")


def arena_from_args(args: argparse.Namespace) -> ArenaConfig:
    """The arena a command's ``--arena`` names, or the default kill-box."""
    return load_arena(args.arena) if getattr(args, "arena", None) else ArenaConfig()


def load_checked_behavior(path: str | Path) -> Behavior:
    """Load a behavior for the arena's vocabulary, printing its warnings to stderr."""
    warnings: list[Diagnostic] = []
    behavior = load_behavior(path, VOCABULARY, warnings)
    for w in warnings:
        print(w, file=sys.stderr)
    return behavior


def _file_kind(path: str) -> str:
    node = load_yaml_text(read_text(path, "file"), path)
    return node.get("kind", "state_machine") if isinstance(node, YMap) else "state_machine"


def cmd_validate(args: argparse.Namespace) -> int:
    """Validate every path; report all problems of all files, exit 1 if any file has an error."""
    failed = 0
    for path in args.paths:
        try:
            if _file_kind(path) == "arena":
                load_arena(path)
                print(f"{path}: ok (arena)")
            else:
                b = load_checked_behavior(path)
                print(f"{path}: ok ({b.kind.replace('_', ' ')} '{b.name}', {len(b.labels)} labels)")
        except OpforError as exc:
            failed += 1
            for d in exc.diagnostics:
                print(d, file=sys.stderr)
    if failed:
        print(f"{failed} of {len(args.paths)} files have errors", file=sys.stderr)
        return 1
    return 0


def check_episodes(n: int) -> None:
    """Refuse a non-positive episode count with a clear message."""
    if n < 1:
        raise OpforError(f"--episodes must be at least 1, got {n}")


def cmd_run(args: argparse.Namespace) -> int:
    """Roll a behavior out and print per-episode stats and their summary."""
    check_episodes(args.episodes)
    behavior = load_checked_behavior(args.behavior)
    results = rollout(BehaviorAgent(behavior), arena_from_args(args), args.episodes, args.seed)
    print_results(results, f"{behavior.name} ({args.behavior})", as_json=args.json)
    return 0


def print_results(results: list[EpisodeResult], title: str, as_json: bool = False) -> None:
    """The per-episode table and the summary (or the same as JSON) shared by run and eval."""
    summary = summarize(results)
    if as_json:
        from opfor.cli import print_json

        print_json({"source": title, "episodes": [asdict(r) for r in results], "summary": summary})
        return
    table = Table(title=title)
    for col in (
        "episode",
        "return",
        "steps",
        "kills",
        "friendly",
        "misses",
        "dry fires",
        "wall hits",
        "reloads",
    ):
        table.add_column(col, justify="right")
    for r in results:
        table.add_row(
            str(r.episode),
            f"{r.episode_return:.1f}",
            str(r.steps),
            str(r.kills),
            str(r.friendly_kills),
            str(r.misses),
            str(r.dry_fires),
            str(r.wall_hits),
            str(r.reloads),
        )
    table.add_section()
    table.add_row(
        "mean",
        f"{summary['mean']:.2f}",
        "",
        f"{summary['kills']:.1f}",
        f"{summary['friendly_kills']:.1f}",
        "",
        "",
        f"{summary['wall_hits']:.1f}",
        "",
    )
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(table)
    console.print(
        f"return: mean {summary['mean']:.2f}  median {summary['median']:.2f}  max {summary['max']:.2f}  "
        f"std {summary['std']:.2f}  over {summary['episodes']} episodes"
    )


def cmd_show(args: argparse.Namespace) -> int:
    """Print the behavior's diagram."""
    print(load_checked_behavior(args.behavior).diagram(args.format))
    return 0
