"""Shared fixtures: paths of the shipped files and a small, fast arena for learning tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior

ROOT = Path(__file__).resolve().parents[1]
FSM_PATH = ROOT / "behaviors" / "killbox_fsm.yaml"
ARENA_PATH = ROOT / "arenas" / "killbox.yaml"


@pytest.fixture
def fsm_path() -> Path:
    """The reference kill-box state machine."""
    return FSM_PATH


@pytest.fixture
def fsm():
    """The reference state machine, compiled for the kill-box vocabulary."""
    return load_behavior(FSM_PATH, VOCABULARY)


@pytest.fixture
def small_arena() -> ArenaConfig:
    """A 40 m arena with 20 soldiers and 200-step episodes, for quick rollouts."""
    from dataclasses import replace

    base = ArenaConfig()
    return replace(
        base,
        size=40.0,
        soldiers=replace(base.soldiers, count=20),
        episode_steps=200,
    )
