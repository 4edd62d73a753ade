"""``opfor inspect``: watch a behavior, a policy run or a recorded dataset in rerun, or two side by side."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from opfor.cli_authoring import add_arena_option, check_at_least, check_episodes, check_seed, print_results
from opfor.errors import Diagnostic, OpforError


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
    check_seed(args.seed)
    check_episodes(args.episodes)
    check_at_least(args.episode, "--episode", 0)
    if args.out is not None and Path(args.out).suffix != ".rrd":
        raise OpforError(f"--out {args.out}: a rerun recording is written as an .rrd file")
    from opfor.col.run import inspect_command, is_col_run

    if is_col_run(args.source):  # a Cycle-of-Learning run: trajectory, actions and Q(s, pi(s))
        return inspect_command(args)
    from opfor.inspect import inspect_sources  # rerun loads only for the commands that log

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


def add_rerun_options(parser: argparse.ArgumentParser) -> None:
    """``--rerun FILE.rrd`` and ``--rerun-episodes K``, for ``opfor record``."""
    parser.add_argument(
        "--rerun",
        metavar="FILE.rrd",
        help="after recording, replay the first episodes from the dataset into this rerun file",
    )
    parser.add_argument(
        "--rerun-episodes", type=int, default=1, metavar="K", help="episodes --rerun logs (default 1)"
    )


def check_rerun_options(args: argparse.Namespace) -> None:
    """Refuse bad ``--rerun`` options before a long recording starts, not after it."""
    if args.rerun is None:
        return
    if Path(args.rerun).suffix != ".rrd":
        raise OpforError(f"--rerun {args.rerun}: a rerun recording is written as an .rrd file")
    if args.rerun_episodes < 1:
        raise OpforError(f"--rerun-episodes must be at least 1, got {args.rerun_episodes}")


def log_recording(args: argparse.Namespace, dataset: str | Path, num_episodes: int) -> None:
    """With ``--rerun``, replay the dataset's first ``--rerun-episodes`` episodes into that file.

    The replay re-simulates each episode from its seed with the recorded actions and checks every
    stored observation, so the file shows exactly what was recorded, and the recording pays nothing.
    """
    if args.rerun is None:
        return
    from opfor.inspect import inspect_sources

    k = min(args.rerun_episodes, num_episodes)
    inspect_sources(dataset, episodes=k, out=args.rerun)
    print(
        f"wrote {args.rerun}: the first {k} episodes, replayed and checked; open it with: rerun {args.rerun}"
    )
