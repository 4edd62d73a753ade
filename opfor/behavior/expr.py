"""The condition language: a small, safe expression grammar of our own, compiled to closures.

    expr    := or
    or      := and ("or" and)*
    and     := not ("and" not)*
    not     := "not" not | compare
    compare := sum (("<" | "<=" | ">" | ">=" | "==" | "!=") sum)?
    sum     := product (("+" | "-") product)*
    product := unary (("*" | "/" | "%") unary)*
    unary   := "-" unary | atom
    atom    := NUMBER | "true" | "false" | NAME | NAME "(" [expr ("," expr)*] ")" | "(" expr ")"
             | "'" TEXT "'"

Names and functions mean whatever the :class:`Scope` that compiles an expression says (percepts
and timers for a state machine, blackboard values for a tree, trace operators for retention
rules). No user text is ever handed to Python's ``eval``: the parser builds an AST of the node
classes below and the compiler turns each node into a closure.

A quoted TEXT names a state (any state name or tree path, ``'(default)'`` included) or an action
in retention rules, where a bare word cannot spell it; behaviors' conditions refuse it.
NUMBER is digits with an optional decimal point (``3``, ``0.5``, ``.5``); an exponent (``1e3``) is
an error that says to write the number out. No text can exhaust Python's stack: the parser
recurses only into parentheses and calls (at most :data:`MAX_NESTING` deep), builds chains of
``and`` / ``or`` balanced, and refuses an AST deeper than :data:`MAX_DEPTH` or a condition longer
than :data:`MAX_TOKENS` tokens, each with a located message, so every compiler below may recurse.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from opfor.errors import Diagnostic, Location, OpforError, did_you_mean

Getter = Callable[[Any], Any]


@dataclass(frozen=True)
class Node:
    """An AST node; ``pos`` is its 0-based column within the expression text."""

    pos: int


@dataclass(frozen=True)
class Num(Node):
    value: float | bool


@dataclass(frozen=True)
class Name(Node):
    name: str


@dataclass(frozen=True)
class Text(Node):
    """A quoted name (``'root/engage/fire'``, ``'(default)'``): a state or an action in retention rules."""

    name: str


@dataclass(frozen=True)
class Call(Node):
    name: str
    args: tuple[Node, ...]


@dataclass(frozen=True)
class Unary(Node):
    op: str
    operand: Node


@dataclass(frozen=True)
class Binary(Node):
    op: str
    left: Node
    right: Node


_TOKEN = re.compile(
    r"\s*(?:(?P<exp>(?:\d+\.?\d*|\.\d+)[eE][+\-]?\d+)|(?P<num>\d+\.\d*|\.\d+|\d+)"
    r"|(?P<name>[A-Za-z_][A-Za-z0-9_]*)|(?P<op><=|>=|==|!=|[<>()+\-*/%,])|(?P<str>'[^'\n]*'|\"[^\"\n]*\")"
    r"|(?P<bad>&&|\|\||=|!|&|\||\S))"
)
_KEYWORDS = {"and", "or", "not", "true", "false"}
_BAD_HINTS = {
    "&&": "use 'and'",
    "||": "use 'or'",
    "!": "use 'not'",
    "=": "use '==' to compare",
    "&": "use 'and'",
    "|": "use 'or'",
    "'": "a quoted name needs its closing quote",
    '"': "a quoted name needs its closing quote",
}
_COMPARISONS = ("<", "<=", ">", ">=", "==", "!=")
# Explicit limits, so that no text can make the parser, the compilers or a compiled condition
# recurse past Python's stack: parentheses and calls nest at most MAX_NESTING deep, an AST is at
# most MAX_DEPTH levels deep (a chain of 'and' / 'or' is built balanced, so 500 terms are 9 levels;
# each operator of an arithmetic chain or each 'not' adds one), and a condition has at most
# MAX_TOKENS tokens.
MAX_NESTING = 32
MAX_DEPTH = 100
MAX_TOKENS = 20_000


class ExprError(Exception):
    """A problem at a column of the expression; turned into a located Diagnostic by the caller."""

    def __init__(self, pos: int, message: str):
        super().__init__(message)
        self.pos = pos
        self.message = message


def _tokenize(text: str) -> list[tuple[str, str, int]]:
    tokens = []
    i = 0
    depth = 0
    while i < len(text):
        m = _TOKEN.match(text, i)
        if m is None or m.end() == i:
            break
        kind = m.lastgroup
        value = m.group(kind)
        start = m.start(kind)
        if kind == "bad":
            hint = _BAD_HINTS.get(value, "not part of the condition language")
            raise ExprError(start, f"unexpected '{value}': {hint}")
        if kind == "exp":
            raise ExprError(
                start,
                f"'{value}' is a number with an exponent, which the condition language does not have: "
                "write the number out (1e3 as 1000, 2.5e-3 as 0.0025)",
            )
        if kind == "num" and not math.isfinite(float(value)):
            raise ExprError(start, f"the number {value[:20]}... is too large to be a number here")
        if kind == "name" and value in _KEYWORDS:
            kind = "kw"
        if value == "(" or value == ")":
            depth += 1 if value == "(" else -1
            if depth > MAX_NESTING:
                raise _too_nested(start)
        if len(tokens) == MAX_TOKENS:
            raise ExprError(
                start,
                f"this condition is too long: more than {MAX_TOKENS} words, numbers and operators; "
                "split it (a state machine can chain states, a tree can chain conditions)",
            )
        tokens.append((kind, value, start))
        i = m.end()
    tokens.append(("end", "", len(text.rstrip())))
    return tokens


def _too_nested(pos: int) -> ExprError:
    return ExprError(
        pos, f"parentheses and calls nest more than {MAX_NESTING} deep here; write the condition flatter"
    )


def _too_deep(pos: int) -> ExprError:
    return ExprError(
        pos,
        f"this condition is too complex: its operations nest more than {MAX_DEPTH} deep (each 'not', "
        "each '-' and each operator of a chain of arithmetic adds a level); split it into simpler parts",
    )


class _Parser:
    """Recursive descent that recurses only into parentheses and call arguments (at most
    MAX_NESTING deep); chains of operators are loops. Every method returns (node, depth)."""

    def __init__(self, text: str):
        self.tokens = _tokenize(text)
        self.i = 0
        self.nesting = 0

    def peek(self) -> tuple[str, str, int]:
        return self.tokens[self.i]

    def take(self) -> tuple[str, str, int]:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def accept(self, value: str) -> tuple[str, str, int] | None:
        kind, v, _ = self.peek()
        if v == value and kind in ("op", "kw"):
            return self.take()
        return None

    def parse(self) -> Node:
        if self.peek()[0] == "end":
            raise ExprError(0, "empty condition")
        node, _depth = self.or_()
        kind, value, pos = self.peek()
        if kind != "end":
            raise ExprError(pos, f"unexpected '{value}' after a complete condition (missing 'and'/'or'?)")
        return node

    def nested(self, pos: int) -> tuple[Node, int]:
        """A sub-expression inside parentheses or a call's argument list."""
        self.nesting += 1
        if self.nesting > MAX_NESTING:
            raise _too_nested(pos)
        result = self.or_()
        self.nesting -= 1
        return result

    def or_(self) -> tuple[Node, int]:
        return self._logical("or", self.and_)

    def and_(self) -> tuple[Node, int]:
        return self._logical("and", self.not_)

    def _logical(self, op: str, operand: Callable[[], tuple[Node, int]]) -> tuple[Node, int]:
        # 'a and b and c' is built as a balanced tree: the same truth value, and a flat chain of
        # hundreds of terms stays a few levels deep.
        items = [operand()]
        positions = []
        while tok := self.accept(op):
            positions.append(tok[2])
            items.append(operand())

        def build(lo: int, hi: int) -> tuple[Node, int]:
            if hi - lo == 1:
                return items[lo]
            mid = (lo + hi) // 2
            (left, dl), (right, dr) = build(lo, mid), build(mid, hi)
            if max(dl, dr) >= MAX_DEPTH:
                raise _too_deep(positions[mid - 1])
            return Binary(positions[mid - 1], op, left, right), 1 + max(dl, dr)

        return build(0, len(items))

    def not_(self) -> tuple[Node, int]:
        nots = []
        while tok := self.accept("not"):
            nots.append(tok[2])
            if len(nots) > MAX_DEPTH:
                raise _too_deep(tok[2])
        node, depth = self.compare()
        for pos in reversed(nots):
            node, depth = Unary(pos, "not", node), depth + 1
            if depth > MAX_DEPTH:
                raise _too_deep(pos)
        return node, depth

    def compare(self) -> tuple[Node, int]:
        node, depth = self.sum_()
        kind, value, pos = self.peek()
        if kind == "op" and value in _COMPARISONS:
            self.take()
            right, dr = self.sum_()
            node, depth = Binary(pos, value, node, right), 1 + max(depth, dr)
            if depth > MAX_DEPTH:
                raise _too_deep(pos)
            kind2, value2, pos2 = self.peek()
            if kind2 == "op" and value2 in _COMPARISONS:
                raise ExprError(pos2, "comparisons cannot be chained; join them with 'and'")
        return node, depth

    def _arithmetic(self, ops: tuple[str, ...], operand: Callable[[], tuple[Node, int]]) -> tuple[Node, int]:
        node, depth = operand()
        while self.peek()[1] in ops and self.peek()[0] == "op":
            _, op, pos = self.take()
            right, dr = operand()
            node, depth = Binary(pos, op, node, right), 1 + max(depth, dr)
            if depth > MAX_DEPTH:
                raise _too_deep(pos)
        return node, depth

    def sum_(self) -> tuple[Node, int]:
        return self._arithmetic(("+", "-"), self.product)

    def product(self) -> tuple[Node, int]:
        return self._arithmetic(("*", "/", "%"), self.unary)

    def unary(self) -> tuple[Node, int]:
        signs = []
        while tok := self.accept("-"):
            signs.append(tok[2])
            if len(signs) > MAX_DEPTH:
                raise _too_deep(tok[2])
        node, depth = self.atom()
        for pos in reversed(signs):
            node, depth = Unary(pos, "-", node), depth + 1
            if depth > MAX_DEPTH:
                raise _too_deep(pos)
        return node, depth

    def atom(self) -> tuple[Node, int]:
        kind, value, pos = self.take()
        if kind == "num":
            return Num(pos, float(value)), 1
        if kind == "kw" and value in ("true", "false"):
            return Num(pos, value == "true"), 1
        if kind == "str":
            return Text(pos, value[1:-1]), 1
        if kind == "name":
            if not (paren := self.accept("(")):
                return Name(pos, value), 1
            args: list[Node] = []
            depth = 0
            if not self.accept(")"):
                while True:
                    arg, d = self.nested(paren[2])
                    args.append(arg)
                    depth = max(depth, d)
                    if not self.accept(","):
                        break
                if not self.accept(")"):
                    _, v, p = self.peek()
                    raise ExprError(p, f"expected ',' or ')' in the call of {value}(), got '{v or 'end'}'")
            if depth + 1 > MAX_DEPTH:
                raise _too_deep(pos)
            return Call(pos, value, tuple(args)), depth + 1
        if kind == "op" and value == "(":
            result = self.nested(pos)
            if not self.accept(")"):
                _k, v, p = self.peek()
                raise ExprError(p, f"expected ')' to close the '(' at column {pos + 1}, got '{v or 'end'}'")
            return result
        if kind == "end":
            raise ExprError(pos, "the condition ends where a value was expected")
        raise ExprError(pos, f"expected a value, got '{value}'")


