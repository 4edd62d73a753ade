"""Behavior-tree files: validation with located errors, includes, named subtrees, compilation to nodes.

Three passes, so that every mistake of every file is reported at once:

1. load the file and, recursively, the files it ``include:``s (relative paths; cycles are errors),
   gathering their ``blackboard:`` names and ``subtrees:``;
2. parse every node of ``root:`` and of every subtree into a :class:`Spec` (kinds, parameters,
   compiled conditions), then check what needs the whole picture: subtree cycles and the
   one-acting-branch rule of parallels;
3. instantiate the root into runtime nodes (:mod:`opfor.behavior.tree.nodes`): each reference to
   a subtree gets nodes of its own, and every action leaf gets its path, which must be unique.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opfor.behavior.base import RULES_KIND, Vocabulary, include_list, read_include
from opfor.behavior.expr import compile_expr
from opfor.behavior.tree import nodes as n
from opfor.behavior.tree.behavior import BehaviorTree
from opfor.behavior.tree.conditions import TreeScope, compile_truth
from opfor.errors import Diagnostics, Location, OpforError, did_you_mean
from opfor.yamlio import YMap, YSeq

KIND = "behavior_tree"
TOP_KEYS = (
    "kind",
    "name",
    "description",
    "default_action",
    "blackboard",
    "include",
    "subtrees",
    "root",
    "retention",
)
BUILTINS = ("tick", "elapsed")
COMPOSITES = ("sequence", "selector", "parallel")
DECORATORS = ("inverter", "repeat", "retry", "cooldown", "timeout", "force_success", "force_failure")
LEAVES = ("condition", "action", "set", "subtree")
# Each kind's keys besides its own (whose value is the node's name, or a leaf's condition, action,
# assignments or subtree) and "description".
PARAMS: dict[str, tuple[str, ...]] = {
    "sequence": ("memory", "children"),
    "selector": ("memory", "children"),
    "parallel": ("policy", "synchronise", "children"),
    "inverter": ("child",),
    "repeat": ("times", "child"),
    "retry": ("times", "child"),
    "cooldown": ("steps", "child"),
    "timeout": ("steps", "child"),
    "force_success": ("child",),
    "force_failure": ("child",),
    "condition": ("name",),
    "action": ("name", "duration", "until", "set"),
    "set": ("name",),
    "subtree": ("name",),
}
KINDS = tuple(PARAMS)
ALL_PARAMS = {p for params in PARAMS.values() for p in params} | {"description"}
# Words designers bring from other tools, and what opfor calls them.
KIND_HINTS = {
    "fallback": "selector",
    "priority": "selector",
    "invert": "inverter",
    "negate": "inverter",
    "succeeder": "force_success",
    "always_succeed": "force_success",
    "always_fail": "force_failure",
    "loop": "repeat",
    "wait": "action (of noop, with duration)",
}
NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
BLACKBOARD_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
RESERVED = {"and", "or", "not", "true", "false"}
# Counts (duration, times, steps) are decisions: a billion is longer than any run; 'forever' is
# how to say no limit. Blackboard values start finite and within what a float counts exactly.
MAX_COUNT = 10**9
MAX_VALUE = 1e15
ELAPSED_HINT = " ('elapsed' is an action's own count: it is read in that action's until: and set:)"


@dataclass
class Unit:
    """One file of the tree: the loaded file or one it includes."""

    path: str
    node: YMap
    text: str


@dataclass
class Spec:
    """A parsed, validated node: its kind, name (None when unnamed), place, children, parameters."""

    kind: str
    name: str | None
    location: Location
    children: list[Spec] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)


def _join(prefix: str, segment: str | None) -> str:
    if not segment:
        return prefix
    return f"{prefix}/{segment}" if prefix else segment


def _what(kind: str, name: str | None) -> str:
    return f"{kind} '{name}'" if name else f"an unnamed {kind}"


class TreeBuilder:
    """Builds one :class:`BehaviorTree` from a loaded YAML mapping; every problem goes to ``diags``."""

    def __init__(self, node: YMap, path: str, text: str, vocab: Vocabulary, diags: Diagnostics):
        self.vocab, self.diags = vocab, diags
        self.main = Unit(path, node, text)
        self.units: list[Unit] = [self.main]
        self.blackboard: dict[str, tuple[float | bool, Location]] = {}
        self.subtree_raw: dict[str, tuple[Any, Location, Unit]] = {}
        self.subtrees: dict[str, Spec | None] = {}
        self.rule_files: list[tuple[str, str]] = []
        self.rule_paths: set[Path] = set()

    # ------------------------------------------------------------------------------ pass 1: files

    def load_includes(self, unit: Unit, chain: tuple[Path, ...]) -> None:
        """Load the files ``unit`` includes, depth first; an include chain that loops is an error.

        A tree file gives its subtrees and blackboard; a rules file (``kind: retention``) its rules.
        """
        loaded = {Path(u.path).resolve(): u for u in self.units}
        for item, loc in include_list(unit.node, self.diags):
            key = (Path(unit.path).parent / item).resolve()
            if key in chain:
                cycle = [*(str(p.name) for p in chain[chain.index(key) :]), key.name]
                self.diags.error(loc, f"include cycle: {' -> '.join(cycle)}")
                continue
            if key in loaded or key in self.rule_paths:
                continue
            read = read_include(item, loc, unit.path, self.diags)
            if read is None:
                continue
            shown, text, data = read
            kind = data.get("kind")
            if kind == RULES_KIND:
                self.rule_paths.add(key)
                self.rule_files.append((shown, text))
                continue
            if kind != KIND:
                self.diags.error(
                    loc,
                    f"'{item}' is not a behavior tree file or a rules file (kind: {kind}); a tree includes "
                    f"files with 'kind: {KIND}' (subtrees, blackboard) or 'kind: {RULES_KIND}' (rules)",
                )
                continue
            included = Unit(shown, data, text)
            self.units.append(included)
            loaded[key] = included
            self._check_keys(data, TOP_KEYS, "a behavior tree file")
            self.load_includes(included, (*chain, key))

    def gather(self) -> None:
        """Every file's blackboard names and subtrees, in one namespace each."""
        percepts = set(self.vocab.percepts)
        for unit in self.units:
            bb = unit.node.get("blackboard")
            if bb is not None and not isinstance(bb, YMap):
                self.diags.error(
                    unit.node.value_loc("blackboard"),
                    "'blackboard' must be a mapping from names to initial values, e.g. {turns: 0}",
                )
            elif bb is not None:
                self._gather_blackboard(bb, percepts)
            subs = unit.node.get("subtrees")
            if subs is not None and not isinstance(subs, YMap):
                self.diags.error(
                    unit.node.value_loc("subtrees"), "'subtrees' must be a mapping from names to nodes"
                )
                continue
            for name, raw in (subs or {}).items():
                loc = subs.key_loc(name)
                if not isinstance(name, str) or not NAME.fullmatch(name):
                    self.diags.error(loc, f"subtree name '{name}' must be a word (letters, digits, '_', '-')")
                elif name in self.subtree_raw:
                    self.diags.error(
                        loc, f"subtree '{name}' is defined twice (first at {self.subtree_raw[name][1]})"
                    )
                else:
                    self.subtree_raw[name] = (raw, subs.value_loc(name), unit)
        names = tuple(self.blackboard)
        # The tree's state list: tick, elapsed, then the blackboard values (see BehaviorTree).
        self.state: list = [0, 0, *(value for value, _loc in self.blackboard.values())]
        self.scope = TreeScope(self.vocab.percepts, {"tick": 0, **self.slots_of(names)}, self.state)
        self.action_scope = TreeScope(
            self.vocab.percepts, {"tick": 0, "elapsed": 1, **self.slots_of(names)}, self.state
        )
        self.slots = self.slots_of(names)
        self.tick_slot, self.elapsed_slot = 0, 1

    @staticmethod
    def slots_of(names: tuple[str, ...]) -> dict[str, int]:
        """The state slot of each blackboard name (after tick and elapsed)."""
        return {name: 2 + i for i, name in enumerate(names)}

    def _gather_blackboard(self, bb: YMap, percepts: set[str]) -> None:
        for name, value in bb.items():
            loc = bb.key_loc(name)
            if not isinstance(name, str) or not BLACKBOARD_NAME.fullmatch(name) or name in RESERVED:
                self.diags.error(loc, f"blackboard name '{name}' must be a word of letters, digits and '_'")
            elif name in percepts or name in BUILTINS:
                what = "a percept" if name in percepts else "built in (tick, elapsed)"
                self.diags.error(loc, f"blackboard name '{name}' is taken: it is {what}")
            elif name in self.blackboard:
                self.diags.error(
                    loc, f"blackboard name '{name}' is declared twice (first at {self.blackboard[name][1]})"
                )
            elif isinstance(value, bool) or (isinstance(value, int | float) and abs(value) <= MAX_VALUE):
                self.blackboard[name] = (value, loc)
            else:
                self.diags.error(
                    bb.value_loc(name),
                    f"the initial value of blackboard name '{name}' must be true/false or a number "
                    f"between -{MAX_VALUE:g} and {MAX_VALUE:g}, got {value!r}",
                )

    # ------------------------------------------------------------------------------ pass 2: specs

    def _check_keys(self, node: YMap, allowed: tuple[str, ...], what: str) -> None:
        for key in node:
            if key not in allowed:
                self.diags.error(
                    node.key_loc(key),
                    f"unknown key '{key}' in {what}{did_you_mean(str(key), allowed)}; "
                    f"allowed: {', '.join(allowed)}",
                )

    def _name(self, raw: YMap, key: str, what: str) -> str | None:
        value = raw[key]
        if value is None:
            return None
        if not isinstance(value, str) or not NAME.fullmatch(value):
            self.diags.error(
                raw.value_loc(key),
                f"the name of {what} must be one word of letters, digits, '_' or '-' "
                f"(it becomes part of paths like root/engage/fire), got {value!r}",
            )
            return None
        return value

    def _count(self, raw: YMap, key: str, what: str, forever: bool = False) -> int | None:
        """A whole number >= 1 (or, where ``forever`` is allowed, None for 'forever')."""
        value = raw[key]
        if forever and value == "forever":
            return None
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_COUNT:
            also = " (or forever)" if forever else ""
            self.diags.error(
                raw.value_loc(key),
                f"'{key}' of {what} must be a whole number from 1 to {MAX_COUNT:,}{also}, got {value!r}",
            )
            return None
        return value

    def _condition(self, raw: YMap, key: str, scope: TreeScope, what: str) -> tuple[Any, str] | None:
        value = raw[key]
        if not isinstance(value, str | bool) or value == "":
            self.diags.error(raw.value_loc(key), f"'{key}' of {what} must be a condition, got {value!r}")
            return None
        try:
            getter = compile_truth(value, scope, raw.text_loc(key))
        except OpforError as exc:
            for d in exc.diagnostics:
                hint = ELAPSED_HINT if d.message.endswith("unknown name 'elapsed'") else ""
                self.diags.error(d.location, d.message + hint)
            return None
        return getter, str(value).lower() if isinstance(value, bool) else value

    def _assignments(self, raw: YMap, key: str, scope: TreeScope, what: str) -> tuple[list, list] | None:
        values = raw[key]
        if not isinstance(values, YMap) or not values:
            self.diags.error(
                raw.value_loc(key),
                f"'{key}' of {what} must map blackboard names to values, e.g. {{turns: turns + 1}}",
            )
            return None
        assigns, texts = [], []
        for name, value in values.items():
            if name not in self.slots:
                known = f"; declared: {', '.join(self.slots)}" if self.slots else ""
                self.diags.error(
                    values.key_loc(name),
                    f"unknown blackboard name '{name}'{did_you_mean(str(name), self.slots)}: "
                    f"declare it under 'blackboard:' with its initial value{known}",
                )
                continue
            if not isinstance(value, str | bool | int | float) or value == "":
                self.diags.error(values.value_loc(name), f"the value set to '{name}' must be an expression")
                continue
            try:
                getter = compile_expr(value, scope, values.text_loc(name))
            except OpforError as exc:
                self.diags.extend(exc.diagnostics)
                continue
            shown = str(value).lower() if isinstance(value, bool) else value
            assigns.append((self.slots[name], getter))
            texts.append(f"{name} = {shown}")
        return assigns, texts

    def parse(self, raw: Any, loc: Location) -> Spec | None:
        """Validate one node (and its children) into a Spec, or None after reporting why not."""
        if not isinstance(raw, YMap):
            self.diags.error(
                loc,
                "a tree node must be a mapping that starts with its kind, e.g. 'action: fire' "
                f"(kinds: {', '.join(KINDS)})",
            )
            return None
        present = [k for k in raw if k in PARAMS]
        if "action" in present and "set" in present:
            present.remove("set")  # an action's own assignments, not a set node
        if not present:
            unknown = [k for k in raw if k not in ALL_PARAMS]
            if unknown:
                word = str(unknown[0])
                hint = (
                    f" (opfor calls it '{KIND_HINTS[word]}')"
                    if word in KIND_HINTS
                    else " ('include:' is a top-level list of files; use an included subtree with "
                    "'subtree: NAME')"
                    if word == "include"
                    else did_you_mean(word, KINDS)
                )
                self.diags.error(
                    raw.key_loc(unknown[0]),
                    f"unknown node kind '{word}'{hint}; kinds are: {', '.join(KINDS)}",
                )
            else:
                self.diags.error(
                    raw.location,
                    f"this node has no kind, only {', '.join(map(str, raw))}; "
                    f"start it with one of: {', '.join(KINDS)}",
                )
            self._parse_children_anyway(raw)
            return None
        kind = present[0]
        if len(present) > 1:
            self.diags.error(
                raw.key_loc(present[1]),
                f"a node has one kind, this one has '{present[0]}' and '{present[1]}' "
                "(each node of a list starts with its own '- ')",
            )
            return None
        article = "an" if kind[0] in "aeiou" else "a"
        if kind in LEAVES:
            name = self._name(raw, "name", f"{article} {kind}") if "name" in raw else None
        else:
            name = self._name(raw, kind, f"{article} {kind}")
        if kind == "action":
            what = f"action '{name or raw['action']}'"
        elif kind == "subtree":
            what = f"the reference to subtree '{raw['subtree']}'"
        elif kind in LEAVES:
            what = f"a {kind} node"
        else:
            what = _what(kind, name)
        allowed = PARAMS[kind]
        for key in raw:
            if key in (kind, "description") or key in allowed:
                continue
            if key == "name":
                msg = f"{article} {kind} is named by its value: write '{kind}: NAME'"
            elif key == "children" and kind in DECORATORS:
                count = len(raw[key]) if isinstance(raw[key], list) else 1
                msg = (
                    f"{what} is a decorator: it takes exactly one child under 'child:', not {count} "
                    "children (wrap them in a sequence or selector)"
                )
            elif key == "child" and kind in COMPOSITES:
                msg = f"{what} takes 'children:', a list of nodes"
            else:
                msg = (
                    f"unknown key '{key}' in {what}{did_you_mean(str(key), allowed)}; "
                    f"{article} {kind} takes: {', '.join(allowed)}"
                )
            self.diags.error(raw.key_loc(key), msg)
        spec = Spec(kind, name, raw.location)
        if kind in COMPOSITES:
            self._parse_composite(raw, spec, what)
        elif kind in DECORATORS:
            self._parse_decorator(raw, spec, what)
        else:
            self._parse_leaf(raw, spec)
        return spec

    def _parse_children_anyway(self, raw: YMap) -> None:
        # A node of unknown kind still has children worth checking: report their mistakes too.
        kids = raw.get("children")
        if isinstance(kids, YSeq):
            for i, item in enumerate(kids):
                self.parse(item, kids.item_loc(i))
        if isinstance(raw.get("child"), YMap):
            self.parse(raw["child"], raw.value_loc("child"))

    def _parse_composite(self, raw: YMap, spec: Spec, what: str) -> None:
        kids = raw.get("children")
        if kids is None:
            self.diags.error(raw.location, f"{what} has no children: give 'children:', a list of nodes")
        elif not isinstance(kids, YSeq) or not kids:
            self.diags.error(
                raw.value_loc("children"), f"'children' of {what} must be a non-empty list of nodes"
            )
        else:
            for i, item in enumerate(kids):
                child = self.parse(item, kids.item_loc(i))
                if child is not None:
                    spec.children.append(child)
        if spec.kind == "parallel":
            policy = raw.get("policy")
            policies = (n.SUCCESS_ON_ALL, n.SUCCESS_ON_ONE)
            if "policy" not in raw:
                self.diags.error(
                    raw.location,
                    f"{what} needs 'policy': success_on_all (every child must succeed) or "
                    "success_on_one (one success is enough)",
                )
            elif policy not in policies:
                self.diags.error(
                    raw.value_loc("policy"),
                    f"unknown policy '{policy}'{did_you_mean(str(policy), policies)}; "
                    f"policies are: {', '.join(policies)}",
                )
            spec.params["policy"] = policy
            sync = raw.get("synchronise", True)
            if not isinstance(sync, bool):
                self.diags.error(
                    raw.value_loc("synchronise"), f"'synchronise' must be true or false, got {sync!r}"
                )
            elif "synchronise" in raw and policy == n.SUCCESS_ON_ONE:
                self.diags.error(
                    raw.key_loc("synchronise"), "'synchronise' applies to policy success_on_all only"
                )
            spec.params["synchronise"] = sync
            return
        if "memory" not in raw:
            self.diags.error(
                raw.location,
                f"{what} needs 'memory: true' (resume the running child at the next tick) or "
                "'memory: false' (start again from the first child every tick)",
            )
        elif not isinstance(raw["memory"], bool):
            self.diags.error(
                raw.value_loc("memory"), f"'memory' must be true or false, got {raw['memory']!r}"
            )
        spec.params["memory"] = raw.get("memory") is True

    def _parse_decorator(self, raw: YMap, spec: Spec, what: str) -> None:
        if "child" in raw:
            child = raw["child"]
            if isinstance(child, YSeq):
                msg = (
                    "'child' takes one node, not a list: remove the '- '"
                    if len(child) == 1
                    else f"{what} is a decorator with {len(child)} children; it takes exactly one "
                    "(wrap them in a sequence or selector)"
                )
                self.diags.error(raw.value_loc("child"), msg)
                for i, item in enumerate(child):
                    self.parse(item, child.item_loc(i))
            else:
                parsed = self.parse(child, raw.value_loc("child"))
                if parsed is not None:
                    spec.children.append(parsed)
        elif "children" not in raw:
            self.diags.error(raw.location, f"{what} has no child: give 'child:', one node")
        if spec.kind in ("repeat", "retry"):
            spec.params["times"] = self._count(raw, "times", what, forever=True) if "times" in raw else None
        elif spec.kind in ("cooldown", "timeout"):
            if "steps" not in raw:
                self.diags.error(raw.location, f"{what} needs 'steps:', a number of decisions")
            else:
                spec.params["steps"] = self._count(raw, "steps", what)

    def _parse_leaf(self, raw: YMap, spec: Spec) -> None:
        kind = spec.kind
        value = raw[kind]
        if kind == "condition":
            compiled = self._condition(raw, "condition", self.scope, "a condition")
            if compiled is not None:
                spec.params["test"], spec.params["text"] = compiled
        elif kind == "set":
            assigned = self._assignments(raw, "set", self.scope, "a set node")
            if assigned is not None:
                spec.params["assigns"], spec.params["texts"] = assigned
        elif kind == "subtree":
            if not isinstance(value, str):
                self.diags.error(raw.value_loc("subtree"), f"'subtree' takes a subtree's name, got {value!r}")
            elif value not in self.subtree_raw:
                names = ", ".join(self.subtree_raw) or "none defined"
                self.diags.error(
                    raw.value_loc("subtree"),
                    f"unknown subtree '{value}'{did_you_mean(str(value), self.subtree_raw)}; "
                    f"subtrees are: {names}",
                )
            spec.params["target"] = value if isinstance(value, str) else None
        else:
            index = self.vocab.action_index(value) if isinstance(value, str) else None
            if index is None:
                self.diags.error(raw.value_loc("action"), self.vocab.unknown_action(value))
            spec.params["action"] = index
            if spec.name is None and isinstance(value, str):
                spec.name = value
            what = f"action '{spec.name}'"
            if "until" in raw:
                compiled = self._condition(raw, "until", self.action_scope, what)
                if compiled is not None:
                    spec.params["until"], spec.params["until_text"] = compiled
            if "duration" in raw:
                spec.params["duration"] = self._count(raw, "duration", what, forever=True)
            else:
                spec.params["duration"] = None if "until" in raw else 1
            if "set" in raw:
                assigned = self._assignments(raw, "set", self.action_scope, what)
                if assigned is not None:
                    spec.params["assigns"], spec.params["texts"] = assigned

    def parse_all(self, report_missing_root: bool = True) -> Spec | None:
        """Every subtree (used or not, so that all their mistakes show) and the main file's root."""
        for name, (raw, loc, _unit) in self.subtree_raw.items():
            self.subtrees[name] = self.parse(raw, loc)
        node = self.main.node
        if "root" not in node:
            if report_missing_root:
                self.diags.error(node.location, "a behavior tree needs 'root:', its top node")
            return None
        return self.parse(node["root"], node.value_loc("root"))

    # ---------------------------------------------------------------------- checks across specs

    def check_subtree_cycles(self) -> None:
        """A subtree that contains itself, directly or through others, is an error at the reference."""
        state: dict[str, int] = {}  # 1: on the current path, 2: done

        def refs(spec: Spec | None):
            if spec is None:
                return
            if spec.kind == "subtree":
                yield spec
            for child in spec.children:
                yield from refs(child)

        def visit(name: str, path: list[str]) -> None:
            state[name] = 1
            for ref in refs(self.subtrees.get(name)):
                target = ref.params["target"]
                if target not in self.subtrees:
                    continue
                if state.get(target) == 1:
                    cycle = [*path[path.index(target) :], target]
                    self.diags.error(
                        ref.location, f"subtree '{target}' contains itself: {' -> '.join(cycle)}"
                    )
                elif target not in state:
                    visit(target, [*path, target])
            state[name] = 2

        for name in self.subtrees:
            if name not in state:
                visit(name, [name])

    def acts(self, spec: Spec, seen: frozenset[str] = frozenset()) -> bool:
        """Whether an action leaf can run under ``spec`` (through subtrees too)."""
        if spec.kind == "action":
            return True
        if spec.kind == "subtree":
            target = spec.params["target"]
            body = self.subtrees.get(target)
            return body is not None and target not in seen and self.acts(body, seen | {target})
        return any(self.acts(c, seen) for c in spec.children)

    def check_parallels(self, spec: Spec | None) -> None:
        """A parallel runs at most one branch that acts, and that branch is its last child."""
        if spec is None:
            return
        if spec.kind == "parallel":
            acting = [c for c in spec.children if self.acts(c)]
            what = _what("parallel", spec.name)
            if len(acting) > 1:
                self.diags.error(
                    acting[1].location,
                    f"{what} has {len(acting)} branches that act (lines "
                    f"{', '.join(str(c.location.line) for c in acting)}); the arena takes one action per "
                    "decision, so a parallel runs conditions beside at most one acting branch",
                )
            elif acting and acting[0] is not spec.children[-1]:
                self.diags.error(
                    acting[0].location,
                    f"the branch of {what} that acts must be its last child, after the conditions "
                    "it runs beside",
                )
        for child in spec.children:
            self.check_parallels(child)

    def check_paths(self, root: Spec | None) -> None:
        """Every action leaf's path (its label) must be unique: the same walk as ``instantiate``."""
        seen: dict[str, Location] = {}

        def walk(spec: Spec | None, prefix: str, inside: tuple[str, ...]) -> None:
            if spec is None:
                return
            if spec.kind == "subtree":
                target = spec.params["target"]
                if target not in inside:  # a cycle is reported by check_subtree_cycles
                    walk(self.subtrees.get(target), _join(prefix, spec.name or target), (*inside, target))
                return
            path = _join(prefix, spec.name)
            if spec.kind == "action":
                if path in seen:
                    self.diags.error(
                        spec.location,
                        f"two actions have the path '{path}' (the other is at {seen[path]}); "
                        "give one of them, or a node above it, another name",
                    )
                else:
                    seen[path] = spec.location
            for child in spec.children:
                walk(child, path, inside)

        walk(root, "", ())

    # ------------------------------------------------------------------------ pass 3: instantiate

    def instantiate(self, spec: Spec, prefix: str, leaves: list[n.Action], out: list) -> n.Node:
        """Runtime nodes for a valid ``spec`` under the path ``prefix``; action leaves go to ``leaves``."""
        kind, params = spec.kind, spec.params
        if kind == "subtree":
            target = params["target"]
            body = self.subtrees[target]
            assert body is not None  # a subtree that did not parse is an error reported already
            node = self.instantiate(body, _join(prefix, spec.name or target), leaves, out)
            if node.subtree is None:
                node.subtree = target
            return node
        path = _join(prefix, spec.name)
        if kind == "action":
            if "assigns" in params or ("until" in params and params["duration"] is not None):
                cls = n.Action
            else:
                cls = n.UntilAction if "until" in params else n.TimedAction
            leaf = cls(
                spec.name,
                params["action"],
                path=path,
                label_index=len(leaves),
                out=out,
                state=self.state,
                elapsed_slot=self.elapsed_slot,
                duration=params["duration"],
                until=params.get("until"),
                until_text=params.get("until_text", ""),
                assigns=params.get("assigns", ()),
                texts=params.get("texts", ()),
                location=spec.location,
            )
            leaves.append(leaf)
            return leaf
        if kind == "condition":
            return n.Condition(spec.name, params["test"], params["text"], spec.location)
        if kind == "set":
            return n.SetValues(spec.name, params["assigns"], params["texts"], self.state, spec.location)
        children = [self.instantiate(c, path, leaves, out) for c in spec.children]
        if kind == "sequence":
            cls = n.MemorySequence if params["memory"] else n.Sequence
            return cls(spec.name, children, spec.location)
        if kind == "selector":
            cls = n.MemorySelector if params["memory"] else n.Selector
            return cls(spec.name, children, spec.location)
        if kind == "parallel":
            return n.Parallel(spec.name, children, params["policy"], params["synchronise"], spec.location)
        (child,) = children
        if kind in ("repeat", "retry"):
            loop = n.Repeat if kind == "repeat" else n.Retry
            return loop(spec.name, child, params["times"], spec.location)
        if kind == "timeout":
            return n.Timeout(spec.name, child, params["steps"], spec.location)
        if kind == "cooldown":
            return n.Cooldown(spec.name, child, params["steps"], self.state, self.tick_slot, spec.location)
        simple = {"inverter": n.Inverter, "force_success": n.ForceSuccess, "force_failure": n.ForceFailure}
        return simple[kind](spec.name, child, spec.location)

    def warn_unused_subtrees(self, root: Spec) -> None:
        """A subtree of the loaded file that the root never reaches is probably a mistake."""
        used: set[str] = set()
        frontier = [root]
        while frontier:
            spec = frontier.pop()
            if spec is None:
                continue
            if spec.kind == "subtree" and spec.params["target"] not in used:
                used.add(spec.params["target"])
                frontier.append(self.subtrees.get(spec.params["target"]))
            frontier.extend(spec.children)
        for name, (_raw, _loc, unit) in self.subtree_raw.items():
            if unit is self.main and name not in used:
                self.diags.warning(
                    self.main.node["subtrees"].key_loc(name), f"subtree '{name}' is never used by the root"
                )

    def build(self) -> BehaviorTree | None:
        """Run the three passes; None when there are errors (they are in ``diags``)."""
        node = self.main.node
        self._check_keys(node, TOP_KEYS, "a behavior tree")
        self.load_includes(self.main, (Path(self.main.path).resolve(),))
        self.gather()
        default = None
        library = is_library(node)
        if library:
            self.diags.error(
                node.location,
                "this file has subtrees but no 'root:' (and no 'default_action:'): it is a library that "
                "trees use through 'include:', and cannot run by itself",
            )
        elif "default_action" not in node:
            self.diags.error(
                node.location,
                "a behavior tree needs 'default_action': the action of a decision in which the tree "
                f"finishes without acting (one of: {', '.join(self.vocab.actions)})",
            )
        else:
            value = node["default_action"]
            default = self.vocab.action_index(value) if isinstance(value, str) else None
            if default is None:
                self.diags.error(node.value_loc("default_action"), self.vocab.unknown_action(value))
        root = self.parse_all(report_missing_root=not library)
        self.check_subtree_cycles()
        for spec in (root, *self.subtrees.values()):
            self.check_parallels(spec)
        self.check_paths(root)
        if self.diags.errors or root is None or default is None:
            return None
        leaves: list[n.Action] = []
        out: list = [None]
        top = self.instantiate(root, "", leaves, out)
        self.warn_unused_subtrees(root)
        return BehaviorTree(
            name=str(node.get("name", self.main.path)),
            source=self.main.path,
            text=self.main.text,
            vocabulary=self.vocab,
            root=top,
            leaves=leaves,
            out=out,
            blackboard={k: v for k, (v, _loc) in self.blackboard.items()},
            state=self.state,
            default_action=default,
            description=str(node.get("description", "")),
            retention=node.get("retention"),
            sources={u.path: u.text for u in self.units},
            rule_files=tuple(self.rule_files),
            default_location=node.value_loc("default_action"),
        )


