"""The retention rule language: the condition grammar of :mod:`opfor.behavior.expr`, over whole traces.

A rule's text is parsed by :func:`opfor.behavior.expr.parse_expr` (same grammar, same error
positions) and compiled here, through a :class:`StepScope` or an :class:`EpisodeScope`, into a
function of a :class:`~opfor.retention.trace.Trace` that returns one numpy value per decision (or
per episode). A state machine's conditions run one decision at a time; a rule runs once over
50 000 decisions, so every operator is a numpy array operation and trace operators (``prev``,
``next``, ``within``, ...) are index shifts and windowed sums that never cross an episode's
boundary. No user text reaches Python's ``eval``.

Every value has a type, checked at compile time so that a mistake is reported at its column:

- ``condition`` -- true/false per decision (percept flags used as conditions, events, comparisons);
- ``number`` -- percepts, ``reward``, ``step``, arithmetic;
- ``action`` -- ``action``, ``shadow`` and ``prev(action)``; compared only with action names;
- ``state`` -- ``label``; compared only with state names.

A bare name that is neither a variable nor a function is an action or state *name*; which one is
decided by what it is compared with, so ``label == turn_left`` and ``action == turn_left`` both
mean what they say in a machine whose state is named after its action.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from opfor.behavior.expr import Binary, Call, ExprError, Name, Node, Num, Text, Unary, parse_expr, shown
from opfor.errors import Diagnostic, Location, OpforError, did_you_mean

CONDITION, NUMBER, ACTION, STATE, SYMBOL = "condition", "number", "action", "state", "name"
ENUMS = (ACTION, STATE)
# What "nothing" is for each type: before an episode's first decision, past its last.
_FILL = {CONDITION: False, NUMBER: np.nan, ACTION: -1, STATE: -1}

Column = Callable[[Any], Any]


@dataclass(frozen=True)
class Value:
    """A compiled expression: ``fn(trace)`` gives a scalar or one value per row, of type ``type``."""

    fn: Column
    type: str
    name: str = ""  # the symbol's text, for SYMBOL values
    pos: int = 0  # where the symbol is written


def _a(type_: str) -> str:
    return f"an {type_}" if type_[0] in "aeiou" else f"a {type_}"


def _const(value: Any, type_: str) -> Value:
    return Value(lambda _t: value, type_)


def _truth(x: Any) -> Any:
    # NaN is "nothing" (prev() before the first decision): false as a condition.
    with np.errstate(invalid="ignore"):
        return np.logical_and(np.not_equal(x, 0), np.logical_not(np.isnan(x)))


def _divide(a: Any, b: Any) -> Any:
    # As in the condition language, x / 0 is 0 (a rate over no steps is no rate).
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(b != 0, a / np.where(b != 0, b, 1.0), 0.0)


def _modulo(a: Any, b: Any) -> Any:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(b != 0, np.mod(a, np.where(b != 0, b, 1.0)), 0.0)


_COMPARE = {
    "<": np.less,
    "<=": np.less_equal,
    ">": np.greater,
    ">=": np.greater_equal,
    "==": np.equal,
    "!=": np.not_equal,
}
_ARITH = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": _divide, "%": _modulo}


class Compiler:
    """Compiles parsed rule text under a scope; every problem is an ExprError at its column."""

    def __init__(self, scope: RuleScope, text: str):
        self.scope = scope
        self.text = text

    def compile(self, node: Node) -> Value:
        """Compile one node to a typed Value."""
        if isinstance(node, Num):
            return _const(node.value, CONDITION if isinstance(node.value, bool) else NUMBER)
        if isinstance(node, Name | Text):
            return self.name(node)
        if isinstance(node, Call):
            value = self.scope.function(node, self)
            if value is None:
                functions = self.scope.function_names()
                hint = self.scope.elsewhere(node.name) or (
                    f"{did_you_mean(node.name, functions)}; functions here: {', '.join(functions)}"
                )
                raise ExprError(node.pos, f"unknown function '{node.name}()'{hint}")
            return value
        if isinstance(node, Unary):
            if node.op == "not":
                inner = self.condition(node.operand)
                return Value(lambda t: np.logical_not(inner.fn(t)), CONDITION)
            inner = self.number(node.operand, "'-'")
            return Value(lambda t: np.negative(inner.fn(t)), NUMBER)
        assert isinstance(node, Binary)
        if node.op in ("and", "or"):
            left, right = self.condition(node.left), self.condition(node.right)
            op = np.logical_and if node.op == "and" else np.logical_or
            return Value(lambda t: op(left.fn(t), right.fn(t)), CONDITION)
        if node.op in ("==", "!="):
            return self.equality(node)
        if node.op in _COMPARE:
            left = self.number(node.left, f"'{node.op}'")
            right = self.number(node.right, f"'{node.op}'")
            fn = _COMPARE[node.op]
            return Value(lambda t: fn(left.fn(t), right.fn(t)), CONDITION)
        left = self.number(node.left, f"'{node.op}'")
        right = self.number(node.right, f"'{node.op}'")
        fn = _ARITH[node.op]
        return Value(lambda t: fn(left.fn(t), right.fn(t)), NUMBER)

    def name(self, node: Name | Text, prefer: str | None = None) -> Value:
        """A variable, or an action/state name (resolved against ``prefer`` when it is an enum).

        A quoted name is never a variable: it spells a state or action that is not one word
        (``'root/engage/fire'``, ``'(default)'``, a state called ``'back off'``).
        """
        if prefer in ENUMS and self.scope.is_member(node.name, prefer):
            return Value(lambda _t: None, SYMBOL, node.name, node.pos)
        quoted = isinstance(node, Text)
        value = None if quoted else self.scope.variable(node.name)
        if value is not None:
            return value
        if node.name in self.scope.members(ACTION) or node.name in self.scope.members(STATE):
            return Value(lambda _t: None, SYMBOL, node.name, node.pos)
        if prefer in ENUMS:  # compared with an action or a state: suggest among those
            self.member_index(node.name, prefer, node.pos)
        members = [*self.scope.members(ACTION), *self.scope.members(STATE)]
        if quoted:
            if self.scope.open_labels:  # a rules file on its own: the state is checked where it is used
                return Value(lambda _t: None, SYMBOL, node.name, node.pos)
            raise ExprError(
                node.pos,
                f"'{node.name}' is not a state or an action{did_you_mean(node.name, members)}; "
                f"states are: {', '.join(self.scope.members(STATE))}",
            )
        known = [*self.scope.names(), *members]
        raise ExprError(node.pos, f"unknown name '{node.name}'{did_you_mean(node.name, known)}")

    def equality(self, node: Binary) -> Value:
        """``==`` / ``!=``: numbers with numbers, actions with actions, states with states."""

        def side(n: Node, other: str | None = None) -> Value:
            return self.name(n, other) if isinstance(n, Name | Text) else self.compile(n)

        def variable(n: Node) -> bool:
            return isinstance(n, Name) and self.scope.variable(n.name) is not None

        # A bare name is read as a member of the other side's type, so ``label == kill`` means
        # the state when a state is called kill: compile the side that decides the type first.
        names = Name | Text
        if isinstance(node.left, names) and (
            not isinstance(node.right, names) or (variable(node.right) and not variable(node.left))
        ):
            right = side(node.right)
            left = side(node.left, right.type)
        else:
            left = side(node.left)
            right = side(node.right, left.type)
            if isinstance(node.left, names) and right.type in ENUMS:
                left = side(node.left, right.type)
        fn = _COMPARE[node.op]
        if left.type == SYMBOL and right.type == SYMBOL:
            raise ExprError(
                node.pos, f"'{left.name} {node.op} {right.name}' compares two names; compare action or label"
            )
        if SYMBOL in (left.type, right.type):
            sym, other = (left, right) if left.type == SYMBOL else (right, left)
            if other.type not in ENUMS:
                raise ExprError(
                    node.pos,
                    f"'{sym.name}' is {self.scope.what_is(sym.name)}; compare it with "
                    f"{self.scope.compared_with(sym.name)}, not with {_a(other.type)}",
                )
            index = self.member_index(sym.name, other.type, sym.pos)
            return Value(lambda t: fn(other.fn(t), index), CONDITION)
        if (left.type in ENUMS or right.type in ENUMS) and left.type != right.type:
            raise ExprError(node.pos, f"'{node.op}' cannot compare {_a(left.type)} with {_a(right.type)}")
        return Value(lambda t: fn(left.fn(t), right.fn(t)), CONDITION)

    def member_index(self, name: str, type_: str, pos: int) -> int:
        """Index of an action or state name, or an ExprError saying what the name is instead."""
        members = self.scope.members(type_)
        if name in members:
            return members.index(name)
        if type_ == STATE and self.scope.open_labels:
            return -1  # checked against the labels of the behavior the rules are used with
        noun = "an action" if type_ == ACTION else "a state"
        what = self.scope.what_is(name)
        instead = f" but {what}" if what else ""
        raise ExprError(
            pos,
            f"'{name}' is not {noun}{instead}{did_you_mean(name, members)}; "
            f"{noun.split()[1]}s are: {', '.join(members)}",
        )

    def condition(self, node: Node) -> Value:
        """Compile ``node`` where a condition is expected (numbers count as true when non-zero)."""
        value = self.compile(node)
        if value.type == CONDITION:
            return value
        if value.type == NUMBER:
            fn = value.fn
            return Value(lambda t: _truth(fn(t)), CONDITION)
        raise ExprError(node.pos, self.not_a(value, node, "a condition"))

    def number(self, node: Node, where: str) -> Value:
        """Compile ``node`` where a number is expected (a condition counts 1 when true)."""
        value = self.compile(node)
        if value.type == NUMBER:
            return value
        if value.type == CONDITION:  # numpy adds booleans as "or"; a true condition counts 1
            fn = value.fn
            return Value(lambda t: np.asarray(fn(t), dtype=float), NUMBER)
        raise ExprError(node.pos, self.not_a(value, node, f"a number for {where}"))

    def not_a(self, value: Value, node: Node, expected: str) -> str:
        """The message for a value of the wrong type where ``expected`` is needed."""
        if value.type == SYMBOL:
            return (
                f"'{value.name}' is {self.scope.what_is(value.name)}, not {expected}; "
                f"write {self.scope.compared_with(value.name)} == {value.name}"
            )
        what = node.name if isinstance(node, Name | Call) else "this"
        what = f"{what}(...)" if isinstance(node, Call) else what
        return f"'{what}' is {_a(value.type)}, not {expected}; compare it with == and {_a(value.type)} name"

    def int_constant(self, node: Node, what: str, minimum: int) -> int:
        """A whole-number constant argument (a window length, a shift)."""
        if not isinstance(node, Num) or isinstance(node.value, bool) or node.value != int(node.value):
            raise ExprError(node.pos, f"{what} must be a whole number written in the rule")
        if node.value < minimum:
            raise ExprError(node.pos, f"{what} must be at least {minimum}, got {int(node.value)}")
        return int(node.value)

    def arg_text(self, call: Call) -> str:
        """The raw text between a call's parentheses (for state paths such as root/engage/fire)."""
        start = self.text.index("(", call.pos) + 1
        depth = 0
        for i in range(start, len(self.text)):
            ch = self.text[i]
            if ch == "(":
                depth += 1
            elif ch == ")":
                if depth == 0:
                    return self.text[start:i].strip()
                depth -= 1
        return self.text[start:].strip()