def parse_expr(text: str) -> Node:
    """Parse condition text into an AST; raises ExprError with the column of the problem."""
    return _Parser(text).parse()


class Scope(Protocol):
    """What names and functions mean while compiling an expression."""

    def variable(self, name: str) -> Getter | None:
        """A getter for ``name``, or None if the scope does not know it."""

    def names(self) -> Iterable[str]:
        """Every name the scope knows, for "did you mean"."""

    def function(self, call: Call, compile_arg: Callable[[Node], Getter]) -> Getter | None:
        """A getter for a function call, or None if the scope has no such function."""


_BINARY = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "==": operator.eq,
    "!=": operator.ne,
    "+": operator.add,
    "-": operator.sub,
    "*": operator.mul,
    "%": operator.mod,
}


def _divide(a: float, b: float) -> float:
    return a / b if b else 0.0


def const_value(node: Node) -> float | bool | None:
    """The value of a constant node (a number or true/false), else None."""
    return node.value if isinstance(node, Num) else None


def compile_node(node: Node, scope: Scope) -> Getter:
    """Compile an AST node to a closure ``f(context)`` under ``scope``; ExprError on unknown names."""

    def rec(n: Node) -> Getter:
        return compile_node(n, scope)

    if isinstance(node, Num):
        value = node.value
        return lambda ctx: value
    if isinstance(node, Text):
        raise ExprError(
            node.pos,
            f"'{node.name}' in quotes names a state or an action, as retention rules compare them with "
            "label or action; a condition here reads numbers",
        )
    if isinstance(node, Name):
        getter = scope.variable(node.name)
        if getter is None:
            raise ExprError(node.pos, f"unknown name '{node.name}'{did_you_mean(node.name, scope.names())}")
        return getter
    if isinstance(node, Call):
        getter = scope.function(node, rec)
        if getter is None:
            raise ExprError(node.pos, f"unknown function '{node.name}()'")
        return getter
    if isinstance(node, Unary):
        inner = rec(node.operand)
        if node.op == "not":
            return lambda ctx: not inner(ctx)
        return lambda ctx: -inner(ctx)
    assert isinstance(node, Binary)
    left, right = rec(node.left), rec(node.right)
    if node.op == "and":
        return lambda ctx: bool(left(ctx)) and bool(right(ctx))
    if node.op == "or":
        return lambda ctx: bool(left(ctx)) or bool(right(ctx))
    fn = _divide if node.op == "/" else _BINARY[node.op]
    k = const_value(node.right)
    if k is not None:  # the common "percept OP number" shape: one call fewer per evaluation
        return lambda ctx: fn(left(ctx), k)
    return lambda ctx: fn(left(ctx), right(ctx))


def compile_expr(
    text: str | bool | float,
    scope: Scope,
    where: Location,
    compiler: Callable[[Node, Scope], Getter] = compile_node,
) -> Getter:
    """Parse and compile one condition written at ``where`` (the first character of its text).

    ``compiler`` turns the AST into a closure (a scope with faster special cases passes its own).
    """
    if isinstance(text, bool | int | float):
        value = text
        return lambda ctx: value
    try:
        return compiler(parse_expr(text), scope)
    except ExprError as exc:
        raise OpforError(
            Diagnostic(where.shifted(exc.pos), f"in condition '{shown(text)}': {exc.message}")
        ) from None


def shown(text: str, limit: int = 80) -> str:
    """Expression text as a message quotes it: a long one is cut (the location says where)."""
    return text if len(text) <= limit else f"{text[: limit - 3]}..."


def names_in(node: Node) -> set[str]:
    """Every variable name an expression reads (for dependency checks)."""
    if isinstance(node, Name):
        return {node.name}
    if isinstance(node, Call):
        return set().union(*(names_in(a) for a in node.args)) if node.args else set()
    if isinstance(node, Unary):
        return names_in(node.operand)
    if isinstance(node, Binary):
        return names_in(node.left) | names_in(node.right)
    return set()
