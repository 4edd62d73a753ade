"""Weight averaging: one policy from several refinements of one start (``opfor average``).

Runs refined from the same policy with small steps (PPO's clipped updates, a low learning rate)
stay in one basin of the loss, so the uniform average of their weights is a policy of that basin
too, and often a better one than each of them: what the runs learned in common adds up, and what
each run's own draws put into its weights partly cancels. This is a "model soup" (Wortsman et al.,
ICML 2022: averaging weights of fine-tuned models) and, over the points of one run, stochastic
weight averaging (Izmailov et al., UAI 2018). Averaging runs that did not start from one policy
gives no such policy: independently trained networks have no reason to line up weight for weight.

:func:`average_runs` checks that the runs share a network, an arena and a behavior check, and
writes a complete run dir (``policy.json``, ``policy.safetensors``, a ``policy.zip`` that
``PPO.load`` opens, ``metrics.json`` and ``run.json`` naming the runs averaged), which every
command that reads a run accepts: ``opfor eval``, ``opfor retention``, ``opfor export``, ``opfor
refine``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from opfor.errors import OpforError
from opfor.policies.run import Run, arena_differences, foreign_files, load_run, save_run


def average_runs(sources: Sequence[str | Path], out: str | Path) -> Run:
    """Write the run at ``out`` whose weights are the uniform average of ``sources``' weights.

    A run listed twice counts twice (weight 2 / len(sources)).
    """
    out = Path(out)
    if len(sources) < 2:
        raise OpforError(
            "give at least two runs to average", hint="opfor average RUN RUN [RUN ...] --out DIR"
        )
    _check_out(out)
    runs = [load_run(s) for s in sources]
    first = runs[0]
    for run in runs[1:]:
        _check_same(first, run)
    dataset = _common_dataset(runs)

    states = [run.policy.state_dict() for run in runs]
    averaged = {}
    for key, value in states[0].items():
        if value.is_floating_point():
            # float64 sums, so the average does not depend on the order of the runs beyond rounding.
            total = sum(state[key].double() for state in states)
            averaged[key] = (total / len(states)).to(value.dtype)
            continue
        other = next(
            (run for run, state in zip(runs, states, strict=True) if not torch.equal(state[key], value)), None
        )
        if other is not None:
            raise OpforError(f"{other.path}: its {key} differs from {first.path}'s and cannot be averaged")
        averaged[key] = value
    first.policy.load_state_dict(averaged)

    paths = [str(run.path) for run in runs]
    metrics = {
        "made_by": "opfor average",
        "policy": first.policy_config.kind,
        "frames": first.frames,
        "sources": paths,
        "source_runs": [run.metrics.get("source_run") for run in runs],
    }
    return save_run(
        out,
        first.policy,
        first.arena,
        config={"policy": first.policy_config.to_dict(), "average": {"sources": paths}},
        metrics=metrics,
        provenance={
            "made_by": "opfor average",
            "sources": [
                {"path": p, "made_by": run.info.get("made_by")} for p, run in zip(paths, runs, strict=True)
            ],
            "dataset": dataset,
        },
        void_repeated_reload=first.void_repeated_reload,
    )


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a file, a run, or a directory holding anything but an
    interrupted average (which is written again)."""
    if out.exists() and not out.is_dir():
        raise OpforError(f"{out}: exists and is not a directory", hint="choose another --out")
    if (out / "run.json").exists():
        raise OpforError(f"{out}: already a run directory", hint="choose another --out, or remove it first")
    other = foreign_files(out) if out.is_dir() else []
    if other:
        raise OpforError(
            f"{out}: exists and holds other files ({', '.join(other[:3])})",
            hint="choose a new or empty directory for --out",
        )


def _common_dataset(runs: list[Run]) -> dict | None:
    """The recording the runs were cloned from (refine's shield and BC loss read it), or None."""
    named = [run for run in runs if (run.info.get("dataset") or {}).get("sha256")]
    if not named:
        return None
    first = named[0].info["dataset"]
    for run in named[1:]:
        if run.info["dataset"]["sha256"] != first["sha256"]:
            raise OpforError(
                f"{run.path}: cloned from another recording than {named[0].path} "
                f"({run.info['dataset'].get('path')} vs {first.get('path')})",
                hint="average runs refined from one start: one clone of one recording",
            )
    return first


def _check_same(first: Run, run: Run) -> None:
    """Refuse to average ``run`` with ``first`` unless both are the same network in the same arena."""
    where = run.path / "policy.json"
    a, b = first.policy_config.to_dict(), run.policy_config.to_dict()
    if a != b:
        diff = ", ".join(
            f"{k}: {a.get(k)} vs {b.get(k)}" for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)
        )
        raise OpforError(
            f"{where}: a different network than {first.path} ({diff})",
            hint="average runs refined from one start: the same policy kind and sizes",
        )
    arena = arena_differences(first.arena, run.arena)
    if arena:
        raise OpforError(f"{where}: a different arena than {first.path} ({'; '.join(arena[:3])})")
    if run.void_repeated_reload != first.void_repeated_reload:
        raise OpforError(
            f"{where}: void_repeated_reload is {str(run.void_repeated_reload).lower()}, "
            f"{first.path}'s is {str(first.void_repeated_reload).lower()}",
            hint="average runs refined from one clone: they carry the same behavior check",
        )