class RuleScope(ABC):
    """What names, action/state names and functions mean in one kind of rule expression."""

    def __init__(self, actions: Sequence[str], labels: Sequence[str] | None):
        # labels None: a rules file checked on its own, whose states are known only where it is used.
        self.open_labels = labels is None
        self._members = {ACTION: tuple(actions), STATE: tuple(labels or ())}

    def members(self, type_: str) -> tuple[str, ...]:
        """The names of the values of an enum type (actions or states)."""
        return self._members.get(type_, ())

    def is_member(self, name: str, type_: str) -> bool:
        """Whether ``name`` can be a value of an enum type (any name is a state when labels are open)."""
        return name in self.members(type_) or (type_ == STATE and self.open_labels)

    def what_is(self, name: str) -> str:
        """How to describe a bare name in a message ("an action", "a state", or both)."""
        nouns = [noun for k, noun in ((ACTION, "an action"), (STATE, "a state")) if name in self._members[k]]
        return " and ".join(nouns)

    def elsewhere(self, function: str) -> str | None:
        """A hint when ``function`` belongs to the other kind of rule."""
        return None

    def compared_with(self, name: str) -> str:
        """The variable a bare action/state name is compared with."""
        return "action" if name in self._members[ACTION] else "label"

    @abstractmethod
    def variable(self, name: str) -> Value | None:
        """A typed column for ``name``, or None."""

    @abstractmethod
    def names(self) -> Iterable[str]:
        """Every variable name, for "did you mean"."""

    @abstractmethod
    def function(self, call: Call, compiler: Compiler) -> Value | None:
        """A typed column for a function call, or None."""

    @abstractmethod
    def function_names(self) -> list[str]:
        """Every function name, for messages."""


