"""Measures that need no rules: shadow agreement, action-transition fingerprints, state occupancy.

- **Shadow agreement**: at every decision of the agent's trajectory, did its action equal the
  authored behavior's (fed the same percepts, its state evolving on that trajectory)? Overall,
  per state of the behavior, and as a confusion matrix (behavior's action x agent's action).
- **Transition fingerprint**: the matrix of action-to-action transition rates within episodes
  (row ``a``: how often each action follows ``a``), and its divergence from another source's:
  the Jensen-Shannon divergence (bits, 0 = identical, 1 = disjoint) of each row, weighted by how
  often the two sources take that row's action. A row one source never visits counts as fully
  divergent: never doing what the behavior does is the largest difference there is.
- **Occupancy**: how much of the time the behavior is in each of its states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from opfor.retention.trace import Trace


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float] | None:
    """The 95% Wilson score interval of a rate (None with no trials)."""
    if trials <= 0:
        return None
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def js_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence in bits of two distributions (normalised here), in [0, 1]."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    p, q = p / p.sum(), q / q.sum()
    m = (p + q) / 2

    def kl(a: np.ndarray) -> float:
        nz = a > 0
        return float(np.sum(a[nz] * np.log2(a[nz] / m[nz])))

    return max(0.0, min(1.0, (kl(p) + kl(q)) / 2))


@dataclass(frozen=True)
class Transitions:
    """Action-to-action transition counts within episodes, and each action's share of decisions."""

    counts: np.ndarray  # (A, A): counts[a, b] = decisions with action b right after action a
    action_counts: np.ndarray  # (A,): decisions with each action

    @property
    def rates(self) -> np.ndarray:
        """Row-normalised counts; NaN rows for actions never followed by another decision."""
        rows = self.counts.sum(axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rows > 0, self.counts / np.maximum(rows, 1), np.nan)

    @property
    def row_share(self) -> np.ndarray:
        """The share of all transitions that start from each action."""
        total = self.counts.sum()
        return self.counts.sum(axis=1) / total if total else np.zeros(len(self.counts))

    @property
    def action_share(self) -> np.ndarray:
        """The share of decisions spent on each action."""
        total = self.action_counts.sum()
        return self.action_counts / total if total else np.zeros(len(self.action_counts))


def transitions(trace: Trace) -> Transitions:
    """The transition counts of a trace's actions (never across an episode's boundary)."""
    n = len(trace.action_names)
    a = trace.actions
    same_episode = trace.episode_index[1:] == trace.episode_index[:-1]
    pairs = a[:-1][same_episode] * n + a[1:][same_episode]
    counts = np.bincount(pairs, minlength=n * n).reshape(n, n)
    return Transitions(counts, np.bincount(a, minlength=n))


@dataclass(frozen=True)
class Fingerprint:
    """How far one source's transition matrix is from another's (the reference's)."""

    divergence: float  # occupancy-weighted Jensen-Shannon divergence of the rows, bits
    row_divergence: np.ndarray  # (A,) per row; NaN where neither source takes the action
    row_weight: np.ndarray  # (A,) the mean of the two sources' row shares
    action_divergence: float  # JS divergence of the two action distributions
    largest: list[tuple[int, int, float, float]]  # (a, b, reference rate, subject rate), biggest changes


def fingerprint(reference: Transitions, subject: Transitions, top: int = 6) -> Fingerprint:
    """Compare ``subject``'s transition matrix with ``reference``'s (see the module docstring)."""
    n = len(reference.counts)
    ref_rows, sub_rows = reference.counts.sum(axis=1), subject.counts.sum(axis=1)
    rows = np.full(n, np.nan)
    for a in range(n):
        if ref_rows[a] and sub_rows[a]:
            rows[a] = js_divergence(reference.counts[a], subject.counts[a])
        elif ref_rows[a] or sub_rows[a]:
            rows[a] = 1.0
    weight = (reference.row_share + subject.row_share) / 2
    divergence = float(np.nansum(rows * weight) / weight.sum()) if weight.sum() else 0.0
    # Rank transitions by how much they change the habit, weighted by how often it comes up: the
    # change in the rate of a -> b, times the share of decisions that take a.
    ref_rates, sub_rates = reference.rates, subject.rates
    diff = np.abs(np.nan_to_num(sub_rates) - np.nan_to_num(ref_rates)) * weight[:, None]
    order = np.argsort(diff, axis=None, kind="stable")[::-1][:top]
    largest = [
        (int(a), int(b), float(np.nan_to_num(ref_rates[a, b])), float(np.nan_to_num(sub_rates[a, b])))
        for a, b in (np.unravel_index(i, diff.shape) for i in order)
        if diff[a, b] > 0
    ]
    if reference.action_counts.sum() and subject.action_counts.sum():
        action_div = js_divergence(reference.action_counts, subject.action_counts)
    else:
        action_div = 0.0
    return Fingerprint(divergence, rows, weight, action_div, largest)


@dataclass(frozen=True)
class LabelAgreement:
    """Agreement with the shadow while the behavior is in one state."""

    label: str
    decisions: int
    occupancy: float
    agreement: float | None  # None when the behavior never was in the state


@dataclass(frozen=True)
class Agreement:
    """How often the agent did what the authored behavior would have done, on its own trajectory."""

    overall: float
    per_label: list[LabelAgreement]
    confusion: np.ndarray  # (A, A): confusion[s, a] = decisions where the behavior says s, the agent does a
    per_episode: np.ndarray  # (E,) agreement of each episode


def agreement(trace: Trace) -> Agreement:
    """Shadow agreement of a trace, overall, per behavior state and per episode."""
    same = trace.actions == trace.shadow
    n_actions, n_labels = len(trace.action_names), len(trace.label_names)
    counts = np.bincount(trace.labels, minlength=n_labels)
    agree = np.bincount(trace.labels, weights=same, minlength=n_labels)
    per_label = [
        LabelAgreement(
            name,
            int(counts[i]),
            float(counts[i] / len(trace)),
            float(agree[i] / counts[i]) if counts[i] else None,
        )
        for i, name in enumerate(trace.label_names)
    ]
    confusion = np.bincount(trace.shadow * n_actions + trace.actions, minlength=n_actions**2)
    per_episode = np.add.reduceat(same.astype(np.int64), trace.starts[:-1]) / trace.lengths
    return Agreement(float(same.mean()), per_label, confusion.reshape(n_actions, n_actions), per_episode)


def occupancy(labels: np.ndarray, n: int) -> np.ndarray:
    """The share of decisions spent in each of ``n`` labels."""
    counts = np.bincount(labels, minlength=n)
    return counts / max(counts.sum(), 1)
