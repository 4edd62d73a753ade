"""Bench: how fast opfor refuses what it must refuse, and reads what it must read.

Times ``opfor validate``'s work (in-process, imports excluded) on an alias bomb, a 50 MB file, a
file of 100,001 values, a condition nested 10,000 parentheses deep, and on a large valid state
machine (8,000 states, about 0.8 MB), which it reads with libyaml's parser and opfor's composer;
``pyyaml_s`` is PyYAML's own pure-Python ``safe_load`` of that machine (no validation), for scale.

    python tools/bench/inputs.py
    inputs bomb_ms=... huge_50mb_ms=... values_100k_s=... parens_10k_ms=... states_8k_s=... pyyaml_s=...
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from pathlib import Path

import yaml

from opfor.cli import main
from opfor.yamlio import MAX_NODES


def _validate(path: Path) -> tuple[float, int]:
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = main(["validate", str(path)])
    return time.perf_counter() - start, code


def main_bench() -> None:
    """Print one line of figures."""
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        bomb = d / "bomb.yaml"
        bomb.write_text(
            "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
            + "".join(
                f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n"
                for p, c in zip("abcdefgh", "bcdefghi", strict=True)
            )
        )
        huge = d / "huge.yaml"
        with huge.open("wb") as f:
            f.write(b"initial: s0\nstates:\n")
            block = b"".join(b"  s%07d: {action: forward}\n" % i for i in range(10_000))
            while f.tell() < 50 * 2**20:
                f.write(block)
        values = d / "values.yaml"
        values.write_text("x: [" + "1," * MAX_NODES + "1]\n")
        parens = d / "parens.yaml"
        parens.write_text(
            "initial: a\nstates:\n  a:\n    action: forward\n    transitions:\n"
            f"      - {{to: a, when: {'(' * 10_000}enemy_ahead{')' * 10_000}}}\n"
        )
        states = d / "states.yaml"
        states.write_text(
            "initial: s0\nstates:\n"
            + "".join(
                f"  s{i}:\n    action: forward\n    transitions:\n      - to: s{(i + 1) % 8000}\n"
                f"        when: enemy_ahead and ammo > 3\n"
                for i in range(8000)
            )
        )
        warm = d / "warm.yaml"  # the first validate imports what it needs: not part of the figures
        warm.write_text("initial: a\nstates:\n  a: {action: forward}\n")
        _validate(warm)
        figures = {}
        for name, path, unit, expect in (
            ("bomb_ms", bomb, 1e3, 1),
            ("huge_50mb_ms", huge, 1e3, 1),
            ("values_100k_s", values, 1, 1),
            ("parens_10k_ms", parens, 1e3, 1),
            ("states_8k_s", states, 1, 0),
        ):
            seconds, code = _validate(path)
            assert code == expect, (name, code)
            figures[name] = seconds * unit
        start = time.perf_counter()
        yaml.safe_load(states.read_text())
        figures["pyyaml_s"] = time.perf_counter() - start
    print("inputs " + " ".join(f"{k}={v:.2f}" if v < 100 else f"{k}={v:.0f}" for k, v in figures.items()))


if __name__ == "__main__":
    main_bench()
