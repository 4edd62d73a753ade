"""``opfor compare``: the paper's methods on one arena, N runs each, tested on held-out episodes.

Each method of a ``kind: compare`` file (:mod:`opfor.experiments.config`) is run once per
training seed (``seeds``, or 0..runs-1; the seed goes to cloning and refinement). Run ``k`` of
every method is tested on the same ``test.episodes`` episodes of seed ``test.seed + k`` -- the
episodes ``opfor run --seed test.seed+k`` plays -- in each of ``test.modes`` (argmax: the most
probable action, as ``opfor eval``; sampled: as PPO trains), with every retention rule of the
behavior checked on the same episodes. A run's *score* is its mean test return.

Resumable: each finished run writes ``OUT/runs/METHOD/seed-S/result.json`` (atomically) and is
kept and skipped by the next invocation; an interrupted run resumes its recording, clone and
refinement from their own checkpoints. A run that fails is written as ``error.json``, the
comparison goes on, and the next invocation tries it again.

At the end (and after every run) ``OUT/results.json`` and ``OUT/results.md`` hold Table 2 (mean,
median, max, σ over runs, the mean's 95% bootstrap interval, the IQM with its
stratified-bootstrap interval), Table 4 (the clones' test accuracy, mean ± σ), every rule's
retention rate per method, P(method > behavior), and ``OUT/boxplot.png`` (Figure 3).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path
from typing import Any

from opfor.errors import OpforError
from opfor.experiments.config import CompareConfig, Method, load_experiment
from opfor.experiments.pipeline import run_method, write_json_atomic
from opfor.experiments.stats import BOOTSTRAP_REPS, describe, improvement_probabilities, interval_estimates

RESULT, ERROR = "result.json", "error.json"
QUICK_REPS = 1000

# The paper's Table 2 (50 runs each) and Table 4, for the method names it uses.
PAPER_TABLE2 = {
    "MLP": (-57.26, -17.01, 78.60, 129.08),
    "MLP+BC": (-154.84, 18.18, 144.38, 1029.28),
    "MLP+BC+FS": (8.10, 14.33, 391.76, 97.18),
    "Transformer+BC": (59.55, 26.69, 697.18, 110.73),
    "FSM": (36.52, 28.55, 255.51, 39.11),
}
PAPER_TABLE4 = {"MLP+BC": (95.50, 0.41), "MLP+BC+FS": (99.28, 0.48), "Transformer+BC": (99.60, 0.25)}


def run_dir(out: Path, method: Method, seed: int) -> Path:
    """Where one run of a method lives."""
    return out / "runs" / method.slug / f"seed-{seed}"


def _stages(config: CompareConfig, method: Method, seed: int) -> dict[str, Any]:
    from opfor.typedconfig import to_plain

    s = config.settings(method, seed=seed)
    return {name: to_plain(getattr(s, name)) for name in method.stages} | {
        "kind": method.kind,
        "test": repr(config.test),
    }


def run_settings(config: CompareConfig, method: Method, seed: int) -> dict[str, Any]:
    """Everything a run depends on, as plain values (the behavior file by its sha256)."""
    behavior = hashlib.sha256(Path(config.behavior).read_bytes()).hexdigest()
    return _stages(config, method, seed) | {"behavior": behavior}


def settings_key(config: CompareConfig, method: Method, seed: int) -> str:
    """A short hash of what a run depends on, for runs kept before their settings were stored."""
    # The form of the first releases (the behavior's whole text), so their kept runs still match.
    plain = _stages(config, method, seed) | {"behavior": Path(config.behavior).read_text()}
    return hashlib.sha256(json.dumps(plain, sort_keys=True, default=str).encode()).hexdigest()[:16]


def settings_changes(kept: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[str]:
    """The settings whose value differs between a kept run and now, as ``key: kept -> now``.

    A setting the kept run does not name is one that opfor gained since; it counts as a change
    only when it is set to something else than its default (the default keeps the old behavior).
    """
    from opfor.experiments.settings import field_at

    changes = []
    for key in sorted(set(kept) | set(now)):
        dotted = f"{prefix}{key}"
        if key not in now:
            continue  # a setting opfor no longer has cannot change what the run did
        if key not in kept:
            found = field_at(dotted)
            default = dataclasses.MISSING if found is None else _default(found[1])
            if default is dataclasses.MISSING or _plain(default) != now[key]:
                changes.append(f"{dotted}: not set -> {now[key]!r}")
        elif isinstance(kept[key], dict) and isinstance(now[key], dict):
            changes += settings_changes(kept[key], now[key], f"{dotted}.")
        elif kept[key] != now[key]:
            changes.append(f"{dotted}: {kept[key]!r} -> {now[key]!r}")
    return changes


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


def _plain(value: Any) -> Any:
    from opfor.typedconfig import to_plain

    return json.loads(json.dumps(to_plain(value), default=str))


def _units(config: CompareConfig) -> list[tuple[int, int, Method]]:
    # Seed by seed, every method at each: an interrupted comparison has all methods at fewer seeds.
    return [(k, seed, m) for k, seed in enumerate(config.seeds) for m in config.methods]


def compare(
    config: CompareConfig | str | Path,
    out: str | Path,
    *,
    workers: int = 1,
    reps: int = BOOTSTRAP_REPS,
    log=None,
) -> dict[str, Any]:
    """Run every method at every seed (finished runs are skipped), write the tables; returns results.json."""
    if not isinstance(config, CompareConfig):
        config = load_experiment(config, expect="compare")
    if workers < 1:
        raise OpforError(f"--workers must be at least 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or _printer
    todo = []
    for k, seed, m in _units(config):
        d = run_dir(out, m, seed)
        key = settings_key(config, m, seed)
        if (d / RESULT).is_file():
            kept = json.loads((d / RESULT).read_text())
            if "settings" in kept:
                now = json.loads(json.dumps(run_settings(config, m, seed), default=str))
                changes = settings_changes(kept["settings"], now)
            else:
                legacy = kept.get("settings_key") == key
                changes = [] if legacy else ["(a run kept before its settings were stored)"]
            if changes:
                shown = "; ".join(changes[:3]) + (f" and {len(changes) - 3} more" if len(changes) > 3 else "")
                raise OpforError(
                    f"{d / RESULT}: this run was made with other settings than {config.path} now gives "
                    f"method '{m.name}': {shown}",
                    hint="use another --out, or delete that run's directory to redo it",
                )
            continue
        todo.append((k, seed, m, key))
    done_before = len(_units(config)) - len(todo)
    log(
        f"{len(todo)} runs to do, {done_before} kept from earlier "
        f"({len(config.methods)} methods x {len(config.seeds)} seeds)"
    )
    started = time.time()
    # Tables after every round of seeds, with a quick bootstrap; the full one at the end.
    quick = min(reps, QUICK_REPS)
    if workers == 1:
        for i, (k, seed, m, key) in enumerate(todo):
            log(f"[{i + 1}/{len(todo)}] {m.name}, seed {seed}")
            _run_unit(config, out, k, seed, m, key, log)
            if m is config.methods[-1] and i + 1 < len(todo):
                write_results(config, out, quick)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {
                pool.submit(_run_unit_in_child, str(config.path), str(out), k, seed, m.name, key): (m, seed)
                for k, seed, m, key in todo
            }
            for i, f in enumerate(as_completed(futures)):
                m, seed = futures[f]
                log(f"[{i + 1}/{len(todo)}] {m.name}, seed {seed}: {f.result()}")
                if (i + 1) % len(config.methods) == 0 and i + 1 < len(todo):
                    write_results(config, out, quick)
    log(f"runs done in {time.time() - started:.0f} s; computing the intervals ({reps} bootstrap resamples)")
    return write_results(config, out, reps)


def _run_unit_in_child(config_path: str, out: str, k: int, seed: int, method_name: str, key: str) -> str:
    config = load_experiment(config_path, expect="compare")
    method = next(m for m in config.methods if m.name == method_name)
    return _run_unit(config, Path(out), k, seed, method, key, lambda text: None)


def _run_unit(config: CompareConfig, out: Path, k: int, seed: int, method: Method, key: str, log) -> str:
    d = run_dir(out, method, seed)
    spec = replace(config.test, seed=config.test.seed + k)
    started = time.time()
    try:
        settings = config.settings(method, seed=seed)
        record = run_method(config, method, settings, d, out, spec, log=log)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        message = str(exc) if isinstance(exc, OpforError) else f"{type(exc).__name__}: {exc}"
        write_json_atomic(
            d / ERROR,
            {
                "method": method.name,
                "seed": seed,
                "error": message,
                "traceback": traceback.format_exc()[-4000:],
            },
        )
        log(f"{method.name}, seed {seed}: FAILED: {message}")
        return f"failed: {message}"
    (d / ERROR).unlink(missing_ok=True)
    record |= {"seed": seed, "run": k, "settings_key": key, "started": started, "finished": time.time()}
    record["settings"] = run_settings(config, method, seed)
    write_json_atomic(d / RESULT, record)
    means = ", ".join(f"{mode} {s['summary']['mean']:.2f}" for mode, s in record["scores"].items())
    log(f"{method.name}, seed {seed}: test {means} ({record['seconds']['total']:.0f} s)")
    return means


def _printer(text: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} {text}", file=sys.stderr, flush=True)


def collect(config: CompareConfig, out: Path) -> dict[str, dict[str, Any]]:
    """Every method's finished runs (in seed order) and failures, read from ``OUT/runs``."""
    methods: dict[str, dict[str, Any]] = {}
    for m in config.methods:
        runs, failures = [], []
        for seed in config.seeds:
            d = run_dir(out, m, seed)
            if (d / RESULT).is_file():
                runs.append(json.loads((d / RESULT).read_text()))
            elif (d / ERROR).is_file():
                failures.append(json.loads((d / ERROR).read_text()))
        methods[m.name] = {"kind": m.kind, "runs": runs, "failures": failures}
    return methods


