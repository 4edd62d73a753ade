"""Decisions a one-observation policy cannot tell apart, counted exactly on a recording.

    python tools/memoryless_aliases.py DATASET [--run RUN]

An *alias* is two decisions of one recorded episode whose observations are bit for bit the same
while the behavior's actions differ. A policy that acts on the current observation alone
(``mlp``), deterministic or stochastic, gives both the same action distribution, so no such
policy can do what the behavior did at both, whatever it was trained on. The tool groups every
episode's steps by their exact observation bytes and prints one line ``memoryless_aliases
metric=value ...``:

- ``aliased_steps``: the steps of groups that hold more than one action, and ``accuracy_bound``:
  the most of the recorded decisions a deterministic memoryless policy can match (each group's
  commonest action at best);
- for the kill-box's habit ``reload-on-forward``: ``starts`` (forward starts), ``reload_aliases``
  (starts whose reload left the observation unchanged: the same input asked for the reload and
  then for the forward step) and ``reload_alias_share``;
- for its timed back-off: ``straight_backoffs`` (back-offs entered right after a forward step) and
  ``backoff_aliases``: those where a later decision of the back-off, stepping back, sees the
  observation from which the approach went forward one step before the block.

What follows, exactly, for a memoryless policy in closed loop (docs/results.md, DAgger ``mlp``):
deterministic, at a reload alias it either reloads for ever (the reload changes nothing it sees)
or skips the reload and breaks the rule; and it cannot back off past the aliased observation
without repeating its approach's forward step (a cycle: the arena and the soldiers are
deterministic). Stochastic, a start at a reload alias keeps the rule with probability at most
``p = pi(reload | o)``, at ``p / (1 - p)`` wasted reloads on average; the recording labels each such
``o`` once ``reload`` and once ``forward``, so a policy fitted to the behavior's labels has ``p =
1/2``, and ``fitted_rule_bound = 1 - reload_alias_share / 2`` bounds its rate on the behavior's
starts even if every other start kept the rule. At a back-off alias, with ``f = pi(forward | o)``,
the approach's forward step and the back-off's step back are both the behavior's with
probability ``f (1 - f) <= 1/4``.

``--run RUN`` adds what a cloned policy does there, on the windows it sees at those steps:
``run_reload_p`` (its mean probability of the reload at the reload aliases),
``run_backoff_forward`` (of the forward step at the approach's aliased step) and
``run_backoff_both`` (the mean product of that and of the step back at the back-off's).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

import numpy as np

from opfor.data import load_dataset


def _probabilities(run, obs: np.ndarray, rows: list[int], first: np.ndarray) -> np.ndarray:
    """The run's action probabilities at ``rows`` of one shard (each window within its episode)."""
    import torch

    from opfor.policies.history import gather_windows

    rows_ = np.asarray(rows, dtype=np.int64)
    with torch.inference_mode():
        windows = torch.from_numpy(gather_windows(obs, rows_, first[rows_], run.frames))
        logits, _ = run.policy.logits_and_values(windows)
    return torch.softmax(logits.double(), -1).numpy()


def alias_counts(path: str, run_path: str | None = None) -> dict[str, float]:
    """The alias counts of the dataset at ``path`` (module docstring), and ``run_path``'s probabilities."""
    ds = load_dataset(path, verify=False)
    run = None
    if run_path is not None:
        from opfor.policies import load_run

        run = load_run(run_path)
    sums: Counter = Counter()
    names = list(ds.meta["spaces"]["action"]["names"])
    forward, backward, reload = (names.index(a) for a in ("forward", "backward", "reload"))
    back_off = ds.label_names.index("back_off") if "back_off" in ds.label_names else -1
    c: Counter = Counter()
    for shard in ds.meta["shards"]:
        d = ds.path / "shards" / shard["name"]
        obs = np.load(d / "obs.npy")
        act = np.load(d / "actions.npy")
        lab = np.load(d / "label.npy")
        ep = np.load(d / "episode.npy")
        c["steps"] += len(act)
        rows = np.ascontiguousarray(obs).view(np.dtype((np.void, obs.dtype.itemsize * obs.shape[1])))[:, 0]
        new = np.r_[True, ep[1:] != ep[:-1]]
        for lo, hi in zip(np.flatnonzero(new), [*np.flatnonzero(new)[1:], len(act)], strict=True):
            _, group = np.unique(rows[lo:hi], return_inverse=True)
            pairs = np.unique(np.stack([group, act[lo:hi]], 1), axis=0)
            mixed = np.flatnonzero(np.bincount(pairs[:, 0]) > 1)
            in_mixed = np.isin(group, mixed)
            c["aliased_steps"] += int(in_mixed.sum())
            for g in mixed:
                c["unmatchable"] += int((group == g).sum() - np.bincount(act[lo:hi][group == g]).max())
        prev = np.r_[-1, act[:-1]]
        prev[new] = -1
        reload_rows, approach_rows, back_rows = [], [], []
        for t in np.flatnonzero((act == forward) & (prev >= 0) & (prev != forward)):
            c["starts"] += 1
            if prev[t] == reload and np.array_equal(obs[t], obs[t - 1]):
                c["reload_aliases"] += 1
                reload_rows.append(t - 1)
        entries = np.flatnonzero((lab == back_off) & (np.r_[-1, lab[:-1]] != back_off) & ~new)
        for t0 in entries[act[entries - 1] == forward] if back_off >= 0 else []:
            c["straight_backoffs"] += 1
            t = t0 + 1
            while t < len(act) and lab[t] == back_off and not new[t]:
                if act[t] == backward and np.array_equal(obs[t], obs[t0 - 1]):
                    c["backoff_aliases"] += 1
                    approach_rows.append(t0 - 1)
                    back_rows.append(t)
                    break
                t += 1
        if run is not None:
            first = np.maximum.accumulate(np.where(new, np.arange(len(act)), 0))
            if reload_rows:
                sums["reload_p"] += _probabilities(run, obs, reload_rows, first)[:, reload].sum()
            if approach_rows:
                f = _probabilities(run, obs, approach_rows, first)[:, forward]
                b = _probabilities(run, obs, back_rows, first)[:, backward]
                sums["backoff_forward"] += f.sum()
                sums["backoff_both"] += (f * b).sum()
    out = {k: float(v) for k, v in c.items() if k != "unmatchable"}
    out["accuracy_bound"] = 1.0 - c["unmatchable"] / max(1, c["steps"])
    out["reload_alias_share"] = c["reload_aliases"] / max(1, c["starts"])
    out["backoff_alias_share"] = c["backoff_aliases"] / max(1, c["straight_backoffs"])
    out["fitted_rule_bound"] = 1.0 - out["reload_alias_share"] / 2
    if run is not None:
        out["run_reload_p"] = sums["reload_p"] / max(1, c["reload_aliases"])
        out["run_backoff_forward"] = sums["backoff_forward"] / max(1, c["backoff_aliases"])
        out["run_backoff_both"] = sums["backoff_both"] / max(1, c["backoff_aliases"])
    return out


def main(argv: list[str]) -> int:
    """Print the dataset's line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("--run", metavar="RUN", help="a cloned run: its probabilities at the aliases")
    args = p.parse_args(argv)
    m = alias_counts(args.dataset, args.run)
    print(
        f"memoryless_aliases dataset={args.dataset} "
        + " ".join(f"{k}={v:.0f}" if v.is_integer() else f"{k}={v:.4f}" for k, v in m.items())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
