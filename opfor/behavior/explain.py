"""Why a behavior did what it did: per decision, the conditions it checked and what they read.

An :class:`Explainer` drives a fresh copy of a behavior whose conditions record themselves as
they are evaluated (the behavior being explained is never touched, and rollouts without an
explainer pay nothing). After each ``act`` its :attr:`Explainer.last` is a :class:`Decision`:

- a **state machine**'s decision names the transition that fired (its condition, its line, the
  state it went to) or says the machine stayed, with every transition checked on the way;
- a **behavior tree**'s decision names the path of the leaf that acted (or ``(default)``), with
  every condition node and ``until:`` ticked in order and whether it held;

and both give the values of the percepts (and ``time_in_state``, blackboard names, ``tick``)
that the checked conditions read. :class:`Tally` sums decisions into the summary that
``opfor run --explain`` prints: per label its share of decisions and mean visit length, and how
often each transition fired (a tree's: each switch from one path to another).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from opfor.behavior.base import Behavior
from opfor.behavior.expr import ExprError, names_in, parse_expr
from opfor.errors import Diagnostic, Diagnostics, Location
from opfor.yamlio import load_yaml_text


@dataclass(frozen=True)
class Check:
    """One condition as written, and where: a transition's ``when``, a condition node, an ``until:``."""

    text: str
    location: Location | None
    what: str  # "-> back_off", "from_any -> engage", "condition", "until of root/patrol/advance"
    names: tuple[str, ...]  # the names it reads, in the order written


@dataclass
class Decision:
    """One decision explained."""

    kind: str  # the behavior's kind
    step: int
    before: str  # the label before the decision
    label: str  # the label after it
    action: int
    fired: Check | None  # the transition taken (state machines)
    checks: list[tuple[Check, bool]]  # every condition evaluated, in order, and whether it held
    values: dict[str, float]  # what those conditions read, before the decision

    def why(self, actions: tuple[str, ...]) -> str:
        """The decision in one line: what it did, and the conditions that made it so."""
        act = actions[self.action]
        if self.fired is not None:
            return f"{self.before} -> {self.label}: {act}, because {self.quote(self.fired)} held"
        held = [c for c, h in self.checks if h]
        failed = [c for c, h in self.checks if not h]
        if self.kind == "state_machine":
            none = f"; no transition held: {self.quote_all(failed)}" if failed else ""
            return f"stayed in {self.label}: {act}{none}"
        parts = [f"held: {self.quote_all(held)}"] if held else []
        parts += [f"did not hold: {self.quote_all(failed)}"] if failed else []
        return f"{self.label}: {act}" + (f" ({'; '.join(parts)})" if parts else "")

    def quote(self, check: Check) -> str:
        """A condition, its line and the values it read: ``'ammo < 3' (line 9; ammo=2)``."""
        where = [f"line {check.location.line}"] if check.location is not None and check.location.line else []
        where += [f"{n}={_number(self.values[n])}" for n in check.names if n in self.values]
        return f"'{check.text}'" + (f" ({'; '.join(where)})" if where else "")

    def quote_all(self, checks: list[Check], most: int = 4) -> str:
        """Several conditions, the first ``most`` of them in full."""
        shown = ", ".join(self.quote(c) for c in checks[:most])
        return shown + (f" and {len(checks) - most} more" if len(checks) > most else "")

    def to_json(self, actions: tuple[str, ...]) -> dict[str, Any]:
        """A JSON-ready dict (``opfor run --trace --json``)."""
        return {
            "step": self.step,
            "before": self.before,
            "label": self.label,
            "action": actions[self.action],
            "fired": _check_json(self.fired) if self.fired else None,
            "checks": [{**_check_json(c), "held": held} for c, held in self.checks],
            "values": self.values,
            "why": self.why(actions),
        }


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.3g}"


