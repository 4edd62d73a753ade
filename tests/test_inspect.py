"""Inspection in rerun: the .rrd read back with rerun's own reader holds what the episode did."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior
from opfor.cli import main
from opfor.errors import OpforError
from opfor.evaluate import BehaviorAgent, rollout
from opfor.inspect import frame_stride, inspect_sources
from opfor.inspect.sources import ReplayAgent

# Fires in bursts, reloads, turns and walks: kills, friendly kills, misses, dry fires and reloads
# within 100 steps of the small arena.
SPRAY = """
kind: state_machine
name: spray
initial: shoot
states:
  shoot:
    action: fire
    transitions:
      - to: reload
        when: time_in_state >= 12
  reload:
    action: reload
    transitions:
      - to: turn
        when: time_in_state >= 1
  turn:
    action: turn_left
    transitions:
      - to: walk
        when: time_in_state >= 4
  walk:
    action: forward
    transitions:
      - to: shoot
        when: time_in_state >= 6
"""
# Walks straight into a wall.
RUSH = """
kind: state_machine
name: rush
initial: go
states:
  go:
    action: forward
"""


@pytest.fixture(autouse=True)
def strict_rerun():
    """Any rerun warning (a malformed archetype, a bad blueprint field) fails the test."""
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


@pytest.fixture
def arena(small_arena) -> ArenaConfig:
    """The small arena with 100-step episodes."""
    return replace(small_arena, episode_steps=100)


@pytest.fixture
def spray_path(tmp_path) -> Path:
    p = tmp_path / "spray.yaml"
    p.write_text(SPRAY)
    return p


@pytest.fixture
def rush_path(tmp_path) -> Path:
    p = tmp_path / "rush.yaml"
    p.write_text(RUSH)
    return p


def read_rrd(path: Path) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    """The recording through rerun's RrdReader: per entity, its rows on the step timeline in order
    (``{"step": n, column: value}``) and its static components (``{column: value}``)."""
    reader = rr.chunk.RrdReader(path)
    assert reader.blueprints(), "the recording carries no blueprint"
    rows: dict[str, list[dict]] = defaultdict(list)
    static: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if not n.startswith("rerun.")}
        if chunk.is_static:
            static[chunk.entity_path].update({k: v[-1] for k, v in cols.items()})
            continue
        steps = cols.pop("step")
        for i in range(batch.num_rows):
            rows[chunk.entity_path].append({"step": steps[i], **{k: v[i] for k, v in cols.items()}})
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: r["step"])
    return rows, static


def latest(rows: list[dict], column: str, step: int):
    """The value of ``column`` in effect at ``step`` (latest-at, as the viewer shows it)."""
    value = None
    for r in rows:
        if r["step"] > step:
            break
        if r.get(column) is not None:
            value = r[column]
    return value


def texts(rows: list[dict], prefix: str) -> list[tuple[int, str]]:
    return [(r["step"], r["TextLog:text"][0]) for r in rows if r["TextLog:text"][0].startswith(prefix)]


def test_behavior_recording_holds_the_episodes(spray_path, arena, tmp_path):
    out = tmp_path / "spray.rrd"
    done = inspect_sources(spray_path, arena=arena, episodes=2, seed=5, out=out)
    expected = rollout(BehaviorAgent(load_behavior(spray_path, VOCABULARY)), arena, 2, seed=5)
    assert done.results == [expected], "inspection plays exactly what opfor run plays"
    assert out.is_file() and not out.with_name(out.name + ".tmp").exists()

    rows, static = read_rrd(out)
    assert {"/a/arena", "/a/arena/walls"} <= set(static) and "/a/arena/walls" not in rows
    assert static["/a/behavior/state"]["StateConfiguration:values"] == ["shoot", "reload", "turn", "walk"]
    for entity in (
        "/a/arena/agent",
        "/a/arena/heading",
        "/a/arena/rays",
        "/a/arena/shot",
        "/a/arena/shot/hit",
        "/a/arena/soldiers/enemy",
        "/a/arena/soldiers/friendly",
        "/a/arena/soldiers/dead",
        "/a/arena/trail/e0/0",
        "/a/arena/trail/e1/0",
        "/a/plots/reward",
        "/a/plots/return",
        "/a/plots/ammo",
        "/a/events",
        "/a/behavior/state",
        "/a/behavior/action",
    ):
        assert entity in rows, entity
    assert not any(e.startswith("/b") or e.startswith("/a/policy") for e in [*rows, *static])

    stride = frame_stride(arena)
    agent_steps = [r["step"] for r in rows["/a/arena/agent"]]
    # One frame per decision plus the frame where the episode ended, each episode in its own slot.
    assert agent_steps == [k * stride + t for k, r in enumerate(expected) for t in range(r.steps + 1)]
    assert all(len(r["LineStrips2D:strips"]) == arena.sensor.rays for r in rows["/a/arena/rays"])
    returns = [r["Scalars:scalars"][0] for r in rows["/a/plots/return"]]
    ends = np.cumsum([r.steps for r in expected]) - 1
    assert [returns[i] for i in ends] == pytest.approx([r.episode_return for r in expected])

    events = rows["/a/events"]
    for k, r in enumerate(expected):
        in_ep = [e for e in events if k * stride <= e["step"] < (k + 1) * stride]
        assert len(texts(in_ep, "kill:")) == r.kills
        assert len(texts(in_ep, "friendly kill:")) == r.friendly_kills
        assert len(texts(in_ep, "miss:")) == r.misses
        assert len(texts(in_ep, "dry fire:")) == r.dry_fires
        assert len(texts(in_ep, "reload")) == r.reloads
        assert [s for s, _ in texts(in_ep, "episode end:")] == [k * stride + r.steps]
    assert sum(r.kills + r.friendly_kills for r in expected) >= 2, "the test needs kills to check"

    # Killed soldiers disappear from the living at the frame of the shot and stay gone.
    enemy, friendly = rows["/a/arena/soldiers/enemy"], rows["/a/arena/soldiers/friendly"]
    for step, text in texts(events, "kill:") + texts(events, "friendly kill:"):
        side = friendly if text.startswith("friendly") else enemy
        x, y = (float(v) for v in text.split("(")[1].split(")")[0].split(","))
        before, after = latest(side, "Points2D:positions", step - 1), latest(side, "Points2D:positions", step)
        assert len(after) == len(before) - 1
        gone = [p for p in before if p not in after]
        assert len(gone) == 1 and gone[0] == pytest.approx([x, y], abs=0.06)
        end = (step // stride) * stride + expected[step // stride].steps
        assert not any(np.allclose(p, gone[0]) for p in latest(side, "Points2D:positions", end))
        shot_end = latest(rows["/a/arena/shot/hit"], "Points2D:positions", step)[0]
        assert np.hypot(shot_end[0] - x, shot_end[1] - y) <= arena.soldiers.radius + 0.06
    # The next episode starts with every soldier alive again.
    start = latest(enemy, "Points2D:positions", stride)
    assert len(start) + len(latest(friendly, "Points2D:positions", stride)) == arena.soldiers.count

    labels = {s for r in rows["/a/behavior/state"] for s in r.get("StateChange:state") or []}
    assert labels - {""} == {"shoot", "reload", "turn", "walk"}


def test_compare_puts_two_sources_side_by_side(fsm_path, rush_path, arena, tmp_path):
    out = tmp_path / "cmp.rrd"
    assert main(["inspect", str(fsm_path), "--compare", str(rush_path), "--out", str(out), "--seed", "2",
                 "--arena", str(_arena_file(tmp_path, arena))]) == 0  # fmt: skip
    rows, static = read_rrd(out)
    for prefix in ("/a", "/b"):
        assert {
            f"{prefix}/arena/agent",
            f"{prefix}/arena/rays",
            f"{prefix}/events",
            f"{prefix}/plots/return",
        } <= set(rows)
    # Same seed, same arena: both start among the same soldiers, at the same pose.
    for side in ("enemy", "friendly"):
        a = latest(rows[f"/a/arena/soldiers/{side}"], "Points2D:positions", 0)
        b = latest(rows[f"/b/arena/soldiers/{side}"], "Points2D:positions", 0)
        assert a == b and len(a) == 10
    assert rows["/a/arena/agent"][0]["Points2D:positions"] == rows["/b/arena/agent"][0]["Points2D:positions"]
    assert static["/a/plots/return"]["SeriesLines:names"] == ["killbox return"]
    assert static["/b/plots/return"]["SeriesLines:names"] == ["rush return"]
    assert static["/a/plots/return"]["SeriesLines:colors"] != static["/b/plots/return"]["SeriesLines:colors"]
    assert texts(rows["/b/events"], "wall hit:"), "rush walks into a wall"
    assert not texts(rows["/a/events"], "wall hit:")


def _arena_file(tmp_path: Path, arena: ArenaConfig) -> Path:
    p = tmp_path / "arena.yaml"
    p.write_text(
        textwrap.dedent(f"""\
        kind: arena
        size: {arena.size}
        soldiers:
          count: {arena.soldiers.count}
        episode_steps: {arena.episode_steps}
        """)
    )
    return p


def test_dataset_replay_matches_the_recording(fsm_path, arena, tmp_path):
    from opfor.data import load_dataset, record_dataset

    ds_path = record_dataset(
        fsm_path, tmp_path / "ds", arena=arena, steps=300, seed=3, progress=False, test_fraction=0.0
    )
    out = tmp_path / "ds.rrd"
    done = inspect_sources(ds_path, episode=1, episodes=2, out=out)
    ds = load_dataset(ds_path)
    for r in done.results[0]:
        cols = ds.episode(r.episode)
        assert r.steps == len(cols["actions"]) and r.episode_return == pytest.approx(
            float(cols["rewards"].sum())
        )
    rows, _ = read_rrd(out)
    stored = ds.episode(1)
    actions = [s for r in rows["/a/behavior/action"] for s in r.get("StateChange:state") or []]
    changes = [a for i, a in enumerate(stored["actions"]) if i == 0 or a != stored["actions"][i - 1]]
    assert actions[: len(changes)] == [VOCABULARY.actions[a] for a in changes]
    kills = texts([e for e in rows["/a/events"] if e["step"] < frame_stride(arena)], "kill:")
    assert len(kills) == int(np.sum(stored["events"] & 1)) > 0

    # A recording that does not match its re-simulation is refused, naming the step.
    replay = ReplayAgent({**stored, "obs": stored["obs"].copy()}, None, 1)
    replay.obs[3, 0] += 0.5
    for t in range(3):
        replay.act(stored["obs"][t], [])
    with pytest.raises(OpforError, match="step 3: the re-simulated observation differs"):
        replay.act(stored["obs"][3], [])
    # The dataset fixes the seed and the episodes on offer.
    with pytest.raises(OpforError, match="recorded with seed 3"):
        inspect_sources(ds_path, seed=4, out=out)
    with pytest.raises(OpforError, match="holds episodes 0 to 2"):
        inspect_sources(ds_path, episode=2, episodes=2, out=out)


def test_policy_logs_action_probabilities(arena, tmp_path):
    import torch
    from gymnasium import spaces

    from opfor.policies import PolicyConfig, build_policy, observation_space, save_run

    torch.manual_seed(0)
    policy = build_policy(
        PolicyConfig(kind="mlp-fs", hidden=16, layers=1, head_hidden=8),
        observation_space(arena),
        spaces.Discrete(len(VOCABULARY.actions)),
    )
    save_run(tmp_path / "run", policy, arena, config={}, metrics={})
    out = tmp_path / "policy.rrd"
    done = inspect_sources(tmp_path / "run", out=out, seed=1)
    rows, static = read_rrd(out)
    steps = done.results[0][0].steps
    bars = rows["/a/policy/action_probs"]
    probs = np.array([r["Scalars:scalars"] for r in rows["/a/policy/probs"]])
    assert len(bars) == steps == len(probs)
    assert probs.shape == (steps, len(VOCABULARY.actions)) and np.allclose(probs.sum(axis=1), 1.0)
    # Deterministic: the logged action is the most probable one.
    taken = [
        (r["step"], r["StateChange:state"][0]) for r in rows["/a/behavior/action"] if r["step"] is not None
    ]
    for step, action in taken:
        if action:
            assert VOCABULARY.actions[int(np.argmax(probs[step]))] == action
    assert "/a/behavior/state" not in rows
    assert static["/a/policy/probs"]["SeriesLines:names"] == list(VOCABULARY.actions)


def test_cli_refuses_bad_input_with_a_message(fsm_path, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    cases = [
        (["inspect", str(fsm_path), "--spawn"], "--spawn: "),
        (["inspect", str(tmp_path / "nope.yaml")], "no such file or directory"),
        (["inspect", str(fsm_path), "--out", str(tmp_path / "x.txt")], "written as an .rrd file"),
        (
            ["inspect", str(fsm_path), "--episode", "2", "--out", str(tmp_path / "x.rrd")],
            "no source is a dataset",
        ),
        (["inspect", str(fsm_path), "--episodes", "0", "--out", str(tmp_path / "x.rrd")], "at least 1"),
        (["inspect", str(tmp_path)], "not a behavior file, a policy run"),
    ]
    for argv, message in cases:
        assert main(argv) == 1, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    assert not list(tmp_path.glob("*.rrd*"))


def test_rollout_without_inspection_never_loads_rerun(fsm_path):
    code = textwrap.dedent(f"""\
        import sys
        from opfor.arena import ArenaConfig, VOCABULARY
        from opfor.behavior import load_behavior
        from opfor.evaluate import BehaviorAgent, rollout
        rollout(BehaviorAgent(load_behavior({str(fsm_path)!r}, VOCABULARY)), ArenaConfig(episode_steps=50), 1)
        assert "rerun" not in sys.modules, "stepping loaded rerun"
        """)
    subprocess.run([sys.executable, "-c", code], check=True)


def test_record_rerun_logs_the_first_episodes(fsm_path, arena, tmp_path, capsys):
    arena_file = _arena_file(tmp_path, arena)
    out = tmp_path / "first.rrd"
    argv = [
        "record",
        str(fsm_path),
        "--out",
        str(tmp_path / "ds"),
        "--arena",
        str(arena_file),
        "--steps",
        "300",
    ]
    assert main([*argv, "--workers", "1", "--no-progress", "--rerun", str(out), "--rerun-episodes", "2"]) == 0
    rows, _ = read_rrd(out)
    assert [s for s, _ in texts(rows["/a/events"], "episode end:")] == [100, 100 + frame_stride(arena)]
    assert "the first 2 episodes, replayed and checked" in capsys.readouterr().out
    # Bad options are refused before anything is recorded.
    bad = tmp_path / "never"
    assert main(["record", str(fsm_path), "--out", str(bad), "--rerun", str(tmp_path / "x.txt")]) == 1
    assert (
        main(["record", str(fsm_path), "--out", str(bad), "--rerun", str(out), "--rerun-episodes", "0"]) == 1
    )
    assert not bad.exists()