def aggregate(config: CompareConfig, methods: dict[str, dict[str, Any]], reps: int) -> dict[str, Any]:
    """Table 2, Table 4, retention and P(> behavior) per test mode, over each method's runs."""
    behavior = next((m.name for m in config.methods if m.kind == "behavior"), None)
    table2, retention, improvement = {}, {}, {}
    for mode in config.test.modes:
        scores = {
            name: [r["scores"][mode]["summary"]["mean"] for r in v["runs"]]
            for name, v in methods.items()
            if v["runs"]
        }
        estimates = interval_estimates(scores, reps=reps) if scores else {}
        table2[mode] = {name: describe(s) | estimates[name] for name, s in scores.items()}
        if behavior in scores:
            improvement[mode] = improvement_probabilities(scores, behavior, reps=reps)
        retention[mode] = {}
        for name, v in methods.items():
            rules: dict[str, list[float]] = {}
            for r in v["runs"]:
                for rule, rate in r["scores"][mode]["retention"].items():
                    rules.setdefault(rule, [])
                    if rate is not None:
                        rules[rule].append(rate)
            retention[mode][name] = {
                rule: (
                    {"mean": describe(x)["mean"], "std": describe(x)["std"], "runs": len(x)} if x else None
                )
                for rule, x in rules.items()
            }
    table4 = {}
    for name, v in methods.items():
        acc = [r["test_accuracy"] for r in v["runs"] if r.get("test_accuracy") is not None]
        if acc:
            d = describe(acc)
            table4[name] = {"mean": d["mean"], "std": d["std"], "runs": d["runs"]}
    return {
        "behavior": behavior,
        "table2": table2,
        "table4": table4,
        "retention": retention,
        "improvement": improvement,
    }


