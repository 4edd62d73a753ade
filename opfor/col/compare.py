"""``opfor col compare``: learning curves and a results table over runs, grouped by task and method.

Runs of the same task and method are seeds of one curve. The figure is one panel per task, like
the paper's: the mean evaluation return over seeds against environment steps, with a band from
the lowest to the highest seed. The table gives, per method, the final return (the mean of each
seed's last evaluation point, ± the standard deviation over seeds, and a 95% t-interval), the first
step at which the mean curve reaches 200 and 250, the wall time, and the hand-over check: the
lowest evaluation point after pre-training against the pre-trained policy's return − 10%.
Each other method's row also gives its final return minus CoL's, paired by seed (the same
evaluation episodes) at the method's last step, with a 95% t-interval over the shared seeds.

``at_steps`` cuts every run after its last point at or before that many environment steps (the
same budget for runs of different lengths); ``at_seconds`` after its last point at or before that
wall time (the equal-wall-time comparison).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from opfor.col.train import read_rows, write_json
from opfor.errors import OpforError

THRESHOLDS = (200.0, 250.0)
# Two-sided 95% Student t quantiles by degrees of freedom (1..10); the normal's beyond.
_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


@dataclass
class RunCurve:
    """One run's evaluation points."""

    path: Path
    task: str
    method: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    seconds: np.ndarray
    pretrained: bool
    demos_mean: float | None


@dataclass
class Group:
    """The seeds of one method on one task."""

    task: str
    method: str
    runs: list[RunCurve] = field(default_factory=list)

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The evaluation steps every seed has, and returns (seeds × steps) on them."""
        common = sorted(set.intersection(*(set(r.steps.tolist()) for r in self.runs)))
        steps = np.array(common, dtype=np.int64)
        rows = [np.interp(steps, r.steps, r.returns) for r in self.runs]
        return steps, np.array(rows)


def load_run(path: str | Path) -> RunCurve:
    """A run directory made by ``opfor col train``; a one-line error for anything else."""
    p = Path(path)
    meta_path, csv_path = p / "run.json", p / "evaluations.csv"
    if not meta_path.is_file() or not csv_path.is_file():
        raise OpforError(f"{p}: not a CoL run (it needs run.json and evaluations.csv from 'opfor col train')")
    try:
        meta = json.loads(meta_path.read_text())
        rows = read_rows(csv_path)
    except (json.JSONDecodeError, KeyError, ValueError) as exc:
        raise OpforError(f"{p}: unreadable run files ({exc})") from None
    if meta.get("kind") != "opfor-col-run" or not rows:
        raise OpforError(f"{p}: not a CoL run, or it has no evaluation point yet")
    demos = meta.get("demos") or {}
    pretrained = meta.get("pretrained_updates")
    if pretrained is None and (p / "checkpoint" / "state.json").is_file():  # a run still going
        pretrained = json.loads((p / "checkpoint" / "state.json").read_text()).get("pretrained_updates", 0)
    return RunCurve(
        path=p,
        task=meta["task"],
        method=meta["method"],
        seed=int(meta["seed"]),
        steps=np.array([r["steps"] for r in rows]),
        returns=np.array([r["mean_return"] for r in rows]),
        seconds=np.array([r["seconds"] for r in rows]),
        pretrained=int(pretrained or 0) > 0,
        demos_mean=demos.get("mean_return"),
    )


def cut(run: RunCurve, at_steps: int | None = None, at_seconds: float | None = None) -> RunCurve | None:
    """The run's points up to ``at_steps`` steps and ``at_seconds`` wall time (None: no point left)."""
    keep = np.ones(len(run.steps), dtype=bool)
    if at_steps is not None:
        keep &= run.steps <= at_steps
    if at_seconds is not None:
        keep &= run.seconds <= at_seconds
    n = len(keep) if keep.all() else int(np.argmin(keep))  # the points before the first one cut
    if n == 0:
        return None
    return replace(run, steps=run.steps[:n], returns=run.returns[:n], seconds=run.seconds[:n])


def paired_against(group: Group, reference: Group) -> dict[str, Any] | None:
    """The group's final return minus the reference's at the same step, per shared seed, with a t-interval."""
    ref = {r.seed: r for r in reference.runs}
    diffs = []
    for run in group.runs:
        other = ref.get(run.seed)
        if other is None or other.steps[-1] < run.steps[-1]:
            continue
        diffs.append(float(run.returns[-1] - np.interp(run.steps[-1], other.steps, other.returns)))
    if not diffs:
        return None
    d = np.array(diffs)
    half = t95(len(d)) * d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.nan
    ci = [float(d.mean() - half), float(d.mean() + half)] if len(d) > 1 else None
    return {"against": reference.method, "mean": float(d.mean()), "ci95": ci, "diffs": d.tolist()}


def t95(n: int) -> float:
    """The two-sided 95% t quantile for ``n`` samples."""
    return _T95.get(n - 1, 1.96) if n > 1 else math.nan


def first_reach(steps: np.ndarray, curve: np.ndarray, threshold: float) -> int | None:
    """The first step at which ``curve`` is at least ``threshold`` (None: never)."""
    hit = np.nonzero(curve >= threshold)[0]
    return int(steps[hit[0]]) if len(hit) else None


def handover(run: RunCurve) -> dict[str, Any] | None:
    """The pre-trained return, the lowest point after it, and whether that stays ≥ return − 10%."""
    if not run.pretrained or len(run.returns) < 2:
        return None
    start = float(run.returns[0])
    low = float(run.returns[1:].min())
    floor = start - 0.1 * abs(start)
    return {"pretrained": start, "lowest_after": low, "floor": floor, "held": low >= floor}


