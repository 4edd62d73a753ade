"""The retention report's figures, drawn with matplotlib's object API (no pyplot state) as PNG bytes.

Each function takes the report's sources (the reference behavior first) and returns PNG bytes,
so the HTML report can embed them and the markdown report can link them.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from opfor.retention.check import RetentionResult
from opfor.retention.rules import format_rate

REFERENCE_COLOR = "#8c8c8c"
SUBJECT_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
PASS_COLOR, FAIL_COLOR = "#2ca02c", "#d62728"


def colors(n: int) -> list[str]:
    """Reference grey, then one color per checked source."""
    return [REFERENCE_COLOR, *(SUBJECT_COLORS[i % len(SUBJECT_COLORS)] for i in range(n - 1))]


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def rule_rates(results: Sequence[RetentionResult]) -> bytes:
    """Per-rule rates of every source as grouped bars, 95% intervals, the threshold as a black tick."""
    rules = [r.name for r in results[0].rules]
    n, k = len(rules), len(results)
    fig = Figure(figsize=(8, 0.9 + 0.5 * max(n, 1) * k / 2 + 0.4 * n))
    ax = fig.add_subplot()
    height = 0.8 / k
    for j, (res, color) in enumerate(zip(results, colors(k), strict=True)):
        y = np.arange(n) + (j - (k - 1) / 2) * height
        for i, rr in enumerate(res.rules):
            if rr.rate is None:
                ax.text(0.01, y[i], "never triggered", va="center", fontsize=7, color=color)
                continue
            edge = PASS_COLOR if rr.passed else FAIL_COLOR
            ax.barh(y[i], rr.rate, height * 0.9, color=color, edgecolor=edge, linewidth=1.5)
            if rr.interval:
                lo, hi = rr.interval
                ax.plot([lo, hi], [y[i], y[i]], color="black", linewidth=0.8)
            ax.text(rr.rate + 0.01, y[i], format_rate(rr.rate, rr.threshold), va="center", fontsize=7)
    for i, rr in enumerate(results[0].rules):
        ax.plot([rr.threshold] * 2, [i - 0.45, i + 0.45], color="black", linewidth=2)
    ax.set_yticks(np.arange(n), rules)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.12)
    ax.set_xlabel("rate (bar), 95% interval (line), threshold (black tick); green/red edge: pass/fail")
    ax.set_title("Retention rules")
    handles = [Patch(color=c, label=r.source.name) for r, c in zip(results, colors(k), strict=True)]
    ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=k, fontsize=8, frameon=False
    )
    return _png(fig)


def states(results: Sequence[RetentionResult]) -> bytes:
    """Left: share of time in each behavior state per source; right: shadow agreement per state."""
    labels = results[0].trace.label_names
    k = len(results)
    fig = Figure(figsize=(11, 0.8 + 0.45 * len(labels) * max(k, 2) / 2), layout="constrained")
    occ_ax, ag_ax = fig.subplots(1, 2, sharey=True)
    height = 0.8 / k
    y0 = np.arange(len(labels))
    for j, (res, color) in enumerate(zip(results, colors(k), strict=True)):
        y = y0 + (j - (k - 1) / 2) * height
        occ = [res.label_occupancy[lab] for lab in labels]
        occ_ax.barh(y, occ, height * 0.9, color=color, label=res.source.name)
        if j == 0:  # the behavior agrees with itself everywhere: nothing to draw
            continue
        agree = [np.nan if x.agreement is None else x.agreement for x in res.agreement.per_label]
        ag_ax.barh(y, agree, height * 0.9, color=color)
        for yi, a in zip(y, agree, strict=True):
            if a == a:
                ag_ax.text(a + 0.01, yi, f"{a:.1%}", va="center", fontsize=7)
    occ_ax.set_yticks(y0, labels)
    occ_ax.invert_yaxis()
    occ_ax.set_xlabel("share of decisions in the state")
    occ_ax.set_title("Behavior state occupancy")
    occ_ax.legend(fontsize=8, loc="lower right")
    ag_ax.set_xlim(0, 1.15)
    ag_ax.set_xlabel("decisions where the action equals the behavior's")
    ag_ax.set_title("Shadow agreement per state")
    return _png(fig)


def _heatmap(ax, matrix: np.ndarray, names: Sequence[str], title: str, xlabel: str, ylabel: str) -> None:
    masked = np.ma.masked_invalid(matrix)
    cmap = _cmap()
    ax.imshow(masked, cmap=cmap, vmin=0.0, vmax=1.0)
    for a in range(matrix.shape[0]):
        for b in range(matrix.shape[1]):
            v = matrix[a, b]
            if v == v and v >= 0.005:
                ax.text(
                    b,
                    a,
                    f"{v:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if v > 0.6 else "black",
                )
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)


def _cmap():
    from matplotlib import colormaps

    return colormaps["Blues"].with_extremes(bad="#eeeeee")


def transition_matrices(results: Sequence[RetentionResult]) -> bytes:
    """Each source's action-to-action transition rates as a heat map (grey: action never taken)."""
    names = results[0].trace.action_names
    fig = Figure(figsize=(4.2 * len(results), 4.4), layout="constrained")
    axes = fig.subplots(1, len(results), squeeze=False)[0]
    for ax, res in zip(axes, results, strict=True):
        _heatmap(ax, res.transitions.rates, names, res.source.name, "next action", "action")
    return _png(fig)


def confusion(results: Sequence[RetentionResult]) -> bytes:
    """For each checked source: what it did (columns) when the behavior would do a row's action."""
    names = results[0].trace.action_names
    checked = results[1:] or results  # the behavior's own matrix is the identity
    fig = Figure(figsize=(4.2 * len(checked), 4.4), layout="constrained")
    axes = fig.subplots(1, len(checked), squeeze=False)[0]
    for ax, res in zip(axes, checked, strict=True):
        c = res.agreement.confusion.astype(float)
        rows = c.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            rates = np.where(rows > 0, c / np.maximum(rows, 1), np.nan)
        _heatmap(ax, rates, names, res.source.name, "action taken", "the behavior's action")
    return _png(fig)


def returns(results: Sequence[RetentionResult]) -> bytes:
    """Per-episode returns of every source: box plot with the episodes as points."""
    data = [[e.episode_return for e in r.episodes] for r in results]
    fig = Figure(figsize=(1.8 + 1.6 * len(results), 4))
    ax = fig.add_subplot()
    ax.boxplot(
        data,
        showmeans=True,
        medianprops={"color": "black"},
        meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "black"},
    )
    rng = np.random.default_rng(0)  # fixed jitter: the same report draws the same figure
    for i, (d, color) in enumerate(zip(data, colors(len(results)), strict=True), start=1):
        ax.scatter(i + rng.uniform(-0.12, 0.12, len(d)), d, s=10, color=color, alpha=0.7, zorder=3)
    ax.set_xticks(range(1, len(results) + 1), [r.source.name for r in results], fontsize=8)
    ax.set_ylabel("episode return")
    ax.set_title("Returns (box: quartiles, diamond: mean)")
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)