def write_results(config: CompareConfig, out: Path, reps: int = BOOTSTRAP_REPS) -> dict[str, Any]:
    """``results.json``, ``results.md`` and ``boxplot.png`` from the runs finished so far."""
    from opfor.experiments.plots import boxplot

    methods = collect(config, out)
    finished = [r for v in methods.values() for r in v["runs"]]
    loads = [x for r in finished for x in r.get("load", [])]
    results = {
        "config": str(config.path),
        "behavior": str(config.behavior),
        "arena": config.base_arena.name,
        "seeds": config.seeds,
        "test": {
            "episodes": config.test.episodes,
            "seed": config.test.seed,
            "modes": list(config.test.modes),
        },
        "runs": {"finished": len(finished), "planned": len(config.methods) * len(config.seeds)},
        "seconds": {
            "runs": sum(r["seconds"]["total"] for r in finished),
            "cpu": sum(r.get("cpu_seconds", {}).get("total", 0.0) for r in finished),
            "load": [min(loads, default=None), max(loads, default=None)],
            "first_start": min((r["started"] for r in finished), default=None),
            "last_finish": max((r["finished"] for r in finished), default=None),
        },
        **aggregate(config, methods, reps),
        "methods": {
            name: {
                "kind": v["kind"],
                "failures": [{"seed": f["seed"], "error": f["error"]} for f in v["failures"]],
                "runs": [_run_summary(r) for r in v["runs"]],
            }
            for name, v in methods.items()
        },
    }
    boxplot(out / "boxplot.png", config, methods)
    write_json_atomic(out / "results.json", results)
    text = results_markdown(results)
    tmp = out / f"results.md.{os.getpid()}.tmp"
    tmp.write_text(text)
    os.replace(tmp, out / "results.md")
    return results


def _run_summary(r: dict[str, Any]) -> dict[str, Any]:
    keep = ("seed", "run", "test_accuracy", "clone", "refine", "refine_selection", "seconds", "cpu_seconds")
    keep += ("load", "episodes")
    return {k: r[k] for k in keep if k in r} | {
        "scores": {
            mode: {"summary": s["summary"], "retention": s["retention"]} for mode, s in r["scores"].items()
        }
    }