def _check_json(check: Check) -> dict[str, Any]:
    loc = check.location
    return {"when": check.text, "what": check.what, "line": loc.line if loc else None}


def _names(text: str) -> tuple[str, ...]:
    try:
        return tuple(dict.fromkeys(sorted(names_in(parse_expr(text)), key=text.find)))
    except ExprError:
        return ()


def fresh_copy(behavior: Behavior) -> Behavior:
    """A new instance of ``behavior`` compiled from the text it was loaded from (state is never shared)."""
    from opfor.behavior import BUILDERS

    diags = Diagnostics()
    copy = BUILDERS[behavior.kind](
        load_yaml_text(behavior.text, behavior.source),
        behavior.source,
        behavior.text,
        behavior.vocabulary,
        diags,
    )
    diags.raise_if_errors()
    assert copy is not None
    return copy


class Explainer:
    """Acts as ``behavior`` does, and keeps the explanation of the last decision in :attr:`last`.

    Every decision is also counted in :attr:`tally`, and the first ``keep`` are kept whole in
    :attr:`kept` as ``(episode, decision)``.
    """

    def __init__(self, behavior: Behavior, keep: int = 0):
        self.behavior = fresh_copy(behavior)
        self.vocabulary = behavior.vocabulary
        self.labels = self.behavior.labels
        self.tally = Tally(self.labels)
        self.keep = keep
        self.kept: list[tuple[int, Decision]] = []
        self.episode = -1
        self._log: list[tuple[Check, bool]] = []
        self._fired: Check | None = None
        self._step = 0
        self.last: Decision | None = None
        if self.behavior.kind == "state_machine":
            self._instrument_machine()
        else:
            self._instrument_tree()

    # -- instrumenting a copy -------------------------------------------------------------------------
    def _record(self, check: Check, test: Any, fires: bool = False) -> Any:
        log = self._log

        def recorded(ctx: list) -> Any:
            held = test(ctx)
            log.append((check, bool(held)))
            if held and fires:
                self._fired = check
            return held

        return recorded

    def _instrument_machine(self) -> None:
        m = self.behavior
        names = m.labels
        edges = []
        for i, state in enumerate(m.states):
            checks = [(t, f"from_any -> {names[t.target]}") for t in m.from_any if t.target != i] + [
                (t, f"-> {names[t.target]}") for t in state.transitions
            ]
            row = []
            for (when, target, action), (t, what) in zip(m._edges[i], checks, strict=True):
                check = Check(t.when_text, t.location, what, _names(t.when_text))
                row.append((self._record(check, when, fires=True), target, action))
            edges.append(tuple(row))
        m._edges = edges

    def _instrument_tree(self) -> None:
        from opfor.behavior.tree import nodes as n

        tree = self.behavior
        for node in tree.nodes():
            if isinstance(node, n.Condition):
                what = "condition"
                node.test = self._record(Check(node.text, node.location, what, _names(node.text)), node.test)
            elif isinstance(node, n.Action) and node.until is not None:
                check = Check(
                    node.until_text, node.location, f"until of {node.path}", _names(node.until_text)
                )
                node.until = self._record(check, node.until)
        tree.set_fast_path(True)  # the guards take the recording tests too

    # -- acting ---------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start an episode."""
        self.behavior.reset()
        self._step = 0
        self.episode += 1
        self.tally.start_episode()

    def act(self, percepts: list[float]) -> int:
        """One decision of the behavior, explained in :attr:`last`."""
        b = self.behavior
        values = dict(zip(self.vocabulary.percepts, percepts, strict=True))
        if b.kind == "state_machine":
            values["time_in_state"] = b.time_in_state
        else:
            values.update(b.blackboard())
            values["tick"] = b.tick_count
        before = b.label
        self._log.clear()
        self._fired = None
        action = b.act(percepts)
        # A tick may evaluate a condition twice (a guard, then the full tick): keep its last result.
        checks = list({check: held for check, held in self._log}.items())
        self.last = Decision(b.kind, self._step, before, b.label, action, self._fired, checks, values)
        self._step += 1
        self.tally.add(self.last)
        if len(self.kept) < self.keep:
            self.kept.append((self.episode, self.last))
        return action

    @property
    def label_index(self) -> int:
        """Where the behavior is now."""
        return self.behavior.label_index


