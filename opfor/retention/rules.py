"""Retention rules: what a designer writes under ``retention:`` in a behavior file, and their checking.

    retention:
      reload-on-forward:
        description: Whenever it starts moving forward, it has just reloaded.
        when: becomes(action == forward)
        expect: prev(action) == reload
        threshold: 0.95
      no-friendly-fire:
        per_episode: friendly_kills <= 0
        threshold: 1.0

A **step rule** (``when`` + ``expect``) is checked at every decision where ``when`` holds (every
decision when ``when`` is left out); its rate is the fraction of those decisions at which
``expect`` holds, pooled over all episodes. A **per-episode rule** (``per_episode``) is checked
once per episode; its rate is the fraction of episodes where it holds. A rule passes when its
rate is at least its ``threshold`` and it was checked at least ``min_triggers`` times (default
0: a rule never triggered passes, and the report says so). Expressions: :mod:`opfor.retention.lang`.

Rules parse from the raw ``retention`` node of any behavior kind: they need only the behavior's
vocabulary (percepts, actions) and its labels (state names or tree paths).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from opfor.behavior import Behavior, Vocabulary
from opfor.behavior.base import RULES_KIND
from opfor.behavior.expr import Binary, Call, ExprError, Node, Num, Unary, parse_expr
from opfor.errors import Diagnostic, Diagnostics, Location, OpforError, did_you_mean
from opfor.retention.lang import Compiler, EpisodeScope, StepScope, Value, compile_rule_expr
from opfor.retention.measures import wilson_interval
from opfor.retention.trace import EPISODE_TOTALS, Trace, step_columns
from opfor.yamlio import YMap, check_mapping, load_yaml_text, read_text

RULES_FILE_KEYS = ("kind", "description", "rules")
RULE_KEYS = ("description", "when", "expect", "per_episode", "threshold", "min_triggers")
RULE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")
MAX_VIOLATIONS = 5  # examples kept per rule for the report
CONTEXT = 3  # decisions of context either side of a violation


@dataclass(frozen=True)
class Rule:
    """One compiled retention rule."""

    name: str
    description: str
    kind: str  # "step" or "episode"
    threshold: float
    min_triggers: int
    location: Location
    when: str = "true"
    expect: str = ""
    per_episode: str = ""
    _when: Value | None = field(default=None, repr=False, compare=False)
    _test: Value | None = field(default=None, repr=False, compare=False)
    # The left side of a per_episode comparison, shown for each failing episode.
    _subject: Value | None = field(default=None, repr=False, compare=False)

    @property
    def text(self) -> str:
        """The rule as one line: ``when => expect`` or ``per episode: ...``."""
        if self.kind == "episode":
            return f"per episode: {self.per_episode}"
        return f"when {self.when}: expect {self.expect}"

    def with_threshold(self, threshold: float) -> Rule:
        """The same rule with another threshold (``--retain RULE>=X``)."""
        return replace(self, threshold=threshold)

    def triggers_and_violations(self, trace: Trace) -> tuple[np.ndarray, np.ndarray]:
        """Per decision of a step rule: where it is checked, and where the check fails."""
        assert self._test is not None and self.kind == "step"
        n = len(trace)
        trig = np.broadcast_to(self._when.fn(trace), (n,)) if self._when else np.ones(n, dtype=bool)
        ok = np.broadcast_to(self._test.fn(trace), (n,))
        return trig, trig & ~ok

    def horizon(self) -> tuple[int, int]:
        """How many decisions before and after a step rule's check it reads (``prev(x, 2)``: 2 before)."""
        spans = [_span(parse_expr(text)) for text in (self.when, self.expect)]
        return max(p for p, _ in spans), max(f for _, f in spans)

    def evaluate(self, trace: Trace) -> RuleResult:
        """Check the rule over a trace."""
        assert self._test is not None
        if self.kind == "episode":
            return self._evaluate_episodes(trace)
        trig, bad = self.triggers_and_violations(trace)
        at = trace.starts[:-1]
        per_trig = np.add.reduceat(trig.astype(np.int64), at)
        per_bad = np.add.reduceat(bad.astype(np.int64), at)
        triggers, violations = int(per_trig.sum()), int(per_bad.sum())
        examples = [_step_example(trace, int(i)) for i in _spread(np.flatnonzero(bad), trace)]
        per_episode = [
            None if t == 0 else float((t - b) / t)
            for t, b in zip(per_trig.tolist(), per_bad.tolist(), strict=True)
        ]
        return self._result(triggers - violations, triggers, "decisions", per_episode, examples)

    def _evaluate_episodes(self, trace: Trace) -> RuleResult:
        ok = np.broadcast_to(self._test.fn(trace), (trace.num_episodes,)).astype(bool)
        subject = np.broadcast_to(self._subject.fn(trace), (trace.num_episodes,)) if self._subject else None
        examples = [
            {
                "episode": int(k),
                "seed": trace.episodes[k].seed,
                "value": None if subject is None else float(subject[k]),
            }
            for k in np.flatnonzero(~ok)[:MAX_VIOLATIONS]
        ]
        n = trace.num_episodes
        return self._result(int(ok.sum()), n, "episodes", [float(x) for x in ok], examples)

    def _result(
        self, satisfied: int, triggers: int, unit: str, per_episode: list, examples: list[dict]
    ) -> RuleResult:
        rate = satisfied / triggers if triggers else None
        if triggers < self.min_triggers:
            passed = False
            reason = f"checked at {triggers} {unit}, fewer than min_triggers {self.min_triggers}"
        elif rate is None:
            passed, reason = True, f"never triggered (no {unit} where '{self.when}' holds): passes vacuously"
        else:
            # A rate computed from integers can sit a rounding error under a threshold it meets.
            passed = rate >= self.threshold - 1e-12
            reason = (
                f"{format_rate(rate, self.threshold)} of {triggers} {unit} "
                f"{'meets' if passed else 'is below'} the threshold {self.threshold:.1%}"
            )
        return RuleResult(
            name=self.name,
            kind=self.kind,
            threshold=self.threshold,
            rate=rate,
            satisfied=satisfied,
            triggers=triggers,
            unit=unit,
            passed=passed,
            reason=reason,
            interval=wilson_interval(satisfied, triggers),
            per_episode=per_episode,
            violations=examples,
        )