# Trace operators of a step rule: name -> its one-line meaning (in arity messages); each is
# built by the StepScope method _fn_<name>.
STEP_FUNCTIONS = {
    "prev": "prev(x) / prev(x, k): x one (or k) decisions earlier",
    "next": "next(x) / next(x, k): x one (or k) decisions later",
    "within": "within(k, c): c holds now or at one of the next k decisions",
    "recently": "recently(k, c): c holds now or at one of the last k decisions",
    "throughout": "throughout(k, c): c holds now and at each of the next k decisions",
    "becomes": "becomes(c): c holds now and did not at the previous decision",
    "changed": "changed(x): x differs from the previous decision's x",
    "in_state": "in_state(S): the behavior is in state S (a tree path matches its subtree)",
}


class StepScope(RuleScope):
    """Per-decision names: trace columns, percepts, events; trace operators as functions.

    ``columns`` maps each variable name to its type; the Trace answers ``trace.column(name)``.
    """

    def __init__(self, columns: dict[str, str], actions: Sequence[str], labels: Sequence[str] | None):
        super().__init__(actions, labels)
        self.columns = columns

    def variable(self, name: str) -> Value | None:
        """A trace column."""
        type_ = self.columns.get(name)
        if type_ is None:
            return None
        return Value(lambda t: t.column(name), type_)

    def names(self) -> list[str]:
        """Every column name."""
        return list(self.columns)

    def function_names(self) -> list[str]:
        """The trace operators."""
        return list(STEP_FUNCTIONS)

    def elsewhere(self, function: str) -> str | None:
        """Aggregates belong to per_episode rules."""
        if function in EPISODE_FUNCTIONS:
            return f"; {function}() aggregates an episode: use it in a 'per_episode:' rule"
        return None

    def function(self, call: Call, compiler: Compiler) -> Value | None:
        """Build a trace operator."""
        builder = getattr(self, f"_fn_{call.name}", None) if call.name in STEP_FUNCTIONS else None
        return builder(call, compiler) if builder else None

    @staticmethod
    def _arity(call: Call, low: int, high: int) -> None:
        n = len(call.args)
        if not low <= n <= high:
            want = str(low) if low == high else f"{low} or {high}"
            raise ExprError(call.pos, f"{STEP_FUNCTIONS[call.name]}; takes {want} arguments, got {n}")

    def _shift(self, call: Call, compiler: Compiler, direction: int) -> Value:
        self._arity(call, 1, 2)
        inner = compiler.compile(call.args[0])
        if inner.type == SYMBOL:
            raise ExprError(call.args[0].pos, compiler.not_a(inner, call.args[0], "a value that changes"))
        k = compiler.int_constant(call.args[1], "the shift", 1) if len(call.args) == 2 else 1
        fill, fn = _FILL[inner.type], inner.fn
        return Value(lambda t: t.shift(fn(t), direction * k, fill), inner.type)

    def _fn_prev(self, call: Call, compiler: Compiler) -> Value:
        return self._shift(call, compiler, -1)

    def _fn_next(self, call: Call, compiler: Compiler) -> Value:
        return self._shift(call, compiler, +1)

    def _window(self, call: Call, compiler: Compiler) -> tuple[int, Column]:
        self._arity(call, 2, 2)
        k = compiler.int_constant(call.args[0], f"the window of {call.name}()", 0)
        return k, compiler.condition(call.args[1]).fn

    def _fn_within(self, call: Call, compiler: Compiler) -> Value:
        k, fn = self._window(call, compiler)
        return Value(lambda t: t.window_count(fn(t), 0, k) > 0, CONDITION)

    def _fn_recently(self, call: Call, compiler: Compiler) -> Value:
        k, fn = self._window(call, compiler)
        return Value(lambda t: t.window_count(fn(t), -k, 0) > 0, CONDITION)

    def _fn_throughout(self, call: Call, compiler: Compiler) -> Value:
        k, fn = self._window(call, compiler)

        def column(t: Any) -> Any:
            # Steps past the episode's end do not count against it: a window cut short by the
            # end of an episode only asks of the decisions that happened.
            c = np.broadcast_to(fn(t), (len(t),))
            return t.window_count(np.logical_not(c), 0, k) == 0

        return Value(column, CONDITION)

    def _fn_becomes(self, call: Call, compiler: Compiler) -> Value:
        self._arity(call, 1, 1)
        fn = compiler.condition(call.args[0]).fn

        def column(t: Any) -> Any:
            c = np.broadcast_to(fn(t), (len(t),))
            # Never at an episode's first decision: there is nothing to have changed from.
            return c & np.logical_not(t.shift(c, -1, True))

        return Value(column, CONDITION)

    def _fn_changed(self, call: Call, compiler: Compiler) -> Value:
        self._arity(call, 1, 1)
        inner = compiler.compile(call.args[0])
        if inner.type == SYMBOL:
            raise ExprError(call.args[0].pos, compiler.not_a(inner, call.args[0], "a value that changes"))
        fn = inner.fn

        def column(t: Any) -> Any:
            x = np.broadcast_to(fn(t), (len(t),))
            prev = t.shift(x, -1, _FILL[inner.type])
            return np.not_equal(x, prev) & ~t.first_mask()

        return Value(column, CONDITION)

    def _fn_in_state(self, call: Call, compiler: Compiler) -> Value:
        self._arity(call, 1, 1)
        arg = call.args[0]
        path = arg.name if isinstance(arg, Text) else compiler.arg_text(call)
        labels = self.members(STATE)
        if self.open_labels:
            return Value(lambda t: np.zeros(len(t), dtype=bool), CONDITION)
        if not labels:
            raise ExprError(call.pos, "in_state() needs a behavior with states (this source has none)")
        hits = [i for i, lab in enumerate(labels) if lab == path or lab.startswith(path + "/")]
        if not hits:
            raise ExprError(
                call.args[0].pos,
                f"no state '{path}'{did_you_mean(path, labels)}; states are: {', '.join(labels)}",
            )
        index = np.array(hits)
        return Value(lambda t: np.isin(t.column("label"), index), CONDITION)


