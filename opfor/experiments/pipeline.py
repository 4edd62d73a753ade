"""One run of one method: record (cached), clone (cached), refine, and score on fixed episodes.

Everything is done by the stages' own public functions -- :func:`opfor.data.record_dataset`,
:func:`opfor.clone.clone`, :func:`opfor.refinement.refine`, :func:`opfor.retention.evaluate_retention`
-- so a sweep trial or a comparison run is exactly what a user gets from ``opfor record``,
``opfor clone``, ``opfor refine`` and ``opfor retention`` with the same settings.

Work is kept where it can be shared and resumed:

- datasets in ``CACHE/datasets/KEY`` (KEY hashes the behavior, the arena and the recording
  settings), recorded with ``resume=True``, so a second user of the same data waits for the
  first and a killed recording continues;
- clones in ``CACHE/clones/KEY`` (the dataset's key, the policy and the cloning settings,
  its seed included), so two methods that refine the same clone differently clone it once; an
  interrupted clone resumes from its last epoch;
- the refinement in the run's own directory, resumed from its last checkpoint.

A policy is scored in the experiment's own arena (the one a designer ships), whatever arena
settings it was trained with, so that returns are comparable across trials.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from opfor.experiments.config import EvalSpec, Experiment, Method
from opfor.experiments.settings import Settings


@contextlib.contextmanager
def locked(path: Path):
    """An exclusive lock on ``path`` (a file beside the directory it guards), across processes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def dataset_key(exp: Experiment, settings: Settings) -> str:
    """What a recording depends on: the behavior's text, the arena and the recording settings."""
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior

    behavior = load_behavior(exp.behavior, VOCABULARY)
    text = behavior.sha256 + settings.key("arena", "record")
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def ensure_dataset(exp: Experiment, settings: Settings, cache: Path):
    """The method's recorded dataset, recorded (or finished) first if needed."""
    from opfor.data import load_dataset, record_dataset

    r = settings.record
    out = cache / "datasets" / dataset_key(exp, settings)
    # record_dataset locks the directory itself and returns at once when it is complete.
    record_dataset(
        exp.behavior,
        out,
        arena=settings.arena,
        steps=r.steps,
        workers=r.workers,
        seed=r.seed,
        resume=True,
        progress=False,
        test_fraction=r.test_fraction,
    )
    return load_dataset(out)


def ensure_clone(exp: Experiment, settings: Settings, cache: Path):
    """The method's clone: a finished one is reused, an interrupted one resumed."""
    from opfor.clone import clone
    from opfor.policies import load_run

    dataset = ensure_dataset(exp, settings, cache)
    key = hashlib.sha256((dataset.sha256 + settings.key("policy", "clone")).encode()).hexdigest()[:12]
    out = cache / "clones" / f"{settings.policy.kind}-{key}"
    with locked(out.with_name(out.name + ".lock")):
        if (out / "run.json").exists():
            return load_run(out)
        resume = (out / "checkpoint.pt").exists()
        return clone(dataset, out, settings.policy, settings.clone, resume=resume, progress=False)


def refine_config(exp: Experiment, method: Method, settings: Settings, workdir: Path):
    """The RefineConfig a method refines with (from scratch: its policy and arena filled in)."""
    cfg = settings.refine
    if not cfg.retain.behavior:
        cfg = replace(cfg, retain=replace(cfg.retain, behavior=str(exp.behavior)))
    if method.kind == "ppo":
        import yaml

        from opfor.typedconfig import to_plain

        arena_file = workdir / "arena.yaml"
        arena_file.parent.mkdir(parents=True, exist_ok=True)
        arena_file.write_text(yaml.safe_dump({"kind": "arena", **to_plain(settings.arena)}, sort_keys=False))
        cfg = replace(cfg, from_scratch=True, policy=settings.policy, arena=str(arena_file))
    return cfg


