"""The ``opfor`` command: a thin argparse front over the library's functions.

Each stage contributes its subcommands through an ``add_commands(subparsers)`` function of a
module listed in :data:`COMMAND_MODULES`; every command is a function a user can also call from Python. User
mistakes (:class:`~opfor.errors.OpforError`) print as ``FILE:LINE:COL: error: message`` and exit
1; Ctrl-C exits 130; no traceback reaches the user unless ``OPFOR_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from opfor.errors import Diagnostic, OpforError

# module -> the commands it adds. Only the module of the command being run is imported, so
# `opfor validate` does not pay for torch or rerun; `opfor --help` imports them all.
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "opfor.cli_authoring": ("validate", "run", "show"),
    "opfor.cli_data": ("record", "dataset"),
    "opfor.cli_policies": ("clone", "eval", "export"),
    "opfor.refinement.cli": ("refine", "average"),
    "opfor.cli_retention": ("retention",),
    "opfor.cli_inspect": ("inspect",),
    "opfor.cli_experiments": ("sweep", "compare"),
    "opfor.cli_watch": ("watch",),
    "opfor.cli_col": ("col",),
}

EXIT_OK, EXIT_USER_ERROR, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 130


def print_diagnostics(diagnostics: Sequence[Diagnostic]) -> None:
    """Print diagnostics to stderr, one per line."""
    for d in diagnostics:
        print(d, file=sys.stderr)


def print_json(data: object) -> None:
    """Print JSON to stdout (the ``--json`` output of every command)."""
    print(json.dumps(data, indent=2, sort_keys=False))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with ``command``'s subcommands, or every stage's when ``command`` is None."""
    parser = argparse.ArgumentParser(
        prog="opfor",
        description="Author OPFOR behaviors, clone them into neural policies, refine and audit them.",
    )
    from opfor import __version__

    parser.add_argument("--version", action="version", version=f"opfor {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    known = any(command in names for names in COMMAND_MODULES.values())
    for name, names in COMMAND_MODULES.items():
        if not known or command in names:
            importlib.import_module(name).add_commands(sub)
    return parser


def existing_path(text: str) -> Path:
    """argparse type: a path that must exist."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file or directory")
    return p


def print_error(exc: OpforError) -> None:
    """A user error as the CLI shows it: its diagnostics, then its hint."""
    print_diagnostics(exc.diagnostics)
    if exc.hint:
        print(f"hint: {exc.hint}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``opfor`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    try:
        status = args.func(args)
    except OpforError as exc:
        print_error(exc)
        return EXIT_USER_ERROR
    except BrokenPipeError:
        # `opfor show ... | head`: the reader left; say nothing more and keep the pipe closed.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    except KeyboardInterrupt:
        print(
            "interrupted; finished work is kept (rerun with --resume where the command offers it)",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except Exception as exc:
        if os.environ.get("OPFOR_DEBUG"):
            raise
        print(
            f"opfor: internal error: {type(exc).__name__}: {exc}\n"
            "(this is a bug in opfor; set OPFOR_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