def _span(node: Node) -> tuple[int, int]:
    """Decisions before and after the current one that an expression reads."""
    if isinstance(node, Unary):
        return _span(node.operand)
    if isinstance(node, Binary):
        (p1, f1), (p2, f2) = _span(node.left), _span(node.right)
        return max(p1, p2), max(f1, f2)
    if not isinstance(node, Call):
        return 0, 0
    inner = [_span(arg) for arg in node.args]
    past, future = max((p for p, _ in inner), default=0), max((f for _, f in inner), default=0)
    k = node.args[0].value if node.args and isinstance(node.args[0], Num) else 0
    shift = node.args[1].value if len(node.args) == 2 and isinstance(node.args[1], Num) else 1
    if node.name == "prev":
        return past + int(shift), future
    if node.name == "next":
        return past, future + int(shift)
    if node.name in ("becomes", "changed"):
        return past + 1, future
    if node.name == "recently":
        return past + int(k), future
    if node.name in ("within", "throughout"):
        return past, future + int(k)
    return past, future


def percent(rate: float | None) -> str:
    """A rate as ``97.8%`` (``n/a`` when it was never measured)."""
    return "n/a" if rate is None else f"{rate:.1%}"


def format_rate(rate: float | None, threshold: float) -> str:
    """A rate as a percentage, with as many decimals as it takes not to print a failing rate
    as its threshold (0.9496 against 0.95 is "94.96%", not "95.0%")."""
    if rate is None:
        return "n/a"
    for digits in range(1, 5):
        text = f"{rate:.{digits}%}"
        if rate == threshold or text != f"{threshold:.{digits}%}":
            return text
    return text


def _spread(rows: np.ndarray, trace: Trace) -> list[int]:
    # The first violation of as many episodes as possible, then later ones: one bad episode
    # should not hide that others fail the same way.
    _, first = np.unique(trace.episode_index[rows], return_index=True)
    rest = np.setdiff1d(np.arange(len(rows)), first)
    return sorted(rows[np.concatenate([first, rest])[:MAX_VIOLATIONS]].tolist())


