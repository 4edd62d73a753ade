"""The retention report: one or two sources beside the authored behavior, as markdown, HTML and JSON.

:func:`build_report` rolls out the reference behavior and each source on the same seeds (the
behavior's own rollouts are the baseline every fingerprint is measured from);
:func:`write_report` writes ``report.md`` (with ``plots/*.png``), ``report.html`` (the same
content with the plots embedded, one self-contained file) and ``retention.json`` (every number
of both). The two documents are rendered from one list of blocks, so they cannot disagree.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opfor import __version__
from opfor.arena import ArenaConfig
from opfor.behavior import Behavior
from opfor.errors import OpforError
from opfor.evaluate import Agent
from opfor.retention import plots
from opfor.retention.check import (
    RetentionResult,
    Source,
    evaluate_retention,
    load_reference,
    load_source,
    resolve_arena,
)
from opfor.retention.measures import Fingerprint, fingerprint, js_divergence
from opfor.retention.rules import Rule, RuleResult, apply_thresholds, format_rate, load_rules, percent
from opfor.typedconfig import to_plain

REPORT_FORMAT = "opfor.retention"
FORMAT_VERSION = 1
PLOTS = {
    "rules": ("Retention rules", plots.rule_rates),
    "states": ("Behavior states: occupancy and shadow agreement", plots.states),
    "transitions": ("Action-transition rates", plots.transition_matrices),
    "confusion": ("What each source does when the behavior would do X", plots.confusion),
    "returns": ("Return distributions", plots.returns),
}


@dataclass
class Report:
    """The reference behavior's own rollouts, each checked source's, and their comparison."""

    reference: RetentionResult
    subjects: list[RetentionResult]
    fingerprints: list[Fingerprint]  # one per subject, against the reference's rollouts
    rules: list[Rule]
    arena: ArenaConfig
    episodes: int
    seed: int
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))

    @property
    def results(self) -> list[RetentionResult]:
        """The reference first, then the checked sources."""
        return [self.reference, *self.subjects]

    @property
    def passed(self) -> bool:
        """Every checked source meets every rule."""
        return all(s.passed for s in self.subjects)

    @property
    def warnings(self) -> list[str]:
        """Arena mismatches, and rules the reference behavior itself fails."""
        out = [w for r in self.results for w in r.warnings]
        out += [
            f"the reference behavior fails its own rule '{name}': "
            f"{self.reference.rule(name).reason} -- the rule or its threshold may be wrong"
            for name in self.reference.failures
        ]
        return out

    def label_divergence(self, subject: RetentionResult) -> float:
        """JS divergence (bits) of the behavior's state occupancy on the subject's trajectory vs its own."""
        ref = list(self.reference.label_occupancy.values())
        sub = list(subject.label_occupancy.values())
        return js_divergence(ref, sub) if sum(ref) and sum(sub) else 0.0

    def to_json(self) -> dict[str, Any]:
        """Every number of the report."""
        b = self.reference.behavior
        sources = []
        for role, res, fp in [
            ("reference", self.reference, None),
            *(("checked", s, f) for s, f in zip(self.subjects, self.fingerprints, strict=True)),
        ]:
            entry = {"role": role, **res.to_json()}
            if fp is not None:
                entry["fingerprint"] = _fingerprint_json(fp, res, self.label_divergence(res))
            sources.append(entry)
        return {
            "format": REPORT_FORMAT,
            "version": FORMAT_VERSION,
            "created": self.created,
            "opfor_version": __version__,
            "behavior": {
                "name": b.name,
                "path": b.source,
                "kind": b.kind,
                "sha256": b.sha256,
                "labels": list(b.labels),
                "actions": list(b.vocabulary.actions),
            },
            "arena": {"name": self.arena.name, "config": to_plain(self.arena)},
            "episodes": self.episodes,
            "seed": self.seed,
            "rules": [_rule_json(r) for r in self.rules],
            "passed": self.passed,
            "warnings": self.warnings,
            "sources": sources,
        }


def _rule_json(rule: Rule) -> dict[str, Any]:
    out = {
        "name": rule.name,
        "description": rule.description,
        "kind": rule.kind,
        "threshold": rule.threshold,
        "min_triggers": rule.min_triggers,
        "location": str(rule.location),
    }
    if rule.kind == "episode":
        out["per_episode"] = rule.per_episode
    else:
        out |= {"when": rule.when, "expect": rule.expect}
    return out


def _fingerprint_json(fp: Fingerprint, res: RetentionResult, label_div: float) -> dict[str, Any]:
    names = res.trace.action_names
    return {
        "transition_divergence": fp.divergence,
        "action_divergence": fp.action_divergence,
        "label_occupancy_divergence": label_div,
        "row_divergence": [None if x != x else float(x) for x in fp.row_divergence.tolist()],
        "row_weight": fp.row_weight.tolist(),
        "largest_differences": [
            {"from": names[a], "to": names[b], "reference": r, "source": s} for a, b, r, s in fp.largest
        ],
    }


def build_report(
    source: Source | Behavior | Agent | str | Path,
    behavior: Behavior | str | Path,
    against: Source | Behavior | Agent | str | Path | None = None,
    arena: ArenaConfig | str | Path | None = None,
    episodes: int = 50,
    seed: int = 0,
    thresholds: Mapping[str, float] | None = None,
    rules: list[Rule] | None = None,
) -> Report:
    """Check ``source`` (and ``against``) against ``behavior`` over ``episodes`` seeded episodes.

    ``rules`` replaces the behavior's own (e.g. ``load_rules(behavior, files)`` for ``--rules``)."""
    reference = load_reference(behavior)
    sources = [load_source(source)] + ([load_source(against)] if against is not None else [])
    if len(sources) == 2 and sources[0].name == sources[1].name:
        sources[1].name += " (against)"
    used = resolve_arena(arena, *sources)
    rules = apply_thresholds(rules if rules is not None else load_rules(reference), thresholds)

    def check(src: Source | Behavior) -> RetentionResult:
        return evaluate_retention(src, reference, used, episodes, seed, rules=rules)

    ref_result = check(load_source(reference, name=f"{reference.name} (behavior)"))
    subjects = [check(s) for s in sources]
    fps = [fingerprint(ref_result.transitions, s.transitions) for s in subjects]
    return Report(ref_result, subjects, fps, rules, used, episodes, seed)


