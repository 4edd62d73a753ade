"""YAML state machines: states with an action, prioritised guarded transitions, on_enter actions.

Semantics of one decision (``act``):

1. With ``time_in_state`` = decisions already spent in the current state (1 at the decision
   after a transition, so ``time_in_state >= 5`` holds after five decisions), the ``from_any``
   transitions are checked first, then the state's own, each list in the order written; the
   first whose ``when`` holds is taken (a ``from_any`` transition into the current state is
   skipped). At most one transition per decision.
2. Taking a transition enters its target: ``time_in_state`` restarts at 0 and, if the target has
   an ``on_enter`` action, that action is this decision's action (a one-step action, e.g. the
   reload that "reload whenever entering forward" needs). Otherwise the (new) state's ``action``
   is. The initial state is entered at ``reset``, so its ``on_enter`` runs at the first decision.
"""

from __future__ import annotations

from dataclasses import dataclass

from opfor.behavior.base import (
    RULES_KIND,
    Behavior,
    ConditionScope,
    Vocabulary,
    dot_text,
    include_list,
    mermaid_text,
    read_include,
)
from opfor.behavior.expr import Getter, compile_expr
from opfor.errors import Diagnostics, Location, OpforError, did_you_mean
from opfor.yamlio import YMap, YSeq

TOP_KEYS = ("kind", "name", "description", "initial", "from_any", "states", "retention", "include")
STATE_KEYS = ("action", "on_enter", "transitions", "description")
TRANSITION_KEYS = ("to", "when", "description")
FSM_EXTRAS = ("time_in_state",)


@dataclass(frozen=True)
class Transition:
    """A guarded edge: go to ``target`` when ``when`` holds."""

    target: int
    when_text: str
    when: Getter
    location: Location


@dataclass(frozen=True)
class State:
    """One state: the action it repeats, an optional one-step action on entering, its edges."""

    name: str
    action: int
    on_enter: int | None
    transitions: tuple[Transition, ...]
    description: str
    location: Location | None = None