def _step_example(trace: Trace, row: int) -> dict:
    ep = int(trace.episode_index[row])
    lo, hi = max(int(trace.starts[ep]), row - CONTEXT), min(int(trace.starts[ep + 1]), row + CONTEXT + 1)
    return {
        "episode": ep,
        "seed": trace.episodes[ep].seed,
        "step": int(trace.step_index[row]),
        "actions": [trace.action_names[a] for a in trace.actions[lo:hi].tolist()],
        "at": row - lo,  # index of the violating decision within "actions"
        "shadow": trace.action_names[int(trace.shadow[row])],
        "label": trace.label_names[int(trace.labels[row])],
    }


@dataclass(frozen=True)
class RuleResult:
    """One rule checked over one source's trace."""

    name: str
    kind: str
    threshold: float
    rate: float | None  # None when never triggered
    satisfied: int
    triggers: int  # decisions (step rules) or episodes (per-episode rules) checked
    unit: str
    passed: bool
    reason: str
    interval: tuple[float, float] | None  # 95% Wilson interval of the rate
    per_episode: list[float | None]  # step rules: rate in each episode; per-episode rules: 1/0
    violations: list[dict]  # up to MAX_VIOLATIONS examples with context

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "name": self.name,
            "kind": self.kind,
            "threshold": self.threshold,
            "rate": self.rate,
            "satisfied": self.satisfied,
            "triggers": self.triggers,
            "unit": self.unit,
            "passed": self.passed,
            "reason": self.reason,
            "interval": list(self.interval) if self.interval else None,
            "per_episode": self.per_episode,
            "violations": self.violations,
        }


def retention_node(behavior: Behavior) -> tuple[Any, Location]:
    """The raw ``retention`` node of a behavior (any kind) and where it is written."""
    if hasattr(behavior, "retention_spec"):
        spec = behavior.retention_spec
    else:
        # A kind whose builder does not keep the node: read it again from the behavior's text.
        top = load_yaml_text(behavior.text, behavior.source)
        spec = top.get("retention") if isinstance(top, YMap) else None
    loc = getattr(spec, "location", None) or Location(behavior.source)
    return spec, loc


def parse_rules(
    node: Any,
    where: Location,
    behavior: Behavior | None,
    diags: Diagnostics,
    vocabulary: Vocabulary | None = None,
) -> list[Rule]:
    """Validate and compile a ``retention`` mapping for ``behavior``'s vocabulary and labels.

    With no behavior (a rules file checked on its own), ``vocabulary`` gives the percepts and
    actions, and any state name is accepted: states are checked where the rules are used.
    """
    if node is None:
        return []
    if not isinstance(node, YMap):
        diags.error(
            where,
            "'retention' must be a mapping from rule names to rules, e.g.\n"
            "  retention:\n    reload-on-forward:\n      when: becomes(action == forward)\n"
            "      expect: prev(action) == reload\n      threshold: 0.95",
        )
        return []
    vocab = behavior.vocabulary if behavior is not None else vocabulary
    assert vocab is not None, "parse_rules needs a behavior or a vocabulary"
    labels = behavior.labels if behavior is not None else None
    steps = StepScope(step_columns(tuple(vocab.percepts)), vocab.actions, labels)
    episodes = EpisodeScope(EPISODE_TOTALS, steps)
    rules = []
    for name, body in node.items():
        rule = _parse_rule(str(name), node, body, steps, episodes, diags)
        if rule is not None:
            rules.append(rule)
    return rules