# -- one document, two renderings ---------------------------------------------------------------
Block = tuple  # ("h1"|"h2"|"h3"|"p"|"li", text) | ("table", header, rows) | ("plot", key) | ("code", text)


def _rule_cell(rr: RuleResult) -> str:
    mark = "PASS" if rr.passed else "FAIL"
    if rr.rate is None:
        return f"{mark} never triggered"
    lo, hi = rr.interval or (rr.rate, rr.rate)
    return f"{mark} {format_rate(rr.rate, rr.threshold)} of {rr.triggers} [{lo:.1%}, {hi:.1%}]"


def report_blocks(report: Report) -> list[Block]:
    """The report's content, in order, for both renderers."""
    ref, subjects, results = report.reference, report.subjects, report.results
    names = [r.source.name for r in results]
    b = ref.behavior
    blocks: list[Block] = [
        ("h1", f"Retention report: {' and '.join(s.source.name for s in subjects)} against `{b.name}`"),
    ]
    for s in subjects:
        if s.passed:
            blocks.append(("p", f"**{s.source.name}: PASS** -- every rule meets its threshold."))
        else:
            failed = "; ".join(f"`{r.name}` {r.reason}" for r in s.rules if not r.passed)
            blocks.append(("p", f"**{s.source.name}: FAIL** -- {failed}."))
    blocks.append(
        (
            "p",
            f"Behavior `{b.name}` ({b.source}, sha256 {b.sha256[:12]}), arena `{report.arena.name}`, "
            f"{report.episodes} episodes from seed {report.seed} (episode k uses episode_seed(seed, k), "
            f"the same episodes for every source); created {report.created} by opfor {__version__}.",
        )
    )
    blocks += [("li", f"warning: {w}") for w in report.warnings]

    blocks.append(("h2", "Rules"))
    blocks.append(
        (
            "p",
            "Each cell: verdict, rate (fraction of checks where the expectation held), number of checks "
            "and its 95% Wilson interval. The behavior's own column is the baseline the rule was "
            "written for.",
        )
    )
    blocks.append(
        (
            "table",
            ["rule", "checked per", "threshold", *names],
            [
                [
                    f"`{rule.name}`",
                    "episode" if rule.kind == "episode" else "decision",
                    percent(rule.threshold),
                    *(_rule_cell(r.rule(rule.name)) for r in results),
                ]
                for rule in report.rules
            ],
        )
    )
    blocks.append(("plot", "rules"))
    for rule in report.rules:
        desc = f" -- {rule.description}" if rule.description else ""
        blocks.append(("li", f"`{rule.name}`{desc} `{rule.text}` ({rule.location})"))
    examples = [(res, rr, v) for res in subjects for rr in res.rules if not rr.passed for v in rr.violations]
    if examples:
        blocks.append(("h3", "Violations (first examples)"))
        for res, rr, v in examples:
            blocks.append(("li", f"{res.source.name} · `{rr.name}` · {_violation_text(v)}"))

    blocks.append(("h2", "Returns"))
    cols = ["mean", "median", "max", "min", "std", "kills", "friendly_kills", "wall_hits"]
    blocks.append(
        (
            "table",
            ["source", *cols],
            [[r.source.name, *(f"{r.summary[c]:.2f}" for c in cols)] for r in results],
        )
    )
    blocks.append(("plot", "returns"))

    blocks.append(("h2", "Shadow agreement"))
    blocks.append(
        (
            "p",
            "The behavior runs beside each source on the very percepts the source sees, its state "
            "evolving along the source's trajectory; agreement is how often the source's action equals "
            "the behavior's. Per state: while the behavior is in that state.",
        )
    )
    blocks.append(
        (
            "p",
            "Overall: "
            + ", ".join(f"{s.source.name} **{percent(s.agreement.overall)}**" for s in subjects)
            + ".",
        )
    )
    header = [
        "state",
        *(f"time in state: {n}" for n in names),
        *(f"agreement: {s.source.name}" for s in subjects),
    ]
    rows = []
    for i, label in enumerate(ref.trace.label_names):
        occ = [percent(r.label_occupancy[label]) for r in results]
        agree = [
            f"{percent(s.agreement.per_label[i].agreement)} of {s.agreement.per_label[i].decisions}"
            for s in subjects
        ]
        rows.append([f"`{label}`", *occ, *agree])
    blocks.append(("table", header, rows))
    blocks.append(("plot", "states"))
    blocks.append(("plot", "confusion"))

    blocks.append(("h2", "Action-transition fingerprint"))
    blocks.append(
        (
            "p",
            "Jensen-Shannon divergence from the behavior's own rollouts, in bits (0: the same habits, "
            "1: nothing in common): transitions (per row of the transition matrix, weighted by how often "
            "the row's action is taken), the mix of actions, and the time spent in each behavior state.",
        )
    )
    blocks.append(
        (
            "table",
            ["source", "transitions", "action mix", "state occupancy"],
            [
                [
                    s.source.name,
                    f"{fp.divergence:.3f}",
                    f"{fp.action_divergence:.3f}",
                    f"{report.label_divergence(s):.3f}",
                ]
                for s, fp in zip(subjects, report.fingerprints, strict=True)
            ],
        )
    )
    actions = ref.trace.action_names
    for s, fp in zip(subjects, report.fingerprints, strict=True):
        if fp.largest:
            blocks.append(("h3", f"Largest transition differences: {s.source.name}"))
            blocks.append(
                (
                    "table",
                    ["transition", f"rate: {ref.source.name}", f"rate: {s.source.name}"],
                    [[f"{actions[a]} → {actions[b]}", percent(r), percent(x)] for a, b, r, x in fp.largest],
                )
            )
    blocks.append(("plot", "transitions"))
    blocks.append(
        (
            "p",
            "How to read this report, and the rule language: docs/retention.md.",
        )
    )
    return blocks


