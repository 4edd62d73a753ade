"""What a refinement shows while it runs: a rich progress bar and one line per evaluation point."""

from __future__ import annotations

import time

from rich.console import Console

from opfor.refinement.evaluation import EvalPoint
from opfor.retention.rules import percent


def eval_line(point: EvalPoint) -> str:
    """One evaluation point as a line of text."""
    s = point.summary
    line = (
        f"step {point.steps:>9,}  return mean {s['mean']:7.2f}  median {s['median']:7.2f}  "
        f"max {s['max']:7.2f}  std {s['std']:6.2f}  kills {s['kills']:5.1f}  "
        f"friendly {s['friendly_kills']:4.1f}  walls {s['wall_hits']:4.1f}"
    )
    for name, r in point.rules.items():
        rate = percent(r["rate"])
        if other := r.get("other"):
            rate += f" ({other['mode']} {percent(other['rate'])})"
        line += f"  {name} {rate}{'' if r['passed'] else ' FAIL'}"
    if "mean_other_mode" in s:
        line += f"  other mode's mean {s['mean_other_mode']:.2f}"
    if "shield_override_rate" in s:
        line += f"  shield overrides {100 * s['shield_override_rate']:.2f}%"
    for name, c in point.constraint.items():
        broken = "n/a" if c["violation_rate"] is None else f"{100 * c['violation_rate']:.1f}%"
        line += f"  λ {name} {c['lambda']:.2f} (training: {broken} broken)"
    if point.bc_strength:
        line += f"  bc {point.bc_strength:.3g}"
    return line


class RefineProgress:
    """A progress bar (when ``bar``) and evaluation lines (when ``lines``) on stderr."""

    def __init__(self, total: int, bar: bool, lines: bool):
        self.total, self.lines = total, lines
        self.console = Console(stderr=True)
        self.progress = None
        self._last = 0.0
        if bar:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(
                TextColumn("refine"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rate]:>6.0f} steps/s  {task.fields[status]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=self.console,
            )
            self.console = self.progress.console
            self.task = self.progress.add_task("refine", total=total, rate=0.0, status="")
            self.progress.start()
        self._t0, self._n0 = time.perf_counter(), 0

    def start(self, steps: int) -> None:
        """Training (re)starts at ``steps`` decisions."""
        self._t0, self._n0 = time.perf_counter(), steps
        if self.progress is not None:
            self.progress.update(self.task, completed=steps)

    def step(self, steps: int, status: str = "") -> None:
        """Training has reached ``steps`` decisions (redrawn at most 5 times a second)."""
        now = time.perf_counter()
        if self.progress is None or now - self._last < 0.2:
            return
        self._last = now
        rate = (steps - self._n0) / max(1e-9, now - self._t0)
        self.progress.update(self.task, completed=min(steps, self.total), rate=rate, status=status)

    def print(self, text: str) -> None:
        """A line above the bar."""
        if self.lines:
            self.console.print(text, highlight=False, markup=False, soft_wrap=True)

    def evaluation(self, point: EvalPoint) -> None:
        """Report an evaluation point."""
        self.print(eval_line(point))

    def close(self) -> None:
        """Stop the bar."""
        if self.progress is not None:
            self.progress.stop()