def _parse_rule(
    name: str, parent: YMap, body: Any, steps: StepScope, episodes: EpisodeScope, diags: Diagnostics
) -> Rule | None:
    where = f"rule '{name}'"
    if not RULE_NAME.fullmatch(name):
        diags.error(
            parent.key_loc(name),
            f"rule name '{name}' may hold only letters, digits, '_', '-' and '.' "
            "(it is typed in --retain NAME>=X)",
        )
    if not isinstance(body, YMap):
        diags.error(
            parent.value_loc(name),
            f"{where} must be a mapping with 'expect' or 'per_episode', and 'threshold'",
        )
        return None
    for key in body:
        if key not in RULE_KEYS:
            diags.error(
                body.key_loc(key),
                f"unknown key '{key}' in {where}{did_you_mean(str(key), RULE_KEYS)}; "
                f"allowed: {', '.join(RULE_KEYS)}",
            )
    errors_before = len(diags.errors)
    at = parent.key_loc(name)
    threshold = _fraction(body, "threshold", where, at, diags)
    min_triggers = 0
    if "min_triggers" in body:
        v = body["min_triggers"]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 10**9:
            diags.error(
                body.value_loc("min_triggers"),
                f"'min_triggers' must be a whole number from 0 to 1,000,000,000, got {v!r}",
            )
        else:
            min_triggers = v
    description = body.get("description", "")
    if not isinstance(description, str):
        diags.error(body.value_loc("description"), f"'description' of {where} must be text")
    has_step = "expect" in body or "when" in body
    if "per_episode" in body and has_step:
        key = "expect" if "expect" in body else "when"
        diags.error(
            body.key_loc(key),
            f"{where} has both 'per_episode' and '{key}': a rule is either checked per decision "
            "(when/expect) or per episode (per_episode)",
        )
        return None
    if "per_episode" not in body and "expect" not in body:
        diags.error(
            at,
            f"{where} has no 'expect' (checked at each decision where 'when' holds) "
            "and no 'per_episode' (checked once per episode)",
        )
        return None
    compiled = {}
    for key, scope in (("when", steps), ("expect", steps), ("per_episode", episodes)):
        if key not in body:
            continue
        text = body[key]
        if not isinstance(text, str | bool):
            diags.error(body.value_loc(key), f"'{key}' of {where} must be a condition, got {text!r}")
            continue
        try:
            compiled[key] = compile_rule_expr(text, scope, body.text_loc(key))
        except OpforError as exc:
            diags.extend(exc.diagnostics)
    if len(diags.errors) > errors_before or threshold is None:
        return None
    common = dict(
        name=name,
        description=description,
        threshold=threshold,
        min_triggers=min_triggers,
        location=at,
    )
    if "per_episode" in body:
        text = _text(body["per_episode"])
        return Rule(
            kind="episode",
            per_episode=text,
            _test=compiled["per_episode"],
            _subject=_comparison_subject(text, episodes),
            **common,
        )
    return Rule(
        kind="step",
        when=_text(body.get("when", True)),
        expect=_text(body["expect"]),
        _when=compiled.get("when"),
        _test=compiled["expect"],
        **common,
    )


def _text(value: str | bool) -> str:
    return str(value).lower() if isinstance(value, bool) else value


def _comparison_subject(text: str, scope: EpisodeScope) -> Value | None:
    # For "friendly_kills <= 0" the report shows each failing episode's friendly_kills.
    node = parse_expr(text)
    if not isinstance(node, Binary) or node.op not in ("<", "<=", ">", ">=", "==", "!="):
        return None
    try:
        return Compiler(scope, text).number(node.left, "the report")
    except ExprError:
        return None


