"""Commands over datasets: ``opfor record`` and ``opfor dataset info|split|export``."""

from __future__ import annotations

import argparse
import sys

import numpy as np
from rich.console import Console
from rich.table import Table

from opfor.cli_authoring import (
    add_arena_option,
    check_at_least,
    check_out_dir,
    check_seed,
    load_checked_behavior,
    warn_if_stuck,
)
from opfor.cli_inspect import add_rerun_options, check_rerun_options, log_recording
from opfor.data import dataset_info, export_minari, load_dataset, record_dataset, split_dataset
from opfor.errors import OpforError
from opfor.threads import usable_cores


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register record and dataset."""
    p = sub.add_parser("record", help="roll a behavior out and record a dataset (1M steps by default)")
    p.add_argument("behavior", metavar="BEHAVIOR")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory to create (or resume)")
    add_arena_option(p)
    p.add_argument("--steps", type=int, default=1_000_000, help="steps to record, whole episodes (1000000)")
    p.add_argument(
        "--episode-steps", type=int, default=None, help="decisions per episode (default: the arena's)"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=usable_cores(),
        help="parallel recording processes (default: one per usable core); the data does not depend on it",
    )
    p.add_argument("--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted or smaller recording")
    p.add_argument(
        "--test-fraction", type=float, default=0.1, help="fraction of whole episodes held out for testing"
    )
    p.add_argument(
        "--shard-episodes", type=int, default=None, help="episodes per shard (default: about 50k steps)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_rerun_options(p)
    p.set_defaults(func=cmd_record)

    ds = sub.add_parser("dataset", help="inspect, re-split or export a recorded dataset")
    dsub = ds.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND", required=True)
    p = dsub.add_parser("info", help="counts, returns, action and label histograms, transition coverage")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.set_defaults(func=cmd_info)

    p = dsub.add_parser("split", help="store a new train/test split of whole episodes")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--test-fraction", type=float, required=True, help="fraction of episodes for testing")
    p.add_argument("--seed", type=int, default=None, help="split seed (default: the recording's)")
    p.set_defaults(func=cmd_split)

    p = dsub.add_parser("export", help="write the dataset in another format")
    p.add_argument("dir", metavar="DIR")
    p.add_argument(
        "--minari", required=True, metavar="NAME", help="Minari dataset id, e.g. opfor/killbox-fsm-v0"
    )
    p.set_defaults(func=cmd_export)


def cmd_record(args: argparse.Namespace) -> int:
    """Record a dataset and print what was written."""
    check_rerun_options(args)
    check_seed(args.seed)
    check_out_dir(args.out)
    for option, value in (("--steps", args.steps), ("--episode-steps", args.episode_steps)):
        check_at_least(value, option, 1)
    check_at_least(args.workers, "--workers", 1)
    check_at_least(args.shard_episodes, "--shard-episodes", 1)
    if not 0 <= args.test_fraction < 1:
        raise OpforError(f"--test-fraction must be at least 0 and below 1, got {args.test_fraction}")
    behavior = load_checked_behavior(args.behavior)  # prints the behavior's warnings before the bar starts
    out = record_dataset(
        args.behavior,
        args.out,
        arena=args.arena,
        steps=args.steps,
        episode_steps=args.episode_steps,
        workers=args.workers,
        seed=args.seed,
        resume=args.resume,
        progress=not args.no_progress,
        test_fraction=args.test_fraction,
        shard_episodes=args.shard_episodes,
    )
    ds = load_dataset(out, verify=False)
    labels = np.bincount(ds.column("label"), minlength=len(behavior.labels))
    warn_if_stuck(behavior, dict(zip(behavior.labels, labels.tolist(), strict=True)))
    m = ds.meta
    timing = m.get("timing", {})
    print(
        f"{out}: {ds.num_steps} steps, {ds.num_episodes} episodes in {len(ds.shards)} "
        f"shard{'s' if len(ds.shards) > 1 else ''}; "
        f"mean return {m['returns']['mean']:.2f}; "
        f"{len(ds.train_episodes)} train / {len(ds.test_episodes)} test episodes"
    )
    if timing.get("steps_recorded"):
        print(
            f"recorded {timing['steps_recorded']} steps in {timing['wall_s']:.1f} s "
            f"({timing['steps_per_s']:,.0f} steps/s, {timing['workers']} workers)"
        )
    log_recording(args, out, ds.num_episodes)
    return 0


def _pct(n: int, total: int) -> str:
    return f"{100 * n / total:.1f}%" if total else "-"


def cmd_info(args: argparse.Namespace) -> int:
    """Print a dataset's summary, histograms and state-machine coverage."""
    info = dataset_info(load_dataset(args.dir))
    if args.json:
        from opfor.cli import print_json

        print_json(info)
        return 0
    console = Console(width=None if sys.stdout.isatty() else 120)
    if info.get("kind") == "demonstrations":
        _print_demonstrations(info, console)
        return 0
    b, r, s = info["behavior"], info["returns"], info["split"]
    console.print(f"[bold]{info['path']}[/bold]  sha256 {info['sha256'][:16]}")
    console.print(
        f"{b['kind'].replace('_', ' ')} '{b['name']}' ({b['source']}) in arena '{info['arena']['name']}'"
        f" ({info['arena']['source'] or 'built-in'}), {info['arena']['episode_steps']} steps per episode, "
        f"seed {info['seed']}"
    )
    console.print(
        f"{info['steps']:,} steps, {info['episodes']:,} episodes ({info['terminated']} terminated, "
        f"{info['truncated']} truncated), {info['shards']} shards, {info['bytes'] / 2**20:.1f} MiB"
    )
    console.print(
        f"return: mean {r['mean']:.2f}  median {r['median']:.2f}  min {r['min']:.2f}  max {r['max']:.2f}  "
        f"std {r['std']:.2f}"
    )
    for d in info["dagger_rounds"]:
        console.print(
            f"DAgger round {d['round']}: {d['steps']:,} steps of {d['episodes']} episodes played by "
            f"{d['policy']} ({d['run']}, beta {d['beta']:g}), labelled by the behavior; the policy chose "
            f"the behavior's action at {100 * d['agreement_in_round']:.1f}% of them; mean return "
            f"{d['mean_return']:.2f}; {d['shards']} shards"
        )
    console.print(
        f"split: {s['train_episodes']} train episodes ({s['train_steps']:,} steps), "
        f"{s['test_episodes']} test episodes ({s['test_steps']:,} steps), "
        f"test fraction {s['test_fraction']}, seed {s['seed']}"
    )
    total = info["steps"]
    t = Table(title="actions")
    for col in ("action", "steps", "share"):
        t.add_column(col, justify="left" if col == "action" else "right")
    for name, n in info["actions"].items():
        t.add_row(name, f"{n:,}", _pct(n, total))
    console.print(t)
    again = info["reloads_after_reload"]
    console.print(
        f"reloads right after a reload: {again:,}"
        + (
            " (a policy cloned from it redraws such a choice, as a void action)"
            if not again
            else " (authored: a policy cloned from it may reload twice in a row)"
        )
    )
    t = Table(title="labels")
    for col in ("label", "steps", "share", "episode starts", "actions taken"):
        t.add_column(col, justify="right" if col in ("steps", "share", "episode starts") else "left")
    for name, row in info["labels"].items():
        acts = ", ".join(
            f"{a} {_pct(n, row['steps'])}" for a, n in sorted(row["actions"].items(), key=lambda x: -x[1])
        )
        style = "red" if row["steps"] == 0 else None
        t.add_row(
            name,
            f"{row['steps']:,}",
            _pct(row["steps"], total),
            str(row["episode_starts"]),
            acts,
            style=style,
        )
    console.print(t)
    cov = info["transitions"]
    if cov is None:
        console.print("(no declared transitions to compare: not a state machine)")
        return 0
    t = Table(title="state-machine transitions")
    for col in ("from", "to", "seen", "declared as (line: when)"):
        t.add_column(col, justify="right" if col == "seen" else "left")
    for row in cov["seen"] + cov["never"] + cov["undeclared"]:
        declared = "; ".join(
            f"{'from_any' if d['from'] == '*' else 'own'} line {d['line']}: {d['when']}"
            for d in row["declared_by"]
        )
        style = "red" if row["count"] == 0 else "yellow" if not row["declared_by"] else None
        t.add_row(row["from"], row["to"], f"{row['count']:,}", declared or "(not declared)", style=style)
    console.print(t)
    console.print(f"coverage: {cov['seen_count']} of {cov['declared']} declared transitions seen")
    if cov["never"]:
        console.print(
            "never seen: "
            + ", ".join(f"{row['from']} → {row['to']}" for row in cov["never"])
            + " (record more steps, or change the arena so these situations arise)"
        )
    for e in cov["unobservable"]:
        console.print(f"not visible in labels (self-loop, line {e['line']}): {e['from']} → {e['to']}")
    return 0


