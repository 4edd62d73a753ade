"""The condition language: precedence, values, and errors that point at the right column."""

from __future__ import annotations

import pytest

from opfor.behavior import ConditionScope, Vocabulary
from opfor.behavior.expr import ExprError, compile_expr, parse_expr
from opfor.errors import Location, OpforError

VOCAB = Vocabulary(percepts=("a", "b", "ammo"), actions=("noop",))
SCOPE = ConditionScope(VOCAB, ("time_in_state",))


def value(text: str, a=0.0, b=0.0, ammo=0.0, tis=0):
    return compile_expr(text, SCOPE, Location("f.yaml", 3, 10))([a, b, ammo, tis])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("a", True),
        ("not a", False),
        ("a and b", False),
        ("a or b", True),
        ("not a or b", False),  # not binds tighter than or
        ("a or b and false", True),  # and binds tighter than or
        ("(a or b) and false", False),
        ("ammo > 3", True),
        ("ammo >= 5 and ammo <= 5", True),
        ("ammo == 5", True),
        ("ammo != 5", False),
        ("ammo - 2 * 2 == 1", True),
        ("-ammo < 0", True),
        ("ammo / 0 == 0", True),
        ("ammo % 2 == 1", True),
        ("time_in_state >= 4", True),
        ("true", True),
        ("1.5 < ammo", True),
    ],
)
def test_values(text, expected):
    assert bool(value(text, a=1.0, b=0.0, ammo=5.0, tis=4)) is expected


def test_yaml_booleans_are_constant_conditions():
    assert compile_expr(True, SCOPE, Location("f"))([]) is True


@pytest.mark.parametrize(
    ("text", "col", "message"),
    [
        ("", 0, "empty condition"),
        ("a and", 5, "ends where a value was expected"),
        ("a && b", 2, "use 'and'"),
        ("ammo = 3", 5, "use '=='"),
        ("(a or b", 7, "expected ')'"),
        ("a b", 2, "missing 'and'/'or'"),
        ("1 < ammo < 3", 9, "cannot be chained"),
        ("enemy", 0, "unknown name 'enemy'"),
        ("amo > 1", 0, "did you mean 'ammo'"),
        ("foo(a)", 0, "unknown function"),
        ("a $ b", 2, "unexpected '$'"),
    ],
)
def test_errors_name_the_column(text, col, message):
    with pytest.raises(OpforError) as info:
        compile_expr(text, SCOPE, Location("f.yaml", 3, 10))
    d = info.value.diagnostics[0]
    assert message in d.message
    assert (d.location.line, d.location.col) == (3, 10 + col)
    assert str(d).startswith(f"f.yaml:3:{10 + col}: error:")


def test_parse_builds_calls_for_scopes_that_define_functions():
    node = parse_expr("within(3, a) and prev(ammo) > 1")
    assert type(node).__name__ == "Binary"
    with pytest.raises(ExprError, match="expected ',' or '\\)'"):
        parse_expr("within(3 a)")
