"""``opfor inspect``: watch a behavior, a policy run or a recorded dataset in rerun, or two side by side."""

from __future__ import annotations

import argparse
import sys

from opfor.cli_authoring import add_arena_option, print_results
from opfor.errors import Diagnostic
from opfor.inspect import inspect_sources


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register inspect."""
    p = sub.add_parser(
        "inspect",
        help="log a behavior, policy run or recorded dataset into rerun (a .rrd file or the viewer)",
        description="Play SOURCE (and OTHER beside it, on the same seeds) and log every decision into a "
        "rerun recording: the arena from above, rays, shots, kills, rewards, the behavior's state, a "
        "policy's action probabilities and an event log. A recorded dataset is replayed from its seed "
        "with its recorded actions and checked against its stored observations.",
    )
    p.add_argument("source", metavar="SOURCE", help="behavior file, policy run dir or recorded dataset dir")
    p.add_argument("--compare", metavar="OTHER", help="a second source, shown side by side on the same seeds")
    add_arena_option(p)
    p.add_argument("--episodes", type=int, default=1, help="episodes to play (default 1)")
    p.add_argument(
        "--episode", type=int, metavar="K", help="a recorded dataset's first episode to replay (default 0)"
    )
    p.add_argument(
        "--seed", type=int, help="seed; episode k uses episode_seed(seed, k) (default 0; a dataset's own)"
    )
    p.add_argument("--out", metavar="FILE.rrd", help="write the recording to this file")
    p.add_argument("--spawn", action="store_true", help="open the rerun viewer and stream into it")
    p.add_argument(
        "--stochastic",
        action="store_true",
        help="a policy samples its actions instead of taking the likeliest",
    )
    p.set_defaults(func=cmd_inspect)


def cmd_inspect(args: argparse.Namespace) -> int:
    """Log the sources, print each one's episode table, and say where the recording went."""
    warnings: list[Diagnostic] = []
    try:
        done = inspect_sources(
            args.source,
            compare=args.compare,
            episodes=args.episodes,
            episode=args.episode,
            seed=args.seed,
            arena=args.arena,
            out=args.out,
            spawn=args.spawn,
            deterministic=not args.stochastic,
            warnings=warnings,
        )
    finally:
        for w in warnings:
            print(w, file=sys.stderr)
    for title, results in zip(done.titles, done.results, strict=True):
        print_results(results, title)
    if done.out is not None:
        print(f"wrote {done.out}; open it with: rerun {done.out}")
    if done.spawned:
        print("streamed into the rerun viewer")
    return 0
