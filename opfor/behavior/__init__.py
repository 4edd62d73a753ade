"""Authoring: behaviors written in YAML (state machines, behavior trees), compiled for fast rollouts.

``load_behavior(path, vocabulary)`` reads any behavior file; its top-level ``kind:`` picks the
format (``state_machine`` when absent). Every problem is reported as ``FILE:LINE:COL: error:``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from opfor.behavior.base import Behavior, ConditionScope, Vocabulary
from opfor.behavior.fsm import StateMachine, build_state_machine
from opfor.behavior.tree import BehaviorTree, build_behavior_tree
from opfor.errors import Diagnostic, Diagnostics, OpforError, did_you_mean
from opfor.yamlio import YMap, check_mapping, load_yaml_text, read_text

Builder = Callable[[YMap, str, str, Vocabulary, Diagnostics], Behavior | None]

# kind -> builder; the behavior-tree module adds its own entry.
BUILDERS: dict[str, Builder] = {
    "state_machine": build_state_machine,
    "behavior_tree": build_behavior_tree,
}


def load_behavior(
    path: str | Path, vocabulary: Vocabulary, warnings: list[Diagnostic] | None = None
) -> Behavior:
    """Read, validate and compile a behavior file; raises OpforError with every problem found.

    Warnings (e.g. unreachable states) are appended to ``warnings`` when a list is given.
    """
    path = str(path)
    text = read_text(path, "behavior file")
    return build_behavior(
        check_mapping(load_yaml_text(text, path), path, "behavior file"), path, text, vocabulary, warnings
    )


def build_behavior(
    node: YMap, path: str, text: str, vocabulary: Vocabulary, warnings: list[Diagnostic] | None = None
) -> Behavior:
    """:func:`load_behavior` for a file already read and parsed (``node``, from ``text``)."""
    diags = Diagnostics()
    kind = node.get("kind", "state_machine")
    builder = BUILDERS.get(kind) if isinstance(kind, str) else None
    if builder is None:
        raise OpforError(
            Diagnostic(
                node.value_loc("kind"),
                f"unknown kind '{kind}'{did_you_mean(str(kind), BUILDERS)}; kinds are: {', '.join(BUILDERS)}",
            )
        )
    behavior = builder(node, path, text, vocabulary, diags)
    diags.raise_if_errors()
    if warnings is not None:
        warnings.extend(diags.warnings)
    assert behavior is not None
    return behavior


__all__ = [
    "BUILDERS",
    "Behavior",
    "BehaviorTree",
    "ConditionScope",
    "StateMachine",
    "Vocabulary",
    "build_behavior",
    "load_behavior",
]
