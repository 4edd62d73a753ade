"""What a dataset holds, for a designer: counts, returns, histograms, state-machine coverage; re-splitting.

Coverage compares the state changes seen between consecutive steps of an episode with the
transitions the state machine declares, so a designer sees which of their edges the recording
never exercised (and which situation to add to the arena to exercise them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from opfor.behavior import Behavior, StateMachine
from opfor.data.store import (
    DEMONSTRATIONS,
    META,
    Dataset,
    load_dataset,
    make_split,
    return_stats,
    write_json_atomic,
)


def declared_transitions(behavior: Behavior) -> list[dict[str, Any]] | None:
    """A state machine's edges as ``{from, to, when, line}`` (``from: "*"`` for from_any); None otherwise."""
    if not isinstance(behavior, StateMachine):
        return None
    names = behavior.labels
    rows = [
        {"from": "*", "to": names[t.target], "when": t.when_text, "line": t.location.line}
        for t in behavior.from_any
    ]
    rows += [
        {"from": s.name, "to": names[t.target], "when": t.when_text, "line": t.location.line}
        for s in behavior.states
        for t in s.transitions
    ]
    return rows


def _counts(ds: Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Label x action counts, label -> label change counts, and first labels of episodes."""
    n_l, n_a = len(ds.label_names), len(ds.action_names)
    label_action = np.zeros(n_l * n_a, np.int64)
    changes = np.zeros(n_l * n_l, np.int64)
    firsts = np.zeros(n_l, np.int64)
    for shard in ds.shards:
        lab = np.asarray(shard.label, np.int64)
        act = np.asarray(shard.actions, np.int64)
        label_action += np.bincount(lab * n_a + act, minlength=n_l * n_a)
        # Shards hold whole episodes, so every episode boundary lies inside one shard.
        same = shard.episode[1:] == shard.episode[:-1]
        a, b = lab[:-1][same], lab[1:][same]
        moved = a != b
        changes += np.bincount(a[moved] * n_l + b[moved], minlength=n_l * n_l)
        firsts += np.bincount(lab[np.r_[True, ~same]], minlength=n_l)
    return label_action.reshape(n_l, n_a), changes.reshape(n_l, n_l), firsts


def _coverage(declared: list[dict[str, Any]], labels: tuple[str, ...], changes: np.ndarray) -> dict[str, Any]:
    index = {name: i for i, name in enumerate(labels)}
    pairs: dict[tuple[str, str], list[dict[str, Any]]] = {}
    unobservable = []
    for edge in declared:
        sources = [s for s in labels if s != edge["to"]] if edge["from"] == "*" else [edge["from"]]
        if edge["from"] == edge["to"]:
            unobservable.append(edge)  # a self-loop restarts the state; labels cannot show it
        for s in sources:
            if s != edge["to"]:
                pairs.setdefault((s, edge["to"]), []).append(edge)

    def row(a: str, b: str) -> dict[str, Any]:
        return {
            "from": a,
            "to": b,
            "count": int(changes[index[a], index[b]]),
            "declared_by": [
                {"from": e["from"], "when": e["when"], "line": e["line"]} for e in pairs.get((a, b), [])
            ],
        }

    seen = sorted((row(a, b) for a, b in pairs if changes[index[a], index[b]]), key=lambda r: -r["count"])
    never = [row(a, b) for a, b in pairs if not changes[index[a], index[b]]]
    undeclared = [
        row(labels[i], labels[j])
        for i, j in zip(*np.nonzero(changes), strict=True)
        if (labels[i], labels[j]) not in pairs
    ]
    return {
        "declared": len(pairs),
        "seen_count": len(seen),
        "seen": seen,
        "never": never,
        "undeclared": undeclared,
        "unobservable": unobservable,
    }


HISTOGRAM_BINS = 10


def action_histograms(actions: np.ndarray, low: np.ndarray, high: np.ndarray, names: list[str]) -> list[dict]:
    """Per action dimension: its range, mean, std and a histogram over the action space's bounds."""
    rows = []
    for i, name in enumerate(names):
        a = actions[:, i].astype(np.float64)
        lo, hi = float(low[i]), float(high[i])
        if not (np.isfinite(lo) and np.isfinite(hi)):
            lo, hi = float(a.min()), float(a.max())
        counts, edges = np.histogram(a, bins=HISTOGRAM_BINS, range=(lo, hi if hi > lo else lo + 1.0))
        rows.append(
            {
                "name": name,
                "low": float(low[i]),
                "high": float(high[i]),
                "mean": float(a.mean()),
                "std": float(a.std()),
                "min": float(a.min()),
                "max": float(a.max()),
                "histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
            }
        )
    return rows


def _sizes(ds: Dataset) -> dict[str, Any]:
    """Steps, episodes, shards, bytes, episode lengths and how the episodes ended."""
    terminated = sum(1 for s in ds.shards for e in s.episode_rows if e[4])
    return {
        "steps": ds.num_steps,
        "episodes": ds.num_episodes,
        "shards": len(ds.shards),
        "bytes": sum(f.stat().st_size for f in ds.path.rglob("*") if f.is_file()),
        "episode_length": {
            "mean": float(ds.episode_lengths.mean()),
            "min": int(ds.episode_lengths.min()),
            "max": int(ds.episode_lengths.max()),
        },
        "terminated": terminated,
        "truncated": ds.num_episodes - terminated,
    }


def _demonstrations_info(ds: Dataset) -> dict[str, Any]:
    meta = ds.meta
    returns = ds.episode_returns
    space = ds.action_space
    actions = np.concatenate([np.asarray(s.actions) for s in ds.shards])
    n = len(returns)
    return {
        "kind": ds.kind,
        "path": str(ds.path),
        "sha256": ds.sha256,
        "task": meta["task"],
        "demonstrator": meta["demonstrator"],
        "behavior": None
        if not meta.get("behavior")
        else {k: meta["behavior"][k] for k in ("name", "kind", "source", "sha256")},
        "seed": meta["recording"]["seed"],
        "versions": meta["versions"],
        **_sizes(ds),
        "returns": {
            **return_stats(returns.tolist()),
            # Normal-approximation 95% interval of the mean (sample std).
            "ci95": float(1.96 * returns.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
        },
        "actions": action_histograms(actions, space.low, space.high, list(ds.action_names)),
        "recording": meta.get("timing"),
    }


def reloads_after_reload(ds: Dataset) -> int:
    """How often the recorded behavior chose a reload right after its own reload, in one episode.

    The arena treats such a reload as void (it changes nothing), and a policy cloned from a
    behavior that never chooses one has it voided at play time (``void_repeated_reload`` in its
    policy.json, docs/cloning.md); a behavior that does author one keeps it. Only the behavior's
    own episodes count: a DAgger round's shards hold its labels on a policy's trajectory, where
    the action before was the policy's.
    """
    if "reload" not in ds.action_names:
        return 0
    reload = ds.action_names.index("reload")
    count = 0
    for shard, entry in zip(ds.shards, ds.meta["shards"], strict=True):
        if entry.get("dagger_round"):
            continue
        actions = np.asarray(shard.actions)
        again = (actions[1:] == reload) & (actions[:-1] == reload) & (np.asarray(shard.step[1:]) > 0)
        count += int(np.count_nonzero(again))
    return count


def dataset_info(ds: Dataset) -> dict[str, Any]:
    """Everything ``opfor dataset info`` shows, as a JSON-ready dict."""
    if ds.kind == DEMONSTRATIONS:
        return _demonstrations_info(ds)
    meta = ds.meta
    label_action, changes, firsts = _counts(ds)
    actions = label_action.sum(axis=0)
    declared = meta["behavior"].get("transitions")
    test_steps = int(ds.episode_lengths[ds.test_episodes].sum())
    return {
        "path": str(ds.path),
        "sha256": ds.sha256,
        "behavior": {k: meta["behavior"][k] for k in ("name", "kind", "source", "sha256")},
        "arena": {
            "name": meta["arena"]["config"]["name"],
            "source": meta["arena"]["source"],
            "episode_steps": meta["recording"]["episode_steps"],
        },
        "seed": meta["recording"]["seed"],
        "versions": meta["versions"],
        **_sizes(ds),
        "returns": return_stats(ds.episode_returns.tolist()),
        "actions": {name: int(n) for name, n in zip(ds.action_names, actions, strict=True)},
        "reloads_after_reload": reloads_after_reload(ds),
        "labels": {
            name: {
                "steps": int(label_action[i].sum()),
                "actions": {a: int(n) for a, n in zip(ds.action_names, label_action[i], strict=True) if n},
                "episode_starts": int(firsts[i]),
            }
            for i, name in enumerate(ds.label_names)
        },
        "transitions": _coverage(declared, ds.label_names, changes) if declared is not None else None,
        "split": {
            "test_fraction": meta["split"]["test_fraction"],
            "seed": meta["split"]["seed"],
            "train_episodes": len(ds.train_episodes),
            "test_episodes": len(ds.test_episodes),
            "train_steps": ds.num_steps - test_steps,
            "test_steps": test_steps,
        },
        "recording": meta.get("timing"),
        # DAgger rounds added to the recording (opfor clone --dagger): steps the behavior labelled
        # on a policy's own trajectories, in shards of their own.
        "dagger_rounds": [
            {
                k: r.get(k)
                for k in ("round", "policy", "run", "beta", "episodes", "steps", "agreement_in_round")
            }
            | {"mean_return": r["returns"]["mean"], "shards": len(r["shards"])}
            for r in meta.get("dagger", {}).get("rounds", [])
        ],
    }


def split_dataset(path: str | Path, test_fraction: float, seed: int | None = None) -> dict[str, Any]:
    """Store a new whole-episode train/test split (seed: the recording's by default); returns it."""
    ds = load_dataset(path, verify=False)
    seed = ds.meta["recording"]["seed"] if seed is None else seed
    split = {
        "test_fraction": test_fraction,
        "seed": seed,
        "test_episodes": make_split(ds.num_episodes, test_fraction, seed),
    }
    meta = dict(ds.meta, split=split)
    write_json_atomic(ds.path / META, meta)
    return split