EPISODE_FUNCTIONS = {
    "count": "count(c): decisions of the episode at which c holds",
    "rate": "rate(c): fraction of the episode's decisions at which c holds",
    "any": "any(c): c holds at some decision of the episode",
    "all": "all(c): c holds at every decision of the episode",
    "sum": "sum(x): x added over the episode's decisions",
    "mean": "mean(x): x averaged over the episode's decisions",
    "min": "min(x): smallest x of the episode",
    "max": "max(x): largest x of the episode",
}


class EpisodeScope(RuleScope):
    """Per-episode names: the episode's totals, and aggregates of step expressions."""

    def __init__(self, totals: Sequence[str], steps: StepScope):
        super().__init__(steps.members(ACTION), None if steps.open_labels else steps.members(STATE))
        self.totals = tuple(totals)
        self.steps = steps

    def variable(self, name: str) -> Value | None:
        """An episode total (kills, friendly_kills, episode_return, ...)."""
        if name not in self.totals:
            return None
        return Value(lambda t: t.episode_total(name), NUMBER)

    def names(self) -> list[str]:
        """The totals."""
        return list(self.totals)

    def function_names(self) -> list[str]:
        """The aggregates."""
        return list(EPISODE_FUNCTIONS)

    def elsewhere(self, function: str) -> str | None:
        """Trace operators work on decisions: inside an aggregate."""
        if function in STEP_FUNCTIONS:
            return (
                f"; {function}() works on decisions: put it inside an aggregate, e.g. count({function}(...))"
            )
        return None

    def function(self, call: Call, compiler: Compiler) -> Value | None:
        """An aggregate of a step expression over each episode."""
        if call.name not in EPISODE_FUNCTIONS:
            return None
        if len(call.args) != 1:
            raise ExprError(
                call.pos, f"{EPISODE_FUNCTIONS[call.name]}; takes 1 argument, got {len(call.args)}"
            )
        inner = Compiler(self.steps, compiler.text)
        arg = call.args[0]
        if call.name in ("count", "rate", "any", "all"):
            fn = inner.condition(arg).fn
        else:
            fn = inner.number(arg, f"{call.name}()").fn
        name = call.name

        def column(t: Any) -> Any:
            return t.aggregate(name, np.broadcast_to(fn(t), (len(t),)))

        return Value(column, CONDITION if name in ("any", "all") else NUMBER)


