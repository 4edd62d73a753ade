"""The names a tree's conditions read, and conditions compiled for their truth value alone.

:class:`TreeScope` is the condition language's :class:`~opfor.behavior.expr.Scope` for trees: a
percept is read from the decision's percept list (the ``ctx`` every node is ticked with, used
as it comes, never copied), a blackboard name, ``tick`` or ``elapsed`` from the tree's own
``state`` list, which the closures hold.

A tree tests a condition at almost every node of every tick, and only asks whether it holds.
So :func:`compile_truth` lets ``and`` / ``or`` / ``not`` return truthy operands instead of
``bool(...)`` copies, reads a percept as ``ctx[i]`` inside the one closure instead of through a
getter, and makes a name compared with a constant one closure. Everything else (arithmetic,
compares of two expressions) is :func:`opfor.behavior.expr.compile_node`'s, and the language and
its errors are the same: a condition means exactly what it means in a state machine.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterable

from opfor.behavior.expr import (
    Binary,
    Call,
    Getter,
    Name,
    Node,
    Num,
    Unary,
    compile_expr,
    compile_node,
)
from opfor.errors import Location


class TreeScope:
    """Percepts from ``ctx`` by index; state names (blackboard, tick, elapsed) from ``state``."""

    def __init__(self, percepts: Iterable[str], slots: dict[str, int], state: list):
        self.percepts = {name: i for i, name in enumerate(percepts)}
        self.slots = dict(slots)
        self.state = state

    def variable(self, name: str) -> Getter | None:
        """A getter for a percept or a state name."""
        if name in self.percepts:
            return operator.itemgetter(self.percepts[name])
        if name in self.slots:
            state, k = self.state, self.slots[name]
            return lambda ctx: state[k]
        return None

    def names(self) -> list[str]:
        """Every readable name."""
        return [*self.percepts, *self.slots]

    def function(self, call: Call, compile_arg: Callable[[Node], Getter]) -> Getter | None:
        """Tree conditions have no functions."""
        return None


# name OP constant, the commonest compare ("elapsed >= 24", "ammo < 3"), as one closure each:
# for a percept (read from ctx) and for a state name (read from the state list).
_OPS = ("<", "<=", ">", ">=", "==", "!=")
_PERCEPT_COMPARE = {
    "<": lambda i, k: lambda ctx: ctx[i] < k,
    "<=": lambda i, k: lambda ctx: ctx[i] <= k,
    ">": lambda i, k: lambda ctx: ctx[i] > k,
    ">=": lambda i, k: lambda ctx: ctx[i] >= k,
    "==": lambda i, k: lambda ctx: ctx[i] == k,
    "!=": lambda i, k: lambda ctx: ctx[i] != k,
}
_STATE_COMPARE = {
    "<": lambda s, i, k: lambda ctx: s[i] < k,
    "<=": lambda s, i, k: lambda ctx: s[i] <= k,
    ">": lambda s, i, k: lambda ctx: s[i] > k,
    ">=": lambda s, i, k: lambda ctx: s[i] >= k,
    "==": lambda s, i, k: lambda ctx: s[i] == k,
    "!=": lambda s, i, k: lambda ctx: s[i] != k,
}
# and / or over two operands, each a percept index (read inline) or a getter: four shapes each.
_ANDS = (
    lambda a, b: lambda ctx: ctx[a] and ctx[b],
    lambda a, g: lambda ctx: ctx[a] and g(ctx),
    lambda f, b: lambda ctx: f(ctx) and ctx[b],
    lambda f, g: lambda ctx: f(ctx) and g(ctx),
)
_ORS = (
    lambda a, b: lambda ctx: ctx[a] or ctx[b],
    lambda a, g: lambda ctx: ctx[a] or g(ctx),
    lambda f, b: lambda ctx: f(ctx) or ctx[b],
    lambda f, g: lambda ctx: f(ctx) or g(ctx),
)
_NOTS = (lambda i: lambda ctx: not ctx[i], lambda g: lambda ctx: not g(ctx))


def _operand(node: Node, scope: TreeScope) -> tuple[int, object]:
    """``(0, index)`` for a percept, else ``(1, truth getter)``."""
    if isinstance(node, Name) and node.name in scope.percepts:
        return 0, scope.percepts[node.name]
    return 1, _truth(node, scope)


def _truth(node: Node, scope: TreeScope) -> Getter:
    if isinstance(node, Binary) and node.op in ("and", "or"):
        left_shape, left = _operand(node.left, scope)
        right_shape, right = _operand(node.right, scope)
        return (_ANDS if node.op == "and" else _ORS)[2 * left_shape + right_shape](left, right)
    if isinstance(node, Unary) and node.op == "not":
        shape, inner = _operand(node.operand, scope)
        return _NOTS[shape](inner)
    if (
        isinstance(node, Binary)
        and node.op in _OPS
        and isinstance(node.left, Name)
        and isinstance(node.right, Num)
    ):
        name, k = node.left.name, node.right.value
        if name in scope.percepts:
            return _PERCEPT_COMPARE[node.op](scope.percepts[name], k)
        if name in scope.slots:
            return _STATE_COMPARE[node.op](scope.state, scope.slots[name], k)
    return compile_node(node, scope)


def compile_truth(text: str | bool | float, scope: TreeScope, where: Location) -> Getter:
    """Compile a condition written at ``where`` into a closure whose result is only tested for truth."""
    return compile_expr(text, scope, where, compiler=_truth)
