"""``opfor watch``: edit a behavior while watching it; every save is validated and replayed in rerun."""

from __future__ import annotations

import argparse
import sys

from opfor.cli_authoring import add_arena_option, check_at_least, check_episodes, check_seed
from opfor.errors import OpforError


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register watch."""
    p = sub.add_parser(
        "watch",
        help="validate and replay a behavior in rerun each time it is saved, beside the last version",
        description="Watch BEHAVIOR (and what it includes, and --arena): on each save, validate it and play "
        "it on the same seeds, logged under /v<N> of one rerun recording, the new version beside the "
        "previous one. A broken save prints its errors and the watch goes on. The recording is served to "
        "rerun's web viewer on localhost (its URL is printed: open it in any browser, also through an SSH "
        "tunnel from a headless machine), or streamed to a native viewer with --spawn. Ctrl-C stops.",
    )
    p.add_argument("behavior", metavar="BEHAVIOR")
    add_arena_option(p)
    p.add_argument(
        "--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k) (default 0)"
    )
    p.add_argument("--episodes", type=int, default=1, help="episodes each version plays (default 1)")
    p.add_argument("--web-port", type=int, default=9090, help="port of the web viewer (default 9090)")
    p.add_argument(
        "--grpc-port", type=int, default=9876, help="port the recording is served on (default 9876)"
    )
    p.add_argument(
        "--spawn", action="store_true", help="stream to a native rerun viewer instead (needs a display)"
    )
    p.add_argument("--save", metavar="FILE.rrd", help="also write everything watched to this .rrd file")
    p.add_argument(
        "--interval", type=float, default=0.5, help="seconds between checks for a save (default 0.5)"
    )
    p.set_defaults(func=cmd_watch)


def cmd_watch(args: argparse.Namespace) -> int:
    """Watch until Ctrl-C; every version's line goes to stdout, a broken save's errors to stderr."""
    check_seed(args.seed)
    check_episodes(args.episodes)
    for option, port in (("--web-port", args.web_port), ("--grpc-port", args.grpc_port)):
        if not 1 <= port <= 65535:
            raise OpforError(f"{option} must be a port from 1 to 65535, got {port}")
    check_at_least(args.interval, "--interval", 0.05)
    from opfor.inspect.watch import Watch  # rerun loads only for the commands that log

    watch = Watch(
        args.behavior,
        seed=args.seed,
        episodes=args.episodes,
        arena_path=args.arena,
        web_port=args.web_port,
        grpc_port=args.grpc_port,
        spawn=args.spawn,
        save=args.save,
    )
    if watch.url:
        print(f"rerun web viewer: {watch.url}")
        print(
            f"(from another machine: ssh -L {args.web_port}:localhost:{args.web_port} -L "
            f"{args.grpc_port}:localhost:{args.grpc_port} THIS_HOST, then open the same URL)"
        )
    print(f"watching {args.behavior}: save it to replay; Ctrl-C to stop", flush=True)
    try:
        watch.run(interval=args.interval)
    except KeyboardInterrupt:
        print(
            f"stopped after {len(watch.versions)} versions"
            + (f"; {args.save} holds them" if args.save else "")
        )
    finally:
        watch.close()
    sys.stdout.flush()
    return 0
