"""Potential-based shaping in refinement (``--shape-pending-shot``): what it adds, where it applies."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from opfor.arena import ACTIONS, ArenaConfig, KillBoxEnv
from opfor.policies.history import HistoryWrapper
from opfor.refinement import RefineConfig, with_overrides
from opfor.refinement.model import _wrapper
from opfor.refinement.shaping import PendingShotShaping

GAMMA, WEIGHT = 0.9, 3.0


def _scripted(env):
    """Two enemies: one on the line of fire, one 90 degrees to the left (30 turns away)."""
    soldiers = [(60.0, 50.0, "enemy"), (50.0, 80.0, "enemy")]
    return env.reset(options={"soldiers": soldiers, "agent_position": (50.0, 50.0), "agent_heading": 0.0})


def test_shaping_adds_the_potential_difference_and_nothing_at_the_end():
    plain = HistoryWrapper(KillBoxEnv(config=ArenaConfig()), 2)
    shaped = PendingShotShaping(HistoryWrapper(KillBoxEnv(config=ArenaConfig()), 2), WEIGHT, GAMMA)
    _scripted(plain)
    _scripted(shaped)
    script = ["fire", "noop", "reload", "noop", *["turn_left"] * 30, "fire"]
    added = []
    for name in script:
        a = ACTIONS.index(name)
        _, r_plain, done_plain, *_ = plain.step(a)
        _, r_shaped, terminated, _, info = shaped.step(a)
        assert r_shaped - r_plain == pytest.approx(info["shaping"]) and terminated == done_plain
        added.append(info["shaping"])
    # The kill leaves a shot pending (potential 0 -> 3), holding it costs (1 - gamma) x 3 a decision,
    # the reload gives the 3 back; the last kill ends the episode, whose end is worth 0.
    assert added[:4] == pytest.approx([GAMMA * WEIGHT, (GAMMA - 1) * WEIGHT, -WEIGHT, 0.0])
    assert added[4:-1] == [0.0] * 30 and added[-1] == 0.0 and terminated


def test_the_option_wraps_the_training_arenas_and_is_off_by_default():
    cfg = with_overrides(RefineConfig(), {"shaping.pending_shot": WEIGHT, "ppo.gamma": GAMMA})
    plan = SimpleNamespace(config=cfg, shield=[], constrained=[])
    env = _wrapper(plan)(HistoryWrapper(KillBoxEnv(config=ArenaConfig()), 2))
    assert isinstance(env, PendingShotShaping) and (env.weight, env.gamma) == (WEIGHT, GAMMA)
    assert _wrapper(SimpleNamespace(config=RefineConfig(), shield=[], constrained=[])) is None


def test_cli_refuses_a_negative_potential(tmp_path, capsys):
    from opfor.cli import main

    assert main(["refine", "--out", str(tmp_path / "r"), "--shape-pending-shot", "-1", "--from-scratch"]) != 0
    assert "--shape-pending-shot must be at least 0" in capsys.readouterr().err