def _load(bounds: list[float | None]) -> str:
    lo, hi = bounds
    return "unknown" if lo is None else f"{lo:.1f}-{hi:.1f}"


def _f(v: float | None, d: int = 2) -> str:
    return "—" if v is None else f"{v:.{d}f}"


def results_markdown(res: dict[str, Any]) -> str:
    """The tables of ``results.json`` as Markdown."""
    t = res["test"]
    lines = [
        f"# Comparison: {res['config']}",
        "",
        f"Behavior `{res['behavior']}`, arena `{res['arena']}`; training seeds {res['seeds']}; "
        "run k of every "
        f"method tested on {t['episodes']} episodes of seed {t['seed']}+k. A run's score is its mean test "
        f"return; the statistics are over runs. {res['runs']['finished']} of {res['runs']['planned']} runs "
        f"finished, {res['seconds']['runs'] / 3600:.2f} h of run time ({res['seconds']['cpu'] / 3600:.2f} h "
        f"of CPU; 1-minute load average {_load(res['seconds']['load'])} on this machine while they ran).",
        "",
        "Intervals are 95% stratified-bootstrap confidence intervals over runs (rliable). IQM: the "
        "interquartile mean. P(> behavior): the probability that a run of the method scores above a run "
        "of the authored behavior; its interval above 0.5 is a claim that the method beats it.",
    ]
    for mode, table in res["table2"].items():
        lines += ["", f"## Table 2: test return over runs ({mode} actions)", ""]
        lines += [
            "| method | runs | mean | 95% CI | median | max | σ | IQM | IQM 95% CI | P(> behavior) "
            "| paper mean / median / max / σ |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        imp = res["improvement"].get(mode, {})
        for name, s in table.items():
            p = imp.get(name)
            ptext = f"{p['p']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]" if p else "—"
            paper = PAPER_TABLE2.get(name)
            ptab = " / ".join(f"{x:.2f}" for x in paper) if paper else "—"
            lines.append(
                f"| {name} | {s['runs']} | {s['mean']:.2f} | "
                f"[{s['mean_ci'][0]:.2f}, {s['mean_ci'][1]:.2f}] | "
                f"{s['median']:.2f} | {s['max']:.2f} | {s['std']:.2f} | {s['iqm']:.2f} | "
                f"[{s['iqm_ci'][0]:.2f}, {s['iqm_ci'][1]:.2f}] | {ptext} | {ptab} |"
            )
    if res["table4"]:
        lines += ["", "## Table 4: clones' accuracy on the held-out test episodes", ""]
        lines += ["| method | runs | accuracy | σ | paper |", "|---|---|---|---|---|"]
        for name, a in res["table4"].items():
            paper = PAPER_TABLE4.get(name)
            lines.append(
                f"| {name} | {a['runs']} | {100 * a['mean']:.2f}% | {100 * a['std']:.2f} | "
                + (f"{paper[0]:.2f} ± {paper[1]:.2f} |" if paper else "— |")
            )
    for mode, table in res["retention"].items():
        rules = sorted({rule for v in table.values() for rule in v})
        if not rules:
            continue
        lines += ["", f"## Retention: each rule's rate on the test episodes, mean ± σ over runs ({mode})", ""]
        lines += ["| method | " + " | ".join(f"`{r}`" for r in rules) + " |", "|---" * (len(rules) + 1) + "|"]
        for name, v in table.items():
            cells = []
            for r in rules:
                x = v.get(r)
                cells.append("—" if x is None else f"{100 * x['mean']:.1f}% ± {100 * x['std']:.1f}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Runs",
        "",
        "| method | seed | " + " | ".join(f"{m} mean" for m in t["modes"]) + " | test acc. | s | CPU s |",
    ]
    lines.append("|---" * (5 + len(t["modes"])) + "|")
    for name, v in res["methods"].items():
        for r in v["runs"]:
            cells = [_f(r["scores"][m]["summary"]["mean"]) for m in t["modes"]]
            acc = r.get("test_accuracy")
            lines.append(
                f"| {name} | {r['seed']} | "
                + " | ".join(cells)
                + f" | {_f(None if acc is None else 100 * acc)} | "
                f"{r['seconds']['total']:.0f} | {_f(r.get('cpu_seconds', {}).get('total'), 0)} |"
            )
        for f in v["failures"]:
            lines.append(f"| {name} | {f['seed']} | failed: {f['error'][:200]} |")
    lines += ["", "![Figure 3: test return per run](boxplot.png)", ""]
    return "\n".join(lines)
