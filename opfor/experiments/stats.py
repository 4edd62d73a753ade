"""Statistics over runs: bootstrap intervals, the interquartile mean (rliable), correlations (scipy).

"Method A beats B" is a statement about runs, and a handful of runs at that. The tools are the
field's (Agarwal et al., *Deep RL at the Edge of the Statistical Precipice*, NeurIPS 2021, and
its library ``rliable``): the mean and the interquartile mean (IQM: the mean of the middle 50%
of runs, robust to one collapsed run, less noisy than the median) with stratified-bootstrap 95%
confidence intervals, and the probability of improvement P(A > B) -- the chance that a run of
A scores above a run of B -- with its own interval. One task here, so the stratified bootstrap
resamples runs within the one task.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

BOOTSTRAP_REPS = 10_000


def _bootstrap(data, func, reps: int, seed: int):
    """rliable's stratified bootstrap: point estimates and 95% percentile intervals."""
    from rliable import library as rly

    with warnings.catch_warnings():
        # arch (rliable's bootstrap) warns about the RandomState rliable hands it.
        warnings.simplefilter("ignore", FutureWarning)
        return rly.get_interval_estimates(data, func, reps=reps, random_state=np.random.RandomState(seed))


def correlation(xs: Sequence[float], ys: Sequence[float]) -> dict[str, float | None]:
    """Pearson and Spearman correlation of ``xs`` with ``ys``, with two-sided p-values (None if undefined)."""
    from scipy import stats

    x, y = np.asarray(xs, float), np.asarray(ys, float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        note = "fewer than 3 trials" if len(x) < 3 else "constant"
        return {"pearson": None, "pearson_p": None, "spearman": None, "spearman_p": None, "note": note}
    p = stats.pearsonr(x, y)
    s = stats.spearmanr(x, y)
    return {
        "pearson": _finite(p.statistic),
        "pearson_p": _finite(p.pvalue),
        "spearman": _finite(s.statistic),
        "spearman_p": _finite(s.pvalue),
    }


def _finite(v: float) -> float | None:
    v = float(v)
    return None if math.isnan(v) else v


def interval_estimates(
    scores: Mapping[str, Sequence[float]], reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """Per method: mean and IQM over its runs, each with a stratified-bootstrap 95% interval."""
    from rliable import metrics

    def aggregates(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])

    data = {k: np.asarray(v, float).reshape(-1, 1) for k, v in scores.items() if len(v)}
    points, intervals = _bootstrap(data, aggregates, reps, seed)
    out = {}
    for k in data:
        (mean, iqm), ((mean_lo, iqm_lo), (mean_hi, iqm_hi)) = points[k], intervals[k]
        out[k] = {
            "runs": int(data[k].shape[0]),
            "mean": float(mean),
            "mean_ci": [float(mean_lo), float(mean_hi)],
            "iqm": float(iqm),
            "iqm_ci": [float(iqm_lo), float(iqm_hi)],
        }
    return out


def improvement_probabilities(
    scores: Mapping[str, Sequence[float]], against: str, reps: int = BOOTSTRAP_REPS, seed: int = 0
) -> dict[str, dict[str, Any]]:
    """P(method > ``against``) for every other method, with a stratified-bootstrap 95% interval."""
    from rliable import metrics

    base = np.asarray(scores[against], float).reshape(-1, 1)
    pairs = {
        k: (np.asarray(v, float).reshape(-1, 1), base) for k, v in scores.items() if k != against and len(v)
    }
    if not pairs or not len(base):
        return {}
    points, intervals = _bootstrap(
        pairs, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]), reps, seed
    )
    return {
        k: {"p": float(points[k][0]), "ci": [float(intervals[k][0][0]), float(intervals[k][1][0])]}
        for k in pairs
    }


def describe(values: Sequence[float]) -> dict[str, float]:
    """Mean, median, max, min and population σ (the paper's Table 2 columns) of the runs' scores."""
    x = np.asarray(values, float)
    return {
        "runs": len(x),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "max": float(x.max()),
        "min": float(x.min()),
        "std": float(x.std()),
    }