class StateMachine(Behavior):
    """A compiled state machine; see the module docstring for the semantics of a decision."""

    kind = "state_machine"

    def __init__(
        self,
        name: str,
        source: str,
        text: str,
        vocabulary: Vocabulary,
        states: list[State],
        initial: int,
        from_any: tuple[Transition, ...],
        description: str = "",
        retention: object = None,
        rule_files: tuple[tuple[str, str], ...] = (),
    ):
        self.name, self.source, self.text, self.vocabulary = name, source, text, vocabulary
        self.rule_files = rule_files
        self.states = states
        self.initial = initial
        self.from_any = from_any
        self.description = description
        self.retention_spec = retention
        self.labels = tuple(s.name for s in states)
        # Per state, every edge to check in priority order as (condition, target, action on taking it).
        self._edges = [
            tuple(
                (t.when, t.target, self._entry_action(t.target))
                for t in (*(t for t in from_any if t.target != i), *s.transitions)
            )
            for i, s in enumerate(states)
        ]
        self._actions = [s.action for s in states]
        self.reset()

    def _entry_action(self, target: int) -> int:
        s = self.states[target]
        return s.on_enter if s.on_enter is not None else s.action

    def reset(self) -> None:
        """Enter the initial state (its on_enter action comes at the first decision)."""
        self.state = self.initial
        self.time_in_state = 0
        self._pending = self.states[self.initial].on_enter

    def act(self, percepts: list[float]) -> int:
        """One decision: at most one transition, then this decision's action."""
        ctx = [*percepts, self.time_in_state]
        for when, target, action in self._edges[self.state]:
            if when(ctx):
                self.state = target
                self.time_in_state = 1
                self._pending = None
                return action
        self.time_in_state += 1
        if self._pending is not None:
            action, self._pending = self._pending, None
            return action
        return self._actions[self.state]

    def owe_entry_action(self) -> None:
        """Give the current state's on_enter action again at the next decision (DAgger labels)."""
        self._pending = self.states[self.state].on_enter

    def memory(self) -> tuple[int, int, int | None]:
        """What the machine remembers between decisions: state, time in it, the owed entry action."""
        return self.state, self.time_in_state, self._pending

    def recall(self, memory: tuple[int, int, int | None]) -> None:
        """Go back to a :meth:`memory` (DAgger labels: undo a decision the policy did not follow)."""
        self.state, self.time_in_state, self._pending = memory

    @property
    def label_index(self) -> int:
        """Index of the current state."""
        return self.state

    def label_location(self, index: int) -> Location | None:
        """Where state ``index`` is written."""
        return self.states[index].location

    def diagram(self, fmt: str = "mermaid") -> str:
        """The machine as a mermaid stateDiagram or a graphviz digraph."""
        acts = self.vocabulary.actions

        def node_text(s: State) -> str:
            entry = f"on enter: {acts[s.on_enter]}, then " if s.on_enter is not None else ""
            return f"{entry}{acts[s.action]}"

        edges = [
            (s.name, self.states[t.target].name, t.when_text) for s in self.states for t in s.transitions
        ]
        any_edges = [("any state", self.states[t.target].name, t.when_text) for t in self.from_any]
        if fmt == "dot":
            out = [
                f'digraph "{self.name}" {{',
                "  rankdir=LR;",
                "  node [shape=box, style=rounded];",
                "  __start [shape=point];",
                f'  __start -> "{self.states[self.initial].name}";',
            ]
            out += [
                f'  "{dot_text(s.name)}" [label="{dot_text(s.name)}\\n{dot_text(node_text(s))}"];'
                for s in self.states
            ]
            if any_edges:
                out.append('  "any state" [shape=note];')
            out += [
                f'  "{dot_text(a)}" -> "{dot_text(b)}" [label="{dot_text(w)}"];'
                for a, b, w in any_edges + edges
            ]
            return "\n".join([*out, "}"])
        if fmt != "mermaid":
            raise OpforError(f"unknown diagram format '{fmt}'; use mermaid or dot")
        ids = {s.name: f"s{i}" for i, s in enumerate(self.states)} | {"any state": "any_state"}
        out = ["stateDiagram-v2", f"    [*] --> {ids[self.states[self.initial].name]}"]
        out += [
            f'    state "{mermaid_text(f"{s.name}: {node_text(s)}")}" as {ids[s.name]}' for s in self.states
        ]
        if any_edges:
            out.append('    state "any state" as any_state')
        out += [f"    {ids[a]} --> {ids[b]} : {mermaid_text(w)}" for a, b, w in any_edges + edges]
        return "\n".join(out)


def _check_keys(node: YMap, allowed: tuple[str, ...], what: str, diags: Diagnostics) -> None:
    for key in node:
        if key not in allowed:
            diags.error(
                node.key_loc(key),
                f"unknown key '{key}' in {what}{did_you_mean(str(key), allowed)}; "
                f"allowed: {', '.join(allowed)}",
            )


def parse_action(node: YMap, key: str, vocab: Vocabulary, diags: Diagnostics) -> int | None:
    """The action index named by ``node[key]``, with a located error if it is unknown."""
    value = node[key]
    index = vocab.action_index(value) if isinstance(value, str) else None
    if index is None:
        diags.error(node.value_loc(key), vocab.unknown_action(value))
    return index


def _parse_transitions(
    node: object, loc: Location, where: str, names: dict[str, int], scope: ConditionScope, diags: Diagnostics
) -> tuple[Transition, ...]:
    if node is None:
        return ()
    if not isinstance(node, YSeq):
        diags.error(loc, f"{where} must be a list of transitions ('- to: STATE' with 'when: CONDITION')")
        return ()
    out = []
    for i, item in enumerate(node):
        if not isinstance(item, YMap):
            diags.error(node.item_loc(i), f"a transition in {where} must be a mapping with 'to' and 'when'")
            continue
        _check_keys(item, TRANSITION_KEYS, f"a transition of {where}", diags)
        if "to" not in item:
            diags.error(item.location, f"a transition in {where} has no 'to' (the state it goes to)")
            continue
        target = item["to"]
        if target not in names:
            diags.error(
                item.value_loc("to"),
                f"unknown target state '{target}'{did_you_mean(str(target), names)}; "
                f"states are: {', '.join(names)}",
            )
            continue
        if "when" not in item:
            diags.error(
                item.location,
                f"the transition to '{target}' in {where} has no 'when' condition "
                "(write 'when: true' for an unconditional one)",
            )
            continue
        when = item["when"]
        if not isinstance(when, str | bool):
            diags.error(item.value_loc("when"), f"'when' must be a condition, got {when!r}")
            continue
        try:
            compiled = compile_expr(when, scope, item.text_loc("when"))
        except OpforError as exc:
            diags.extend(exc.diagnostics)
            continue
        out.append(
            Transition(
                names[target], str(when).lower() if isinstance(when, bool) else when, compiled, item.location
            )
        )
    return tuple(out)