def _violation_text(v: dict) -> str:
    if "step" not in v:
        value = "" if v.get("value") is None else f": value {v['value']:g}"
        return f"episode {v['episode']} (seed {v['seed']}){value}"
    acts = [f"**{a}**" if i == v["at"] else a for i, a in enumerate(v["actions"])]
    return (
        f"episode {v['episode']} (seed {v['seed']}) step {v['step']}: {' '.join(acts)} "
        f"(the behavior, in state `{v['label']}`, would {v['shadow']})"
    )


def render_markdown(blocks: Sequence[Block], plot_paths: Mapping[str, str]) -> str:
    """The blocks as markdown; plots as links to PNG files."""
    out: list[str] = []
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2", "h3"):
            out += ["#" * int(kind[1]) + " " + block[1], ""]
        elif kind == "p":
            out += [block[1], ""]
        elif kind == "li":
            out.append(f"- {block[1]}")
        elif kind == "table":
            _, header, rows = block
            out.append("| " + " | ".join(header) + " |")
            out.append("|" + "---|" * len(header))
            out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
            out.append("")
        elif kind == "plot":
            title = PLOTS[block[1]][0]
            out += [f"![{title}]({plot_paths[block[1]]})", ""]
    text = "\n".join(out)
    return re.sub(r"(\n- [^\n]*)\n(?!- |\n)", r"\1\n\n", text).rstrip() + "\n"


