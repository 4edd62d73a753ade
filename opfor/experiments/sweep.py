"""``opfor sweep``: Bayesian optimisation (Optuna's TPE) of one method's settings, as the paper tuned its own.

A trial is one run of the method (:func:`opfor.experiments.pipeline.run_method`): a clone where
the method clones, a refinement where it refines, and a score on the *validation* episodes
(``validation:``, seed 2000 by default: neither refinement's selection seeds, 1000, nor the
test seeds of ``opfor run``/``opfor compare``, 0...). Its objective is the mean return there;
every retention rate, the clone's test accuracy and the wall times are trial attributes, and
``objective: [RULE>=X]`` (or ``--objective``) turns retention into constraints that Optuna's
constrained TPE respects (a trial is feasible when every rule meets its threshold).

The study lives in an Optuna storage: a SQLite file ``OUT/study.db`` by default, or any
``--storage`` URL (``postgresql://...``: workers on many machines share one study, Optuna's
standard way to scale out). So:

- a trial that raises is stored as FAIL with its error (user attribute ``error``) and the
  sweep goes on; it counts towards ``--trials`` (a broken region of the space is a result);
- Ctrl-C or SIGTERM stores the running trial as FAIL (``interrupted``) and queues its parameters
  again; a worker killed outright leaves its trial RUNNING until its heartbeat is
  :data:`GRACE_S` seconds old, when any worker fails it and queues its parameters again;
- running the same command again continues the study up to ``--trials`` counted trials
  (complete, or failed by their own error), never rerunning a finished one;
- ``--workers N`` starts N worker processes on this machine; more machines join by running the
  same command with the same ``--storage`` and ``--study``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

from opfor.errors import OpforError
from opfor.experiments.config import SweepConfig, load_experiment
from opfor.experiments.pipeline import run_method, write_json_atomic
from opfor.experiments.space import Param

HEARTBEAT_S = 10
GRACE_S = 60
SWEEP_JSON = "sweep.json"
ATTRS = "opfor"  # study user attribute holding what made the study


class _Surplus(Exception):
    """Raised in a trial asked for after other workers already filled the budget."""


def storage_url(out: Path, storage: str | None) -> str:
    """The storage URL: the one given, or the SQLite file in the output dir."""
    return storage or f"sqlite:///{(out / 'study.db').resolve()}"


def open_storage(url: str):
    """An Optuna RDB storage with heartbeats, and stale trials' parameters queued again."""
    import optuna
    from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

    kwargs: dict[str, Any] = {}
    if url.startswith(("postgresql://", "postgres://")):
        # SQLAlchemy's default PostgreSQL driver is psycopg2; opfor ships psycopg (3).
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    if url.startswith("sqlite"):
        # Several local workers share the file; wait for a lock instead of failing at once.
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 60}}
    for attempt in range(5):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                return RDBStorage(
                    url,
                    heartbeat_interval=HEARTBEAT_S,
                    grace_period=GRACE_S,
                    heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=1),
                    **kwargs,
                )
        except ImportError as exc:
            raise OpforError(
                f"storage {_redact(url)}: {exc}", hint="a postgresql:// URL needs psycopg"
            ) from None
        except Exception as exc:  # SQLAlchemy's errors
            # Workers starting at once on an empty database race to create Optuna's tables: the
            # loser sees a duplicate (a unique violation, or PostgreSQL's duplicate_table, 42P07),
            # and finds the tables made when it tries again.
            duplicate = getattr(getattr(exc, "orig", None), "sqlstate", None) == "42P07"
            if (type(exc).__name__ == "IntegrityError" or duplicate) and attempt < 4:
                time.sleep(0.5 + attempt)
                continue
            raise OpforError(
                f"cannot open the study storage {_redact(url)}: {type(exc).__name__}: "
                f"{str(exc).splitlines()[0]}",
                hint="check the URL, that the server runs and that the database exists",
            ) from None
    raise AssertionError("unreachable")


def _redact(url: str) -> str:
    """The URL without its password, for messages."""
    if "@" in url and "://" in url:
        scheme, rest = url.split("://", 1)
        creds, host = rest.rsplit("@", 1)
        return f"{scheme}://{creds.split(':')[0]}:***@{host}"
    return url


