"""Commands over authored files: ``opfor validate``, ``opfor run`` and ``opfor show``."""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import asdict
from pathlib import Path

from rich.console import Console
from rich.table import Table

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, build_behavior, load_behavior
from opfor.behavior.base import RULES_KIND
from opfor.behavior.explain import stuck_warning
from opfor.behavior.tree import check_library, is_library
from opfor.errors import Diagnostic, Diagnostics, Location, OpforError, did_you_mean
from opfor.evaluate import BehaviorAgent, EpisodeResult, explain_rollout, rollout, summarize
from opfor.yamlio import check_mapping, load_yaml_text, read_text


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
    p.add_argument(
        "--explain",
        action="store_true",
        help="per state (tree path): share of decisions and mean time in it; how often each transition fired",
    )
    p.add_argument(
        "--trace",
        type=int,
        default=0,
        metavar="N",
        help="print the first N decisions: the state, what fired, the conditions and the percepts they read",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "show", help="draw a behavior: mermaid or graphviz text, or an SVG or PNG picture (graphviz's dot)"
    )
    p.add_argument("behavior", metavar="BEHAVIOR")
    p.add_argument("--format", choices=FORMATS, default="mermaid", help="mermaid (default), dot, svg or png")
    p.add_argument(
        "--out", metavar="FILE", help="write the diagram to FILE (needed for png) instead of stdout"
    )
    p.add_argument(
        "--labels", action="store_true", help="list the behavior's labels, each as a retention rule names it"
    )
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


FILE_KINDS = ("state_machine", "behavior_tree", "arena", RULES_KIND, "sweep", "compare")
"""What ``kind:`` a file ``opfor validate`` checks can say (a behavior without one is a state machine)."""


def validate_file(path: str) -> str:
    """Check everything one file holds (an arena, a behavior and its rules, a tree library, a rules
    file, a sweep or compare file); print its warnings; return what it is. OpforError with every
    problem found."""
    from opfor.retention.rules import check_rules_file, load_rules

    text = read_text(path, "YAML file")
    node = check_mapping(load_yaml_text(text, path), path, "YAML file")
    kind = node.get("kind", "state_machine")
    if kind == "arena":
        load_arena(path)
        return "arena"
    if kind == RULES_KIND:
        rules = check_rules_file(path, VOCABULARY)
        return f"rules file, {_count(len(rules), 'rule')}"
    if kind in ("sweep", "compare"):
        from opfor.experiments import load_experiment

        config = load_experiment(path)
        if kind == "sweep":
            return f"sweep, {_count(len(config.space), 'parameter')}"
        return f"compare, {_count(len(config.methods), 'method')} x {_count(len(config.seeds), 'seed')}"
    if kind not in FILE_KINDS:
        raise OpforError(
            Diagnostic(
                node.value_loc("kind"),
                f"unknown kind '{kind}'{did_you_mean(str(kind), FILE_KINDS)}; "
                f"kinds are: {', '.join(FILE_KINDS)}",
            )
        )
    if kind == "behavior_tree" and is_library(node):
        diags = Diagnostics()
        subtrees = check_library(node, path, text, VOCABULARY, diags)
        diags.raise_if_errors()
        for w in diags.warnings:
            print(w, file=sys.stderr)
        return f"behavior tree library, {_count(subtrees, 'subtree')}: used through include:"
    warnings: list[Diagnostic] = []
    b = build_behavior(node, path, text, VOCABULARY, warnings)
    for w in warnings:
        print(w, file=sys.stderr)
    rules = load_rules(b)
    what = f"{b.kind.replace('_', ' ')} '{b.name}', {_count(len(b.labels), 'label')}"
    return f"{what}, {_count(len(rules), 'retention rule')}" if rules else what


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def cmd_validate(args: argparse.Namespace) -> int:
    """Validate every path; report all problems of all files, exit 1 if any file has an error."""
    failed = 0
    for path in args.paths:
        try:
            print(f"{path}: ok ({validate_file(path)})")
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
    check_at_least(n, "--episodes", 1)


