"""Plots of experiments: the comparison's Figure 3 box plot, a sweep's parameter importances."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def boxplot(png: Path, config, methods: dict[str, dict[str, Any]]) -> None:
    """Boxes of each method's run scores (its mean test return), every run drawn as a dot over its box."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(config.test.modes)
    names = [m.name for m in config.methods]
    fig, axes = plt.subplots(
        1, len(modes), figsize=(max(6.0, 1.3 * len(names)) * len(modes), 4.6), dpi=110, squeeze=False
    )
    rng = np.random.default_rng(0)
    for ax, mode in zip(axes[0], modes, strict=True):
        data = [[r["scores"][mode]["summary"]["mean"] for r in methods[n]["runs"]] for n in names]
        shown = [d if d else [np.nan] for d in data]
        ax.boxplot(shown, showmeans=True, meanprops={"marker": "^", "markerfacecolor": "#c0392b"})
        ax.set_xticks(range(1, len(names) + 1), names, rotation=20, ha="right", fontsize=8)
        for i, d in enumerate(data, start=1):
            if d:
                ax.scatter(
                    i + rng.uniform(-0.12, 0.12, len(d)), d, s=14, color="#3b6ea8", alpha=0.8, zorder=3
                )
        ax.set_title(f"test return per run ({mode} actions)", fontsize=10)
        ax.set_ylabel(f"mean return, {config.test.episodes} test episodes")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(
        f"{len(config.seeds)} runs per method; box: quartiles, line: median, triangle: mean", fontsize=9
    )
    fig.tight_layout()
    tmp = png.with_name(png.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(png)


def importances_png(png: Path, importances: dict[str, float], title: str) -> None:
    """Parameter importances as horizontal bars, the largest on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(importances)[::-1]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(names) + 1.4), dpi=110)
    ax.barh(names, [importances[n] for n in names], color="#3b6ea8")
    for i, n in enumerate(names):
        ax.text(importances[n], i, f" {importances[n]:.2f}", va="center", fontsize=8)
    ax.set_xlabel("importance (share of the objective's variance)")
    ax.set_title(title, fontsize=10)
    ax.set_xlim(0, max(1e-9, max(importances.values())) * 1.2)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def message_png(png: Path, text: str) -> None:
    """A PNG that says why there is no plot (so the file a reader looks for is never missing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 1.5), dpi=110)
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center")
    fig.savefig(png)
    plt.close(fig)