def build_state_machine(
    node: YMap, path: str, text: str, vocab: Vocabulary, diags: Diagnostics
) -> StateMachine | None:
    """Validate and compile a state-machine mapping; every problem goes to ``diags``."""
    _check_keys(node, TOP_KEYS, "a state machine", diags)
    states_node = node.get("states")
    if not isinstance(states_node, YMap) or not states_node:
        diags.error(
            node.key_loc("states") if "states" in node else node.location,
            "a state machine needs 'states:', a mapping from state names to states",
        )
        return None
    names = {str(k): i for i, k in enumerate(states_node)}
    scope = ConditionScope(vocab, FSM_EXTRAS)
    states: list[State] = []
    for sname, snode in states_node.items():
        where = f"state '{sname}'"
        if not isinstance(snode, YMap):
            diags.error(states_node.value_loc(sname), f"{where} must be a mapping with at least 'action'")
            states.append(State(str(sname), 0, None, (), ""))
            continue
        _check_keys(snode, STATE_KEYS, where, diags)
        action = 0
        if "action" not in snode:
            diags.error(snode.location, f"{where} has no 'action' (one of: {', '.join(vocab.actions)})")
        else:
            action = parse_action(snode, "action", vocab, diags) or 0
        on_enter = parse_action(snode, "on_enter", vocab, diags) if "on_enter" in snode else None
        transitions = _parse_transitions(
            snode.get("transitions"), snode.value_loc("transitions"), where, names, scope, diags
        )
        states.append(
            State(
                str(sname),
                action,
                on_enter,
                transitions,
                str(snode.get("description", "")),
                states_node.key_loc(sname),
            )
        )
    from_any = _parse_transitions(
        node.get("from_any"), node.value_loc("from_any"), "from_any", names, scope, diags
    )
    rule_files = []
    for item, loc in include_list(node, diags):
        included = read_include(item, loc, path, diags)
        if included is None:
            continue
        shown, included_text, top = included
        if top.get("kind") != RULES_KIND:
            diags.error(
                loc,
                f"'{item}' is not a rules file (kind: {top.get('kind')}): a state machine includes only "
                f"files of retention rules, 'kind: {RULES_KIND}'",
            )
            continue
        rule_files.append((shown, included_text))
    initial = 0
    if "initial" not in node:
        diags.error(
            node.location,
            f"missing 'initial': name the state the machine starts in (one of: {', '.join(names)})",
        )
    elif node["initial"] not in names:
        diags.error(
            node.value_loc("initial"),
            f"initial state '{node['initial']}' is not a state{did_you_mean(str(node['initial']), names)}",
        )
    else:
        initial = names[node["initial"]]
    if diags.errors:
        return None
    reachable = {initial} | {t.target for t in from_any}
    frontier = list(reachable)
    while frontier:
        for t in states[frontier.pop()].transitions:
            if t.target not in reachable:
                reachable.add(t.target)
                frontier.append(t.target)
    for i, s in enumerate(states):
        if i not in reachable:
            diags.warning(
                states_node.key_loc(s.name), f"state '{s.name}' is unreachable from the initial state"
            )
    return StateMachine(
        str(node.get("name", path)),
        path,
        text,
        vocab,
        states,
        initial,
        from_any,
        str(node.get("description", "")),
        node.get("retention"),
        tuple(rule_files),
    )