# Seeds reach numpy's legacy seeding (SB3), torch and gymnasium: the range every one of them takes.
MAX_SEED = 2**32 - 1


def check_seed(seed: int | None, option: str = "--seed") -> None:
    """Refuse a seed outside 0 .. 2**32-1 before any work (None: the command's default)."""
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise OpforError(f"{option} must be a whole number from 0 to {MAX_SEED}, got {seed}")


def check_at_least(value: int | float | None, option: str, minimum: int | float) -> None:
    """Refuse an option below its minimum (None: left out)."""
    if value is not None and not value >= minimum:
        raise OpforError(f"{option} must be at least {minimum}, got {value}")


def check_out_dir(path: str | Path, option: str = "--out") -> None:
    """Refuse an output directory that is an existing file, before any work."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OpforError(
            Diagnostic(Location(str(p)), f"{option} must be a directory, and this is an existing file")
        )


def cmd_run(args: argparse.Namespace) -> int:
    """Roll a behavior out and print per-episode stats and their summary."""
    check_episodes(args.episodes)
    check_seed(args.seed)
    check_at_least(args.trace, "--trace", 0)
    behavior = load_checked_behavior(args.behavior)
    arena = arena_from_args(args)
    title = f"{behavior.name} ({args.behavior})"
    if not (args.explain or args.trace):
        print_results(rollout_behavior(behavior, arena, args.episodes, args.seed), title, as_json=args.json)
        return 0
    run = explain_rollout(behavior, arena, args.episodes, args.seed, trace=args.trace)
    warn_if_stuck(behavior, run.tally.decisions)
    actions = behavior.vocabulary.actions
    extra: dict = {}
    if args.explain:
        extra["explain"] = run.tally.to_json()
    if args.trace:
        extra["trace"] = [{"episode": ep, **d.to_json(actions)} for ep, d in run.trace]
    print_results(run.results, title, as_json=args.json, extra=extra)
    if not args.json:
        console = Console(width=None if sys.stdout.isatty() else 120)
        if args.explain:
            print_explanation(console, run.tally.to_json(), behavior.kind)
        for ep, d in run.trace:
            print(f"episode {ep} step {d.step}: {d.why(actions)}")
    return 0


def rollout_behavior(behavior: Behavior, arena: ArenaConfig, episodes: int, seed: int) -> list[EpisodeResult]:
    """Roll a behavior out (as :func:`opfor.evaluate.rollout`), warning if it sat on one label."""
    counts: Counter[int] = Counter()

    def count(env, obs, action, reward) -> None:
        counts[behavior.label_index] += 1

    results = rollout(BehaviorAgent(behavior), arena, episodes, seed, on_step=count)
    warn_if_stuck(behavior, {behavior.labels[i]: n for i, n in counts.items()})
    return results


def warn_if_stuck(behavior: Behavior, counts) -> None:
    """Print the warning of a run that sat on ``(default)`` or one state for nearly all decisions."""
    if (w := stuck_warning(behavior, counts)) is not None:
        print(w, file=sys.stderr)


def print_explanation(console: Console, explain: dict, kind: str) -> None:
    """The tables of ``opfor run --explain``: per label, then per transition (a tree's path switches)."""
    t = Table(title=f"where the decisions went ({explain['decisions']:,} decisions)")
    for col in ("state" if kind == "state_machine" else "path", "decisions", "share", "visits", "mean visit"):
        t.add_column(col, justify="left" if col in ("state", "path") else "right")
    for row in explain["labels"]:
        mean = "-" if row["mean_visit"] is None else f"{row['mean_visit']:.1f}"
        style = "red" if row["decisions"] == 0 else None
        t.add_row(
            row["label"],
            f"{row['decisions']:,}",
            f"{row['share']:.1%}",
            f"{row['visits']:,}",
            mean,
            style=style,
        )
    console.print(t)
    t = Table(title="transitions fired" if kind == "state_machine" else "switches from one path to another")
    columns = ("from", "to", "when (line)", "fired") if kind == "state_machine" else ("from", "to", "times")
    for col in columns:
        t.add_column(col, justify="right" if col in ("fired", "times") else "left")
    for row in explain["transitions"]:
        when = [f"{row['when']} ({row['line']})"] if kind == "state_machine" else []
        t.add_row(row["from"], row["to"], *when, f"{row['count']:,}")
    console.print(t)
    if kind != "state_machine":
        t = Table(title="conditions")
        for col in ("condition (line)", "what", "checked", "held"):
            t.add_column(col, justify="right" if col in ("checked", "held") else "left")
        for row in explain["conditions"]:
            share = row["held"] / row["checked"] if row["checked"] else 0.0
            t.add_row(f"{row['when']} ({row['line']})", row["what"], f"{row['checked']:,}", f"{share:.1%}")
        console.print(t)


def print_results(
    results: list[EpisodeResult], title: str, as_json: bool = False, extra: dict | None = None
) -> None:
    """The per-episode table and the summary (or the same as JSON, with ``extra`` keys) shared by
    run and eval."""
    summary = summarize(results)
    if as_json:
        from opfor.cli import print_json

        print_json(
            {"source": title, "episodes": [asdict(r) for r in results], "summary": summary, **(extra or {})}
        )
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


FORMATS = ("mermaid", "dot", "svg", "png")


def cmd_show(args: argparse.Namespace) -> int:
    """Print or write the behavior's diagram (or, with ``--labels``, its labels as rules name them)."""
    if args.format == "png" and not args.out and sys.stdout.isatty():
        raise OpforError("--format png writes a picture: give --out FILE.png (or redirect stdout)")
    if args.out and Path(args.out).is_dir():
        raise OpforError(Diagnostic(Location(args.out), "--out names a directory; give a file"))
    behavior = load_checked_behavior(args.behavior)
    if args.labels:
        width = max(len(label) for label in behavior.labels)
        for label in behavior.labels:
            print(f"{label:<{width}}  label == {rule_name(label)}")
        return 0
    data = diagram_bytes(behavior, args.format)
    if args.out:
        write_atomic(Path(args.out), data)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.flush()
    return 0


def diagram_bytes(behavior: Behavior, fmt: str) -> bytes:
    """The behavior's diagram in ``fmt``: mermaid or dot text, or an SVG or PNG that graphviz draws."""
    if fmt in ("mermaid", "dot"):
        return (behavior.diagram(fmt) + "\n").encode()
    return render_dot(behavior.diagram("dot"), fmt)


def render_dot(dot: str, fmt: str) -> bytes:
    """Run graphviz's ``dot`` on a digraph; an OpforError saying how to install it when it is missing."""
    exe = shutil.which("dot")
    if exe is None:
        raise OpforError(
            f"--format {fmt} draws with graphviz's 'dot', which is not installed here",
            hint="apt-get install graphviz (Debian, Ubuntu), brew install graphviz (macOS); "
            "or use --format dot / mermaid and draw it elsewhere",
        )
    try:
        done = subprocess.run([exe, f"-T{fmt}"], input=dot.encode(), capture_output=True, timeout=120)
    except subprocess.TimeoutExpired:
        raise OpforError(f"graphviz took more than 120 s to draw the {fmt}") from None
    if done.returncode != 0:
        raise OpforError(
            f"graphviz could not draw the diagram: {done.stderr.decode(errors='replace').strip()}"
        )
    return done.stdout


def write_atomic(path: Path, data: bytes) -> None:
    """Write through a temporary file and a rename, so no reader sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def rule_name(label: str) -> str:
    """A label as a retention rule writes it: bare when it is one word, else quoted."""
    if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", label) and label not in ("and", "or", "not", "true", "false"):
        return label
    return f'"{label}"' if "'" in label else f"'{label}'"