def is_library(node: YMap) -> bool:
    """A tree file with subtrees (or a blackboard) and no root: used through ``include:`` only."""
    return (
        "root" not in node and "default_action" not in node and ("subtrees" in node or "blackboard" in node)
    )


def check_library(node: YMap, path: str, text: str, vocab: Vocabulary, diags: Diagnostics) -> int:
    """Validate a library file on its own terms (its subtrees, blackboard and includes, with no
    root); problems go to ``diags``. Returns how many subtrees it defines."""
    builder = TreeBuilder(node, path, text, vocab, diags)
    builder._check_keys(node, TOP_KEYS, "a behavior tree")
    builder.load_includes(builder.main, (Path(path).resolve(),))
    builder.gather()
    builder.parse_all(report_missing_root=False)
    builder.check_subtree_cycles()
    for spec in builder.subtrees.values():
        builder.check_parallels(spec)
        builder.check_paths(spec)
    return sum(unit is builder.main for _raw, _loc, unit in builder.subtree_raw.values())


def build_behavior_tree(
    node: YMap, path: str, text: str, vocab: Vocabulary, diags: Diagnostics
) -> BehaviorTree | None:
    """Validate and compile a behavior-tree mapping (``kind: behavior_tree``); problems go to ``diags``."""
    return TreeBuilder(node, path, text, vocab, diags).build()
