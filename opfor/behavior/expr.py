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

Names and functions mean whatever the :class:`Scope` that compiles an expression says (percepts
and timers for a state machine, blackboard values for a tree, trace operators for retention
rules). No user text is ever handed to Python's ``eval``: the parser builds an AST of the node
classes below and the compiler turns each node into a closure.
"""

from __future__ import annotations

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
    r"\s*(?:(?P<num>\d+\.\d*|\.\d+|\d+)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)|(?P<op><=|>=|==|!=|[<>()+\-*/%,])"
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
}


class ExprError(Exception):
    """A problem at a column of the expression; turned into a located Diagnostic by the caller."""

    def __init__(self, pos: int, message: str):
        super().__init__(message)
        self.pos = pos
        self.message = message


def _tokenize(text: str) -> list[tuple[str, str, int]]:
    tokens = []
    i = 0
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
        if kind == "name" and value in _KEYWORDS:
            kind = "kw"
        tokens.append((kind, value, start))
        i = m.end()
    tokens.append(("end", "", len(text.rstrip())))
    return tokens


class _Parser:
    def __init__(self, text: str):
        self.tokens = _tokenize(text)
        self.i = 0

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
        node = self.or_()
        kind, value, pos = self.peek()
        if kind != "end":
            raise ExprError(pos, f"unexpected '{value}' after a complete condition (missing 'and'/'or'?)")
        return node

    def or_(self) -> Node:
        node = self.and_()
        while tok := self.accept("or"):
            node = Binary(tok[2], "or", node, self.and_())
        return node

    def and_(self) -> Node:
        node = self.not_()
        while tok := self.accept("and"):
            node = Binary(tok[2], "and", node, self.not_())
        return node

    def not_(self) -> Node:
        if tok := self.accept("not"):
            return Unary(tok[2], "not", self.not_())
        return self.compare()

    def compare(self) -> Node:
        node = self.sum_()
        kind, value, pos = self.peek()
        if kind == "op" and value in ("<", "<=", ">", ">=", "==", "!="):
            self.take()
            node = Binary(pos, value, node, self.sum_())
            kind2, value2, pos2 = self.peek()
            if kind2 == "op" and value2 in ("<", "<=", ">", ">=", "==", "!="):
                raise ExprError(pos2, "comparisons cannot be chained; join them with 'and'")
        return node

    def sum_(self) -> Node:
        node = self.product()
        while self.peek()[1] in ("+", "-") and self.peek()[0] == "op":
            _, op, pos = self.take()
            node = Binary(pos, op, node, self.product())
        return node

    def product(self) -> Node:
        node = self.unary()
        while self.peek()[1] in ("*", "/", "%") and self.peek()[0] == "op":
            _, op, pos = self.take()
            node = Binary(pos, op, node, self.unary())
        return node

    def unary(self) -> Node:
        if tok := self.accept("-"):
            return Unary(tok[2], "-", self.unary())
        return self.atom()

    def atom(self) -> Node:
        kind, value, pos = self.take()
        if kind == "num":
            return Num(pos, float(value))
        if kind == "kw" and value in ("true", "false"):
            return Num(pos, value == "true")
        if kind == "name":
            if self.accept("("):
                args: list[Node] = []
                if not self.accept(")"):
                    args.append(self.or_())
                    while self.accept(","):
                        args.append(self.or_())
                    if not self.accept(")"):
                        _, v, p = self.peek()
                        raise ExprError(
                            p, f"expected ',' or ')' in the call of {value}(), got '{v or 'end'}'"
                        )
                return Call(pos, value, tuple(args))
            return Name(pos, value)
        if kind == "op" and value == "(":
            node = self.or_()
            if not self.accept(")"):
                _k, v, p = self.peek()
                raise ExprError(p, f"expected ')' to close the '(' at column {pos + 1}, got '{v or 'end'}'")
            return node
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
            Diagnostic(where.shifted(exc.pos), f"in condition '{text}': {exc.message}")
        ) from None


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