_BARS = " ▁▂▃▄▅▆▇█"


def _sparkline(counts: list[int]) -> str:
    top = max(counts) or 1
    return "".join(_BARS[max(1, round(8 * c / top))] if c else "·" for c in counts)


def _print_demonstrations(info: dict, console: Console) -> None:
    """The demonstrations part of ``opfor dataset info``: demonstrator, returns, action histograms."""
    d, r, task = info["demonstrator"], info["returns"], info["task"]
    console.print(f"[bold]{info['path']}[/bold]  sha256 {info['sha256'][:16]}")
    recipe = ", ".join(f"{k} {v}" for k, v in (d.get("recipe") or {}).items())
    console.print(
        f"demonstrations of {task['name']} ({task['env_id']}{', sparse reward' if task['sparse'] else ''}) "
        f"by {d['name']}{f' ({recipe})' if recipe else ''}, seed {info['seed']}"
    )
    console.print(
        f"{info['steps']:,} steps, {info['episodes']:,} episodes ({info['terminated']} terminated, "
        f"{info['truncated']} truncated), {info['shards']} shards, {info['bytes'] / 2**20:.1f} MiB"
    )
    ci = f" ± {r['ci95']:.2f} (95% interval of the mean)" if r["ci95"] is not None else ""
    console.print(
        f"return: mean {r['mean']:.2f}{ci}  median {r['median']:.2f}  min {r['min']:.2f}  "
        f"max {r['max']:.2f}  std {r['std']:.2f}"
    )
    t = Table(title="actions (histograms: 10 bins over the action space)")
    for col in ("action", "range", "mean", "std", "min", "max", "histogram"):
        t.add_column(col, justify="left" if col in ("action", "histogram") else "right")
    for a in info["actions"]:
        t.add_row(
            a["name"],
            f"[{a['low']:g}, {a['high']:g}]",
            f"{a['mean']:.3f}",
            f"{a['std']:.3f}",
            f"{a['min']:.3f}",
            f"{a['max']:.3f}",
            _sparkline(a["histogram"]["counts"]),
        )
    console.print(t)


def cmd_split(args: argparse.Namespace) -> int:
    """Store a new whole-episode split and print its sizes."""
    check_seed(args.seed)
    if not 0 <= args.test_fraction < 1:
        raise OpforError(f"--test-fraction must be at least 0 and below 1, got {args.test_fraction}")
    split = split_dataset(args.dir, args.test_fraction, args.seed)
    ds = load_dataset(args.dir, verify=False)
    print(
        f"{args.dir}: {len(ds.train_episodes)} train / {len(split['test_episodes'])} test episodes "
        f"(test fraction {split['test_fraction']}, seed {split['seed']})"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export to Minari and print where it went."""
    path = export_minari(args.dir, args.minari)
    print(
        f"wrote Minari dataset '{args.minari}' to {path}; open it with minari.load_dataset('{args.minari}')"
    )
    return 0