def ensure_refined(source, out: Path, cfg):
    """Refine ``source`` into ``out``: a finished run is reused, an interrupted one resumed."""
    from opfor.policies import load_run
    from opfor.refinement import refine

    if (out / "run.json").exists():
        return load_run(out)
    resume = (out / "checkpoints" / "state.json").exists()
    return refine(source, out, None if resume else cfg, resume=resume, progress=False, lines=False)


def score(source: Any, exp: Experiment, spec: EvalSpec) -> dict[str, dict[str, Any]]:
    """``source`` (a run dir or a behavior file) on ``spec``'s episodes in the experiment's arena, per mode.

    Each mode gives the Table-2 summary of the episode returns, the returns themselves and the
    rate of every retention rule of the behavior (None for a rule that never triggered).
    """
    from opfor.retention import evaluate_retention, load_source

    out: dict[str, dict[str, Any]] = {}
    is_run = Path(source).is_dir()
    for mode in spec.modes:
        if not is_run and out:  # an authored behavior acts the same in every mode
            out[mode] = next(iter(out.values()))
            continue
        src = load_source(source, stochastic=mode == "sampled", seed=spec.seed) if is_run else source
        result = evaluate_retention(src, exp.behavior, exp.base_arena, spec.episodes, spec.seed)
        out[mode] = {
            "summary": result.summary,
            "returns": [e.episode_return for e in result.episodes],
            "retention": result.rates,
        }
    return out


def run_method(
    exp: Experiment,
    method: Method,
    settings: Settings,
    workdir: Path,
    cache: Path,
    spec: EvalSpec,
    log=None,
) -> dict[str, Any]:
    """Train ``method`` with ``settings`` (what it trains) and score it on ``spec``; a JSON-ready record."""
    from opfor.threads import use_torch_threads

    use_torch_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    # The CPU time says what a run costs on an idle core; wall time beside the load, what it took.
    record: dict[str, Any] = {"method": method.name, "kind": method.kind, "load": [os.getloadavg()[0]]}
    marks = {"t": t0, "c": c0}

    def stage(name: str) -> None:
        now, c = time.perf_counter(), time.process_time()
        seconds[name], cpu[name] = now - marks["t"], c - marks["c"]
        marks.update(t=now, c=c)
        if log is not None:
            log(f"{method.name}: {name} done in {seconds[name]:.0f} s ({cpu[name]:.0f} s of CPU)")

    source: Any = exp.behavior
    if method.kind in ("bc", "bc+ppo"):
        ensure_dataset(exp, settings, cache)
        stage("record")
        cloned = ensure_clone(exp, settings, cache)
        stage("clone")
        record["clone"] = str(cloned.path)
        record["test_accuracy"] = cloned.metrics["test_accuracy"]
        record["test_accuracy_by_label"] = {
            k: v["accuracy"] for k, v in cloned.metrics.get("test_accuracy_by_label", {}).items()
        }
        source = cloned.path
    if method.kind in ("ppo", "bc+ppo"):
        cfg = refine_config(exp, method, settings, workdir)
        refined = ensure_refined(None if method.kind == "ppo" else source, workdir / "refine", cfg)
        stage("refine")
        m = refined.metrics
        record["refine"] = str(refined.path)
        record["refine_selection"] = {
            k: m["selection"].get(k) for k in ("steps", "reason", "gate_passed") if k in m["selection"]
        }
        record["refine_steps"] = m["steps"]
        source = refined.path
    record["scores"] = score(source, exp, spec)
    stage("evaluate")
    seconds["total"] = time.perf_counter() - t0
    cpu["total"] = time.process_time() - c0
    record["load"].append(os.getloadavg()[0])
    record["seconds"], record["cpu_seconds"] = seconds, cpu
    record["episodes"] = {"episodes": spec.episodes, "seed": spec.seed, "modes": list(spec.modes)}
    return record


def write_json_atomic(path: Path, data: Any) -> None:
    """JSON through a temporary file and a rename: a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)