def _fraction(body: YMap, key: str, where: str, at: Location, diags: Diagnostics) -> float | None:
    if key not in body:
        diags.error(
            at,
            f"{where} has no '{key}': the fraction of checks that must hold for it to pass "
            f"(e.g. {key}: 0.95)",
        )
        return None
    v = body[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
        hint = f"; for {v}% write {v / 100:g}" if isinstance(v, int | float) and 1 < v <= 100 else ""
        diags.error(
            body.value_loc(key), f"'{key}' must be a fraction between 0 and 1 (e.g. 0.95), got {v!r}{hint}"
        )
        return None
    return float(v)


def read_rules_file(path: str | Path, diags: Diagnostics, text: str | None = None) -> tuple[Any, Location]:
    """The ``rules:`` node of a rules file (``kind: retention``) and where it is written.

    Problems go to ``diags``; the node is None when there are no rules to read.
    """
    path = str(path)
    try:
        text = read_text(path, "rules file") if text is None else text
        top = check_mapping(load_yaml_text(text, path), path, "rules file")
    except OpforError as exc:
        diags.extend(exc.diagnostics)
        return None, Location(path, 1, 1)
    if top.get("kind") != RULES_KIND:
        diags.error(
            top.value_loc("kind") if "kind" in top else top.location,
            f"a rules file starts with 'kind: {RULES_KIND}', got {top.get('kind')!r}",
        )
        return None, top.location
    for key in top:
        if key not in RULES_FILE_KEYS:
            diags.error(
                top.key_loc(key),
                f"unknown key '{key}' in a rules file{did_you_mean(str(key), RULES_FILE_KEYS)}; "
                f"allowed: {', '.join(RULES_FILE_KEYS)}",
            )
    if not isinstance(top.get("rules"), YMap):
        diags.error(
            top.value_loc("rules") if "rules" in top else top.location,
            "a rules file needs 'rules:', a mapping from rule names to rules (docs/retention.md)",
        )
        return None, top.location
    return top["rules"], top.value_loc("rules")


def check_rules_file(path: str | Path, vocabulary: Vocabulary) -> list[Rule]:
    """Validate a rules file on its own terms (any state name is accepted); OpforError listing
    every problem."""
    diags = Diagnostics()
    node, where = read_rules_file(path, diags)
    rules = parse_rules(node, where, None, diags, vocabulary) if node is not None else []
    diags.raise_if_errors()
    return rules


def load_rules(behavior: Behavior, files: Sequence[str | Path] = ()) -> list[Rule]:
    """The compiled retention rules of a behavior: its own ``retention:``, those of the rules files
    it includes, then those of ``files`` (``--rules FILE``); OpforError listing every problem,
    a rule name defined twice included."""
    diags = Diagnostics()
    sources = [retention_node(behavior)]
    sources += [read_rules_file(path, diags, text) for path, text in behavior.rule_files]
    sources += [read_rules_file(path, diags) for path in files]
    rules: list[Rule] = []
    first: dict[str, Location] = {}
    for node, where in sources:
        for rule in parse_rules(node, where, behavior, diags) if node is not None else []:
            if rule.name in first:
                diags.error(
                    rule.location, f"rule '{rule.name}' is defined twice (first at {first[rule.name]})"
                )
                continue
            first[rule.name] = rule.location
            rules.append(rule)
    diags.raise_if_errors()
    return rules


_RETAIN = re.compile(r"\s*(?P<name>[^\s>=<]+)\s*>=\s*(?P<value>[0-9]*\.?[0-9]+)\s*(?P<pct>%?)\s*")


def parse_retain(text: str) -> tuple[str, float]:
    """``RULE>=X`` (X a fraction, or a percentage with ``%``) as (rule name, threshold)."""
    m = _RETAIN.fullmatch(text)
    if not m:
        raise OpforError(f"'{text}': write a retention requirement as RULE>=X, e.g. reload-on-forward>=0.95")
    value = float(m["value"]) / (100 if m["pct"] else 1)
    if not 0.0 <= value <= 1.0:
        raise OpforError(f"'{text}': the threshold must be between 0 and 1 (or 0% and 100%)")
    return m["name"], value


def apply_thresholds(rules: list[Rule], thresholds: Mapping[str, float] | None) -> list[Rule]:
    """Rules with thresholds overridden by name; an unknown name is an OpforError."""
    if not thresholds:
        return rules
    names = [r.name for r in rules]
    unknown = [n for n in thresholds if n not in names]
    if unknown:
        raise OpforError(
            [
                Diagnostic(
                    None,
                    f"no retention rule '{n}'{did_you_mean(n, names)}; "
                    f"rules are: {', '.join(names) or '(none)'}",
                )
                for n in unknown
            ]
        )
    return [r.with_threshold(thresholds[r.name]) if r.name in thresholds else r for r in rules]


def evaluate_rules(rules: list[Rule], trace: Trace) -> list[RuleResult]:
    """Every rule checked over a trace."""
    return [rule.evaluate(trace) for rule in rules]