def compile_rule_expr(text: str | bool | float, scope: RuleScope, where: Location) -> Value:
    """Parse and compile one rule expression written at ``where``; OpforError at the bad column."""
    if isinstance(text, bool):
        return _const(text, CONDITION)
    if isinstance(text, int | float):
        raise OpforError(Diagnostic(where, f"expected a condition, got the number {text}"))
    try:
        compiler = Compiler(scope, text)
        node = parse_expr(text)
        return compiler.condition(node)
    except ExprError as exc:
        message = exc.message
        if isinstance(scope, EpisodeScope) and (m := _step_name_in(message, scope)):
            message = (
                f"'{m}' is a per-decision value{did_you_mean(m, scope.totals)}; a per_episode rule "
                f"reads episode totals ({', '.join(scope.totals)}) or aggregates decisions with "
                f"{', '.join(f'{f}(...)' for f in EPISODE_FUNCTIONS)}"
            )
        raise OpforError(
            Diagnostic(where.shifted(exc.pos), f"in rule expression '{shown(text)}': {message}")
        ) from None


def _step_name_in(message: str, scope: EpisodeScope) -> str | None:
    # An unknown name in a per-episode rule that the step scope knows: say how to aggregate it.
    prefix = "unknown name '"
    if not message.startswith(prefix):
        return None
    name = message[len(prefix) :].split("'", 1)[0]
    return name if scope.steps.variable(name) is not None else None