def identity(config: SweepConfig) -> dict[str, Any]:
    """What makes trials of one study comparable (stored with the study, checked when it is continued)."""
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior
    from opfor.experiments.settings import _plain
    from opfor.typedconfig import to_plain

    behavior = load_behavior(config.behavior, VOCABULARY)
    return {
        "method": {"name": config.method.name, "kind": config.method.kind},
        "settings": _plain(config.method.tree),
        "space": [asdict(p) | {"choices": list(p.choices)} for p in config.space],
        "validation": asdict(config.validation) | {"modes": list(config.validation.modes)},
        "constraints": [[r, t] for r, t in config.constraints],
        "behavior": behavior.sha256,
        "arena": to_plain(config.base_arena),
        # Where the files were when the study began (for the report's commands; not compared).
        "paths": {"behavior": str(config.behavior), "arena": str(config.arena_path or "") or None},
    }


def open_study(config: SweepConfig, url: str, name: str, sampler_seed: int | None = None):
    """Create the study, or load it and check it was made by the same sweep; queue ``start_from``."""
    import optuna

    storage = open_storage(url)
    sampler = optuna.samplers.TPESampler(
        seed=sampler_seed,
        n_startup_trials=config.startup_trials,
        multivariate=True,
        # Workers running at once would otherwise sample the same point.
        constant_liar=True,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study = optuna.create_study(
            storage=storage, sampler=sampler, study_name=name, direction="maximize", load_if_exists=True
        )
    mine = identity(config)
    stored = study.user_attrs.get(ATTRS)
    if stored is None:
        study.set_user_attr(ATTRS, mine)
    changed = []
    if stored is not None:
        changed = [k for k in mine if k != "paths" and stored.get(k) != mine[k]]
    if stored is not None and changed:
        raise OpforError(
            f"study '{name}' in {_redact(url)} was made by another sweep "
            f"(it differs in: {', '.join(changed)})",
            hint="continue it with the same config, or give a new --study name",
        )
    for point in config.start_from:
        study.enqueue_trial(point, skip_if_exists=True)
    return study


def _counted(trial) -> bool:
    """A trial that uses up the budget: finished, or failed by its own error."""
    from optuna.trial import TrialState

    return trial.state == TrialState.COMPLETE or (
        trial.state == TrialState.FAIL and "error" in trial.user_attrs
    )


def _tally(study, before: int | None = None, skip: int | None = None) -> tuple[int, list[int]]:
    """Counted trials and the numbers of running ones (only those numbered below ``before``)."""
    from optuna.trial import TrialState

    counted, running = 0, []
    for t in study.get_trials(deepcopy=False):
        if before is not None and t.number >= before:
            continue
        if t.number == skip:
            continue
        if _counted(t):
            counted += 1
        elif t.state == TrialState.RUNNING:
            running.append(t.number)
    return counted, running


def _suggest(trial, p: Param) -> Any:
    if p.kind == "categorical":
        return trial.suggest_categorical(p.key, list(p.choices))
    if p.kind == "int":
        return trial.suggest_int(p.key, int(p.low), int(p.high), step=int(p.step or 1), log=p.log)
    return trial.suggest_float(p.key, float(p.low), float(p.high), step=p.step, log=p.log)


class Worker:
    """One process's share of a sweep: ask for a trial, run it, tell the study, until the budget is used."""

    def __init__(self, config: SweepConfig, out: Path, study, trials: int, log):
        self.config, self.out, self.study, self.trials, self.log = config, out, study, trials, log
        self.ran: list[int] = []
        self.name = f"{socket.gethostname()}:{os.getpid()}"

    def run(self) -> list[int]:
        """Run trials until ``trials`` are counted; the numbers of the trials this worker ran."""
        import optuna

        waiting_since = None
        while True:
            counted, running = _tally(self.study)
            if counted >= self.trials:
                break
            if counted + len(running) >= self.trials:
                # Only running trials stand between us and the budget: wait for them, failing
                # any whose worker died (its parameters are queued again and we take them).
                if waiting_since is None:
                    waiting_since = time.monotonic()
                    self.log(
                        f"waiting for trial(s) {', '.join(map(str, running))} of other workers (a killed "
                        f"worker's trial is given back {GRACE_S} s after its last heartbeat)"
                    )
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                    optuna.storages.fail_stale_trials(self.study)
                time.sleep(min(5.0, HEARTBEAT_S))
                continue
            waiting_since = None
            outcome: dict[str, Any] = {}
            self.study.optimize(
                functools.partial(self.objective, outcome=outcome),
                n_trials=1,
                catch=(Exception,),
                gc_after_trial=True,
            )
            if outcome.get("surplus"):
                break
        return self.ran

    def objective(self, trial, outcome: dict[str, Any]) -> float:
        """One trial: suggest, run the method, score, set attributes and constraints."""
        params = {p.key: _suggest(trial, p) for p in self.config.space}
        trial.set_user_attr("worker", self.name)
        counted, running = _tally(self.study, before=trial.number, skip=trial.number)
        if counted + len(running) >= self.trials:
            outcome["surplus"] = True
            trial.set_user_attr("surplus", True)
            raise _Surplus(f"the budget of {self.trials} trials was filled by other workers")
        workdir = self.out / "trials" / f"{trial.number:05d}"
        trial.set_user_attr("dir", str(workdir))
        self.ran.append(trial.number)
        self.log(f"trial {trial.number}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in params.items()))
        t0 = time.perf_counter()
        try:
            settings = self.config.settings(self.config.method, params)
            record = run_method(
                self.config, self.config.method, settings, workdir, self.out, self.config.validation
            )
        except KeyboardInterrupt:
            trial.set_user_attr("interrupted", True)
            # Queue the same point again: the interrupted trial is lost, its parameters are not.
            self.study.enqueue_trial(params, user_attrs={"retry_of": trial.number})
            self.log(f"trial {trial.number}: interrupted; its parameters are queued for the next run")
            raise
        except Exception as exc:
            message = str(exc) if isinstance(exc, OpforError) else f"{type(exc).__name__}: {exc}"
            trial.set_user_attr("error", message)
            if not isinstance(exc, OpforError):
                trial.set_user_attr("traceback", traceback.format_exc()[-4000:])
            trial.set_user_attr("seconds", time.perf_counter() - t0)
            write_json_atomic(
                workdir / "trial.json", {"number": trial.number, "params": params, "error": message}
            )
            self.log(f"trial {trial.number}: FAILED after {time.perf_counter() - t0:.0f} s: {message}")
            raise
        mode = self.config.validation.modes[0]
        scored = record["scores"][mode]
        value = float(scored["summary"]["mean"])
        for key in ("median", "max", "std"):
            trial.set_user_attr(f"validation_{key}", float(scored["summary"][key]))
        for rule, rate in scored["retention"].items():
            trial.set_user_attr(f"retention:{rule}", rate)
        if "test_accuracy" in record:
            trial.set_user_attr("test_accuracy", record["test_accuracy"])
        for stage, s in record["seconds"].items():
            trial.set_user_attr("seconds" if stage == "total" else f"seconds_{stage}", s)
        trial.set_user_attr("cpu_seconds", record["cpu_seconds"]["total"])
        feasible = True
        for rule, threshold in self.config.constraints:
            rate = scored["retention"].get(rule)
            # A rule that never triggered is not met (as in refinement's gate).
            violation = 1.0 if rate is None else threshold - rate
            trial.set_constraint(rule, violation)
            feasible &= violation <= 0
        write_json_atomic(
            workdir / "trial.json", {"number": trial.number, "params": params, "value": value, **record}
        )
        rates = ", ".join(f"{r} {_fmt(v)}" for r, v in scored["retention"].items())
        self.log(
            f"trial {trial.number}: {value:.2f} mean return on validation ({rates}"
            f"{'' if feasible else '; infeasible'}) in {record['seconds']['total']:.0f} s"
        )
        return value


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "n/a" if v is None else str(v)


def sweep(
    config: SweepConfig | str | Path,
    out: str | Path | None = None,
    *,
    trials: int | None = None,
    storage: str | None = None,
    study_name: str | None = None,
    workers: int = 1,
    objective: list[str] | None = None,
    worker_index: int = 0,
    log=None,
) -> dict[str, Any]:
    """Run (or continue) a sweep until ``trials`` trials are counted; a summary of the study."""
    import optuna

    from opfor.retention import parse_retain
    from opfor.threads import use_torch_threads

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    use_torch_threads()
    if not isinstance(config, SweepConfig):
        config = load_experiment(config, expect="sweep")
    if objective:
        config.constraints = [parse_retain(text) for text in objective]
    _check_constraints(config)
    name = study_name or config.name
    out = Path(out) if out is not None else Path("sweeps") / name
    out.mkdir(parents=True, exist_ok=True)
    budget = trials or config.trials
    if budget < 1:
        raise OpforError(f"--trials must be at least 1, got {budget}")
    if workers < 1:
        raise OpforError(f"--workers must be at least 1, got {workers}")
    url = storage_url(out, storage)
    log = log or _printer(worker_index)
    study = open_study(config, url, name, sampler_seed=_worker_seed(config, url, name, worker_index))
    write_json_atomic(
        out / SWEEP_JSON,
        {"study": name, "storage": _redact(url), "config": str(config.path), "trials": budget},
    )
    children = _start_workers(config, out, url, name, budget, workers, objective)
    ran: list[int] = []
    try:
        with _sigterm_as_interrupt():
            ran = Worker(config, out, study, budget, log).run()
    finally:
        for child in children:
            with contextlib.suppress(Exception):
                child.wait()
    return summary(study) | {"ran": ran, "out": str(out), "storage": _redact(url)}


def _check_constraints(config: SweepConfig) -> None:
    if not config.constraints:
        return
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior
    from opfor.retention import apply_thresholds, load_rules

    apply_thresholds(load_rules(load_behavior(config.behavior, VOCABULARY)), dict(config.constraints))


def _worker_seed(config: SweepConfig, url: str, name: str, index: int) -> int:
    # One worker alone is reproducible from the sampler seed; workers beside it (here or on other
    # machines) must not draw the same random start-up points, so host and index go in too.
    if index == 0 and url.startswith("sqlite"):
        return config.sampler_seed
    text = f"{config.sampler_seed}:{socket.gethostname()}:{os.getpid()}:{index}:{name}"
    return int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)


def _start_workers(config, out, url, name, budget, workers, objective) -> list[subprocess.Popen]:
    children = []
    for i in range(1, workers):
        cmd = [sys.executable, "-m", "opfor.cli", "sweep", str(config.path), "--out", str(out)]
        cmd += ["--storage", url, "--study", name, "--trials", str(budget), "--worker-index", str(i)]
        for text in objective or []:
            cmd += ["--objective", text]
        children.append(subprocess.Popen(cmd))
    return children


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (a plain ``kill``) ends the running trial as Ctrl-C does: stored as interrupted."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _printer(index: int):
    prefix = f"[worker {index}] " if index else ""

    def log(text: str) -> None:
        print(f"{time.strftime('%H:%M:%S')} {prefix}{text}", file=sys.stderr, flush=True)

    return log


def summary(study) -> dict[str, Any]:
    """Counts by state and the best feasible trial."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    states = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    best = best_trial(study)
    return {
        "study": study.study_name,
        "trials": len(trials),
        "states": states,
        "counted": sum(_counted(t) for t in trials),
        "failed": [t.number for t in trials if t.state == TrialState.FAIL and "error" in t.user_attrs],
        "best": None if best is None else {"number": best.number, "value": best.value, "params": best.params},
    }


def best_trial(study):
    """The best complete trial that meets every constraint (None when there is none)."""
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    feasible = [t for t in done if all(v <= 0 for v in t.constraints.values())]
    return max(feasible, key=lambda t: t.value) if feasible else None


def load_study(target: str | Path, storage: str | None = None, name: str | None = None):
    """A sweep's study from its output dir (its ``sweep.json``/``study.db``) or a name in ``storage``."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    path = Path(target)
    if path.is_dir():
        meta_path = path / SWEEP_JSON
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        name = name or meta.get("study")
        if storage is None:
            if not (path / "study.db").is_file():
                raise OpforError(
                    f"{path}: no study.db here; the study is in another storage",
                    hint=f"give it with --storage (sweep.json says {meta.get('storage', 'nothing')})",
                )
            storage = storage_url(path, None)
    else:
        name = name or str(target)
        if storage is None:
            raise OpforError(
                f"{target}: not a sweep's output dir",
                hint="give the sweep's --out dir, or the study name with --storage URL",
            )
    st = open_storage(storage)
    names = [s.study_name for s in optuna.get_all_study_summaries(st)]
    if name is None:
        if len(names) != 1:
            raise OpforError(
                f"{_redact(storage)} holds {len(names)} studies; name one with --study: {', '.join(names)}"
            )
        name = names[0]
    if name not in names:
        raise OpforError(
            f"no study '{name}' in {_redact(storage)}"
            + (f"; it holds: {', '.join(names)}" if names else " (it is empty)")
        )
    return optuna.load_study(study_name=name, storage=st)
