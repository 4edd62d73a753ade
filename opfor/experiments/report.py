"""``opfor sweep report``: what a study found, as the paper reports its sweeps (Tables 2, 3, 5-7).

From the study alone (its storage holds every trial's parameters, objective and attributes,
and the sweep's own settings), so a report can be made on any machine that reaches the storage:

- ``correlations.md``/``.csv``: Pearson and Spearman correlation of every parameter with the
  objective, with p-values (scipy), over the complete trials -- the paper's Tables 3 and 5-7;
- ``importances.png`` (and in ``report.json``): Optuna's fANOVA parameter importances;
- ``trials.md``: the objective over the complete trials (mean, median, max, σ: the paper's
  Table 2 is exactly this, over each method's 50 sweep runs), every trial's row, the failures
  with their errors;
- ``best.yaml``: the best feasible trial's settings, a settings file that ``opfor clone
  --config`` and ``opfor refine --config`` accept (and a compare method's ``settings_file``),
  with ``best-arena.yaml`` when the space changed the arena.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import yaml

from opfor.errors import OpforError
from opfor.experiments.pipeline import write_json_atomic
from opfor.experiments.plots import importances_png, message_png
from opfor.experiments.stats import correlation, describe


def sweep_report(
    target: str | Path, out: str | Path, storage: str | None = None, study: str | None = None
) -> dict:
    """Write the report of a study into ``out``; returns what ``report.json`` holds."""
    from optuna.trial import TrialState

    from opfor.experiments.sweep import ATTRS, best_trial, load_study, summary

    st = load_study(target, storage, study)
    meta = st.user_attrs.get(ATTRS)
    if meta is None:
        raise OpforError(
            f"study '{st.study_name}' was not made by 'opfor sweep' (it has no '{ATTRS}' attribute)"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trials = st.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    space = meta["space"]
    rows = correlation_rows(done, space)
    importances = parameter_importances(st, done, out / "importances.png")
    best = best_trial(st)
    best_files = write_best(meta, best, out) if best is not None else {}
    report = {
        **summary(st),
        "method": meta["method"],
        "objective": f"mean return on {meta['validation']['episodes']} validation episodes "
        f"(seed {meta['validation']['seed']}, {meta['validation']['modes'][0]})",
        "constraints": meta["constraints"],
        "table2": describe([t.value for t in done]) if done else None,
        "correlations": rows,
        "importances": importances,
        "best_files": best_files,
    }
    (out / "correlations.md").write_text(correlations_markdown(st.study_name, meta, rows, len(done)))
    (out / "correlations.csv").write_text(_csv(rows))
    (out / "trials.md").write_text(trials_markdown(st.study_name, meta, trials, report))
    write_json_atomic(out / "report.json", report)
    return report


def correlation_rows(done: list, space: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per parameter: its range, and Pearson and Spearman with the objective (p-values)."""
    rows = []
    values = [t.value for t in done]
    for p in space:
        key = p["key"]
        xs = [t.params.get(key) for t in done]
        numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs if x is not None)
        row: dict[str, Any] = {
            "parameter": key,
            "values": _describe(p),
            "trials": sum(x is not None for x in xs),
        }
        if numeric:
            pairs = [(x, v) for x, v in zip(xs, values, strict=True) if x is not None]
            row |= correlation([x for x, _ in pairs], [v for _, v in pairs])
        else:
            row |= {
                "pearson": None,
                "pearson_p": None,
                "spearman": None,
                "spearman_p": None,
                "note": "categorical",
            }
        rows.append(row)
    return rows


def _describe(p: dict[str, Any]) -> str:
    if p["kind"] == "categorical":
        return ", ".join(str(c) for c in p["choices"])
    text = f"{p['low']:g}-{p['high']:g}"
    if p.get("step"):
        text += f" step {p['step']:g}"
    return text + (" (log)" if p.get("log") else "")


def parameter_importances(study, done: list, png: Path) -> dict[str, float] | None:
    """fANOVA importances of the parameters over the complete trials, drawn as a bar chart PNG."""
    import optuna

    if len(done) < 2 or not done[0].params:
        message_png(png, "parameter importances need at least 2 complete trials")
        return None
    try:
        importances = optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.FanovaImportanceEvaluator(seed=0)
        )
    except (ValueError, RuntimeError) as exc:
        message_png(png, f"no importances: {exc}")
        return None
    importances_png(
        png, importances, f"{study.study_name}: parameter importances (fANOVA, {len(done)} trials)"
    )
    return dict(importances)