_INLINE = re.compile(r"\*\*(.+?)\*\*|`(.+?)`")


def _inline(text: str) -> str:
    parts, pos = [], 0
    for m in _INLINE.finditer(text):
        parts.append(html.escape(text[pos : m.start()]))
        parts.append(
            f"<b>{html.escape(m[1])}</b>" if m[1] is not None else f"<code>{html.escape(m[2])}</code>"
        )
        pos = m.end()
    parts.append(html.escape(text[pos:]))
    return (
        "".join(parts)
        .replace("PASS", '<span class="pass">PASS</span>')
        .replace("FAIL", '<span class="fail">FAIL</span>')
    )


_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
th { background: #f3f3f3; }
code { background: #f5f5f5; padding: 0 0.2em; }
.pass { color: #2a7d2a; font-weight: bold; } .fail { color: #c62828; font-weight: bold; }
img { max-width: 100%; display: block; margin: 0.5em 0 1.5em; }
"""


def render_html(blocks: Sequence[Block], pngs: Mapping[str, bytes]) -> str:
    """The blocks as one self-contained HTML page with the plots embedded as base64 PNG."""
    title = next((b[1] for b in blocks if b[0] == "h1"), "Retention report")
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title.replace('`', ''))}</title>",
        f"<style>{_CSS}</style></head><body>",
    ]
    in_list = False
    for block in blocks:
        kind = block[0]
        if kind != "li" and in_list:
            out.append("</ul>")
            in_list = False
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{_inline(block[1])}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline(block[1])}</p>")
        elif kind == "li":
            if not in_list:
                out.append("<ul>")
                in_list = True
            out.append(f"<li>{_inline(block[1])}</li>")
        elif kind == "table":
            _, header, rows = block
            out.append("<table><tr>" + "".join(f"<th>{_inline(h)}</th>" for h in header) + "</tr>")
            out += ["<tr>" + "".join(f"<td>{_inline(str(c))}</td>" for c in row) + "</tr>" for row in rows]
            out.append("</table>")
        elif kind == "plot":
            alt = html.escape(PLOTS[block[1]][0])
            data = base64.b64encode(pngs[block[1]]).decode("ascii")
            out.append(f'<img alt="{alt}" src="data:image/png;base64,{data}">')
    if in_list:
        out.append("</ul>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_report(report: Report, out: str | Path) -> dict[str, Path]:
    """Write report.md, plots/*.png, report.html and retention.json into ``out``; their paths.

    Every file is written through a temporary file and a rename; retention.json comes last, so a
    directory with a retention.json newer than its reports holds one complete report.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OpforError(f"{out}: --out must be a directory, and this is a file")
    out.mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(exist_ok=True)
    results = report.results
    pngs = {key: draw(results) for key, (_title, draw) in PLOTS.items()}
    blocks = report_blocks(report)
    paths = {}
    plot_paths = {}
    for key, png in pngs.items():
        path = out / "plots" / f"{key}.png"
        _write_atomic(path, png)
        plot_paths[key] = f"plots/{key}.png"
    paths["report.md"] = out / "report.md"
    _write_atomic(paths["report.md"], render_markdown(blocks, plot_paths).encode())
    paths["report.html"] = out / "report.html"
    _write_atomic(paths["report.html"], render_html(blocks, pngs).encode())
    paths["retention.json"] = out / "retention.json"
    _write_atomic(
        paths["retention.json"], (json.dumps(report.to_json(), indent=2, allow_nan=False) + "\n").encode()
    )
    return paths