def summarize(group: Group) -> dict[str, Any]:
    """The table row of a group."""
    finals = np.array([r.returns[-1] for r in group.runs])
    n = len(finals)
    steps, grid = group.grid()
    mean_curve = grid.mean(axis=0)
    half = t95(n) * finals.std(ddof=1) / math.sqrt(n) if n > 1 else math.nan
    hand = [h for r in group.runs if (h := handover(r)) is not None]
    return {
        "task": group.task,
        "method": group.method,
        "seeds": sorted(r.seed for r in group.runs),
        "final_steps": int(min(r.steps[-1] for r in group.runs)),
        "final_mean": float(finals.mean()),
        "final_std": float(finals.std(ddof=1)) if n > 1 else 0.0,
        "final_ci95": [float(finals.mean() - half), float(finals.mean() + half)] if n > 1 else None,
        "finals": finals.tolist(),
        **{f"steps_to_{int(t)}": first_reach(steps, mean_curve, t) for t in THRESHOLDS},
        "seconds_mean": float(np.mean([r.seconds[-1] for r in group.runs])),
        "handover_held": all(h["held"] for h in hand) if hand else None,
        "handover": hand,
        "demos_mean": next((r.demos_mean for r in group.runs if r.demos_mean is not None), None),
    }


def _fmt_steps(v: int | None) -> str:
    return "never" if v is None else f"{v / 1000:.0f}k"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The results as a Markdown table."""
    lines = [
        "| task | method | seeds | steps | final return (mean ± std) | 95% CI "
        "| to 200 | to 250 | hand-over | wall | − col, paired (95% CI) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ci = "—" if r["final_ci95"] is None else f"[{r['final_ci95'][0]:.0f}, {r['final_ci95'][1]:.0f}]"
        held = {None: "—", True: "held", False: "dropped"}[r["handover_held"]]
        paired = r.get("paired")
        vs = "—"
        if paired is not None:
            vs = f"{paired['mean']:+.1f}"
            if paired["ci95"] is not None:
                vs += f" [{paired['ci95'][0]:+.0f}, {paired['ci95'][1]:+.0f}]"
            n = len(paired["diffs"])
            vs += f" ({n} seed{'s' if n > 1 else ''})"
        lines.append(
            f"| {r['task']} | {r['method']} | {len(r['seeds'])} | {r['final_steps'] / 1000:.0f}k | "
            f"{r['final_mean']:.1f} ± {r['final_std']:.1f} | {ci} | {_fmt_steps(r['steps_to_200'])} | "
            f"{_fmt_steps(r['steps_to_250'])} | {held} | {r['seconds_mean'] / 60:.0f} min | {vs} |"
        )
    return "\n".join(lines) + "\n"


def plot(groups: list[Group], path: Path) -> None:
    """The learning-curve figure (PNG): one panel per task, mean and min–max band per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({g.task for g in groups})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6.5 * len(tasks), 4.5), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        demos = None
        for g in (g for g in groups if g.task == task):
            steps, grid = g.grid()
            mean = grid.mean(axis=0)
            (line,) = ax.plot(steps, mean, label=f"{g.method} ({len(g.runs)})")
            if len(g.runs) > 1:
                ax.fill_between(steps, grid.min(axis=0), grid.max(axis=0), color=line.get_color(), alpha=0.2)
            demos = demos or next((r.demos_mean for r in g.runs if r.demos_mean is not None), None)
        if demos is not None:
            ax.axhline(demos, color="gray", linestyle="--", linewidth=1, label="demonstrations")
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def compare_runs(
    runs: list[str | Path],
    out: str | Path,
    at_steps: int | None = None,
    at_seconds: float | None = None,
) -> dict[str, Any]:
    """Group the runs (cut at ``at_steps``/``at_seconds``); write curves.png, results.md, results.json."""
    if not runs:
        raise OpforError("give at least one run directory to compare")
    if (at_steps is not None and at_steps < 0) or (at_seconds is not None and at_seconds < 0):
        raise OpforError("--at and --at-seconds must not be negative")
    groups: dict[tuple[str, str], Group] = defaultdict(lambda: Group("", ""))
    for path in runs:
        run = cut(load_run(path), at_steps, at_seconds)
        if run is None:
            raise OpforError(f"{path}: no evaluation point within the cut (--at / --at-seconds)")
        g = groups[(run.task, run.method)]
        g.task, g.method = run.task, run.method
        if any(r.seed == run.seed for r in g.runs):
            raise OpforError(f"{path}: a second run of {run.method} on {run.task} with seed {run.seed}")
        g.runs.append(run)
    ordered = sorted(groups.values(), key=lambda g: (g.task, g.method != "col", g.method))
    rows = [summarize(g) for g in ordered]
    for g, row in zip(ordered, rows, strict=True):
        reference = groups.get((g.task, "col"))
        if reference is not None and g.method != "col":
            row["paired"] = paired_against(g, reference)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    plot(ordered, folder / "curves.png")
    (folder / "results.md").write_text(markdown_table(rows))
    summary = {
        "groups": rows,
        "runs": [str(r.path) for g in ordered for r in g.runs],
        "at_steps": at_steps,
        "at_seconds": at_seconds,
    }
    write_json(folder / "results.json", summary)
    return summary