def write_best(meta: dict[str, Any], best, out: Path) -> dict[str, str]:
    """``best.yaml`` (and ``best-arena.yaml`` if the arena changed) from the best trial's parameters."""
    from opfor.experiments.settings import build_settings, set_dotted, settings_tree
    from opfor.typedconfig import to_plain
    from opfor.yamlio import load_yaml_text

    tree: Any = meta["settings"]
    for key, value in best.params.items():
        tree = set_dotted(tree, key, value)
    arena_node = load_yaml_text(yaml.safe_dump(meta["arena"]), "the study's arena")
    settings = build_settings(tree, arena_node, f"trial {best.number}")
    from opfor.experiments.config import METHOD_KINDS

    sections = METHOD_KINDS[meta["method"]["kind"]]
    base = build_settings({}, arena_node, "the study's arena").arena
    plain = settings_tree(settings, sections, base)
    paths = meta.get("paths", {})
    if meta["method"]["kind"] == "ppo":
        # opfor refine --config reads these; a compare method (kind ppo) reads the policy section.
        plain["refine"]["from_scratch"] = True
        plain["refine"]["policy"] = to_plain(settings.policy)
        plain["refine"]["arena"] = (
            str(out / "best-arena.yaml") if "arena" in plain else (paths.get("arena") or "")
        )
    if "refine" in plain and plain["refine"]["retain"]["rules"] and not plain["refine"]["retain"]["behavior"]:
        plain["refine"]["retain"]["behavior"] = paths.get("behavior", "")
    head = (
        f"# Best trial {best.number} of study {meta['method']['name']!r}: "
        f"{best.value:.4g} mean return on validation.\n"
        "# opfor clone DATASET --config best.yaml --out RUN reads policy + clone;\n"
        "# opfor refine RUN --config best.yaml --out RUN2 reads refine.\n"
    )
    files = {"settings": str(out / "best.yaml")}
    (out / "best.yaml").write_text(head + yaml.safe_dump(plain, sort_keys=False))
    if "arena" in plain:
        arena = {"kind": "arena", **to_plain(settings.arena)}
        (out / "best-arena.yaml").write_text(
            "# The arena of the best trial: record its dataset with opfor record --arena best-arena.yaml\n"
            + yaml.safe_dump(arena, sort_keys=False)
        )
        files["arena"] = str(out / "best-arena.yaml")
    behavior = paths.get("behavior", "BEHAVIOR")
    if "record" in plain:
        arena_opt = (
            f" --arena {out / 'best-arena.yaml'}"
            if "arena" in plain
            else (f" --arena {paths['arena']}" if paths.get("arena") else "")
        )
        r = settings.record
        files["commands"] = (
            f"opfor record {behavior}{arena_opt} --steps {r.steps} --seed {r.seed} --out data/best\n"
            f"opfor clone data/best --config {out / 'best.yaml'} --out runs/best-clone\n"
            + (
                f"opfor refine runs/best-clone --config {out / 'best.yaml'} --out runs/best\n"
                if "refine" in plain
                else ""
            )
        )
    elif "refine" in plain:
        files["commands"] = f"opfor refine --config {out / 'best.yaml'} --out runs/best\n"
    return files


def _num(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{v:.{digits}f}"


def _p(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{v:.2g}" if v >= 0.001 else "<0.001"


def correlations_markdown(name: str, meta: dict[str, Any], rows: list[dict[str, Any]], n: int) -> str:
    """The paper's Table 3 layout: parameter, values, Pearson, Spearman (with p-values here)."""
    lines = [
        f"# Study {name}: correlation of each parameter with the objective",
        "",
        f"{meta['method']['name']} ({meta['method']['kind']}); objective: mean return on "
        f"{meta['validation']['episodes']} validation episodes (seed {meta['validation']['seed']}); "
        f"{n} complete trials. p: two-sided, of no correlation.",
        "",
        "| hyperparameter | values | Pearson | p | Spearman | p |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| `{r['parameter']}` | {r['values']} | {_num(r['pearson'])} | {_p(r['pearson_p'])} | "
            f"{_num(r['spearman'])} | {_p(r['spearman_p'])} |"
        )
    return "\n".join(lines) + "\n"


def trials_markdown(name: str, meta: dict[str, Any], trials: list, report: dict[str, Any]) -> str:
    """The objective over complete trials, the best trial, every trial's row and every failure."""
    from optuna.trial import TrialState

    t2 = report["table2"]
    lines = [f"# Study {name}", ""]
    lines.append(f"Objective: {report['objective']}.")
    if meta["constraints"]:
        lines.append("Constraints: " + ", ".join(f"`{r}>={t:g}`" for r, t in meta["constraints"]) + ".")
    lines += ["", "| complete trials | mean | median | max | σ |", "|---|---|---|---|---|"]
    if t2:
        lines.append(
            f"| {t2['runs']} | {t2['mean']:.2f} | {t2['median']:.2f} | {t2['max']:.2f} | {t2['std']:.2f} |"
        )
    best = report["best"]
    lines += [
        "",
        f"Best feasible trial: {best['number']} ({best['value']:.2f})" if best else "No feasible trial.",
    ]
    keys = [p["key"] for p in meta["space"]]
    rate_keys = sorted({k for t in trials for k in t.user_attrs if k.startswith("retention:")})
    lines += [
        "",
        "| trial | state | value | " + " | ".join(f"`{k}`" for k in keys + rate_keys) + " | test acc. | s |",
    ]
    lines.append("|---" * (5 + len(keys) + len(rate_keys)) + "|")
    for t in trials:
        cells = [str(t.number), t.state.name.lower(), _num(t.value) if t.value is not None else "—"]
        cells += [str(t.params.get(k, "—")) for k in keys]
        cells += [_num(t.user_attrs.get(k), 3) for k in rate_keys]
        cells += [_num(t.user_attrs.get("test_accuracy"), 4), _num(t.user_attrs.get("seconds"), 0)]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [t for t in trials if t.state == TrialState.FAIL and "error" in t.user_attrs]
    if failed:
        lines += ["", "## Failed trials", ""]
        lines += [f"- trial {t.number}: {t.user_attrs['error']}" for t in failed]
    return "\n".join(lines) + "\n"


def _csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    keys = ["parameter", "values", "trials", "pearson", "pearson_p", "spearman", "spearman_p"]
    w = csv.DictWriter(buf, keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()