@dataclass
class Tally:
    """Decisions summed over a run: the numbers of ``opfor run --explain``."""

    labels: tuple[str, ...]
    decisions: Counter = field(default_factory=Counter)  # label -> decisions
    visits: Counter = field(default_factory=Counter)  # label -> times entered
    fired: Counter = field(default_factory=Counter)  # (from, to, check or None) -> times
    held: Counter = field(default_factory=Counter)  # check -> times it held
    checked: Counter = field(default_factory=Counter)  # check -> times it was evaluated
    _last: str | None = None

    def start_episode(self) -> None:
        """The next decision begins a visit."""
        self._last = None

    def add(self, d: Decision) -> None:
        """Count one decision."""
        self.decisions[d.label] += 1
        if d.fired is not None:  # a machine's transition (one back into its own state re-enters it)
            self.fired[(d.before, d.label, d.fired)] += 1
        elif d.label != self._last and self._last is not None:  # a tree's switch of path
            self.fired[(self._last, d.label, None)] += 1
        if d.label != self._last or d.fired is not None:
            self.visits[d.label] += 1
        self._last = d.label
        for check, held in d.checks:
            self.checked[check] += 1
            self.held[check] += held

    @property
    def total(self) -> int:
        """Decisions counted."""
        return sum(self.decisions.values())

    def to_json(self) -> dict[str, Any]:
        """Per label: decisions, share, visits, mean visit length; transitions with their counts."""
        total = self.total or 1
        return {
            "decisions": self.total,
            "labels": [
                {
                    "label": label,
                    "decisions": self.decisions[label],
                    "share": self.decisions[label] / total,
                    "visits": self.visits[label],
                    "mean_visit": self.decisions[label] / self.visits[label] if self.visits[label] else None,
                }
                for label in self.labels
            ],
            "transitions": [
                {
                    "from": a,
                    "to": b,
                    "when": check.text if check else None,
                    "line": check.location.line if check and check.location else None,
                    "count": count,
                }
                for (a, b, check), count in self.fired.most_common()
            ],
            "conditions": [
                {
                    "when": check.text,
                    "what": check.what,
                    "line": check.location.line if check.location else None,
                    "checked": self.checked[check],
                    "held": self.held[check],
                }
                for check in self.checked
            ],
        }


STUCK_SHARE = 0.95
"""A run that spends this share of its decisions on one label gets a warning: the behavior is stuck."""


def stuck_warning(
    behavior: Behavior, counts: Mapping[str, int], share: float = STUCK_SHARE
) -> Diagnostic | None:
    """A warning when one label (``(default)``, or one state) took nearly all of a run's decisions.

    ``counts`` maps labels to decisions. A behavior with one label cannot be stuck on it.
    """
    total = sum(counts.values())
    if not total or len(behavior.labels) < 2:
        return None
    label, n = max(counts.items(), key=lambda kv: kv[1])
    if n / total < share:
        return None
    index = behavior.labels.index(label)
    how = f"{n / total:.1%} of its {total:,} decisions"
    if label == "(default)":
        action = behavior.vocabulary.actions[getattr(behavior, "default_action", 0)]
        what = (
            f"no leaf acted at {how}: the tree sat on default_action ({action}); "
            "check the conditions in front of its action leaves"
        )
    else:
        what = f"it stayed in '{label}' for {how}; check the transitions out of it"
    return Diagnostic(
        behavior.label_location(index) or Location(behavior.source),
        f"{what} (opfor run {behavior.source} --trace 20 shows what each decision checked)",
        "warning",
    )
