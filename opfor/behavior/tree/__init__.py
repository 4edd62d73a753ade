"""Behavior trees in YAML (``kind: behavior_tree``), compiled to small node objects for fast ticks.

py_trees' semantics and names (SUCCESS / FAILURE / RUNNING; sequence and selector with or without
memory; parallel with a success policy; inverter, repeat, retry, timeout, force success/failure,
plus cooldown), adapted to an arena that takes exactly one action per decision: see
:mod:`opfor.behavior.tree.nodes` for the tick rules, :mod:`opfor.behavior.tree.build` for the
YAML, and ``docs/behavior-trees.md`` for both with a tick-by-tick example.
"""

from opfor.behavior.tree.behavior import DEFAULT_LABEL, BehaviorTree
from opfor.behavior.tree.build import KIND, build_behavior_tree, check_library, is_library
from opfor.behavior.tree.nodes import FAILURE, INVALID, RUNNING, STATUS_NAMES, SUCCESS

__all__ = [
    "DEFAULT_LABEL",
    "FAILURE",
    "INVALID",
    "KIND",
    "RUNNING",
    "STATUS_NAMES",
    "SUCCESS",
    "BehaviorTree",
    "build_behavior_tree",
    "check_library",
    "is_library",
]
