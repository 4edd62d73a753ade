"""The commands a designer types first: opfor validate, run and show."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from opfor.cli import main

ROOT = Path(__file__).resolve().parents[1]
FSM = str(ROOT / "behaviors" / "killbox_fsm.yaml")
ARENA = str(ROOT / "arenas" / "killbox.yaml")


def test_validate_ok(capsys):
    assert main(["validate", FSM, ARENA]) == 0
    out = capsys.readouterr().out
    assert "killbox_fsm.yaml: ok (state machine 'killbox'" in out and "killbox.yaml: ok (arena)" in out


def test_validate_reports_every_bad_file_and_exits_1(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("initial: a\nstates:\n  a:\n    action: fier\n")
    arena = tmp_path / "arena.yaml"
    arena.write_text("kind: arena\nsize: 100\nsoldiers:\n  cuont: 3\nsensor: {rays: 10}\n")
    assert main(["validate", str(bad), FSM, str(arena)]) == 1
    err = capsys.readouterr().err
    assert f"{bad}:4:13: error: unknown action 'fier' (did you mean 'fire'?)" in err
    assert f"{arena}:4:3: error: unknown key 'soldiers.cuont' (did you mean 'count'?)" in err
    assert "sensor.rays must be odd" in err
    assert "2 of 3 files have errors" in err


def test_validate_checks_experiment_files_and_names_every_kind(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)  # experiment files name their behavior relative to the repository
    assert main(["validate", "tools/experiments/cpu.yaml", "tools/experiments/gpt2.yaml"]) == 0
    out = capsys.readouterr().out
    assert "cpu.yaml: ok (compare, 6 methods x 5 seeds)" in out
    assert "gpt2.yaml: ok (sweep, 13 parameters)" in out
    broken = tmp_path / "cmp.yaml"
    broken.write_text("kind: compare\nbehavior: behaviors/killbox_fsm.yaml\nrunz: 5\nmethods: []\n")
    typo = tmp_path / "typo.yaml"
    typo.write_text("kind: retension\n")
    assert main(["validate", str(broken), str(typo)]) == 1
    err = capsys.readouterr().err
    assert f"{broken}:3:1: error: unknown key 'runz' (did you mean 'runs'?)" in err
    assert f"{typo}:1:7: error: unknown kind 'retension' (did you mean 'retention'?); kinds are: " in err
    assert "arena, retention, sweep, compare" in err


def test_arena_value_out_of_bounds(tmp_path, capsys):
    arena = tmp_path / "arena.yaml"
    arena.write_text("kind: arena\nepisode_steps: -5\ndt: fast\n")
    assert main(["validate", str(arena)]) == 1
    err = capsys.readouterr().err
    assert f"{arena}:2:16: error: 'episode_steps' must be at least 1, got -5" in err
    assert f"{arena}:3:5: error: 'dt' must be a number, got 'fast'" in err


def test_run_prints_a_table_and_mean(capsys):
    assert main(["run", FSM, "--episodes", "2", "--seed", "0"]) == 0
    out = capsys.readouterr().out
    assert "return: mean" in out and "kills" in out and "wall hits" in out


def test_run_json_matches_a_direct_rollout(capsys):
    from opfor.arena import VOCABULARY, ArenaConfig
    from opfor.behavior import load_behavior
    from opfor.evaluate import BehaviorAgent, rollout

    assert main(["run", FSM, "--episodes", "2", "--seed", "5", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    direct = rollout(BehaviorAgent(load_behavior(FSM, VOCABULARY)), ArenaConfig(), 2, 5)
    assert [e["episode_return"] for e in data["episodes"]] == [r.episode_return for r in direct]
    assert set(data["summary"]) >= {"mean", "median", "max", "std"}


def test_run_with_an_arena_file(tmp_path, capsys):
    arena = tmp_path / "small.yaml"
    arena.write_text("kind: arena\nsize: 40\nsoldiers: {count: 10}\nepisode_steps: 50\n")
    assert main(["run", FSM, "--arena", str(arena), "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"][0]["steps"] <= 50


def test_run_refuses_zero_episodes(capsys):
    assert main(["run", FSM, "--episodes", "0"]) == 1
    assert "--episodes must be at least 1" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["mermaid", "dot"])
def test_show(fmt, capsys):
    assert main(["show", FSM, "--format", fmt]) == 0
    out = capsys.readouterr().out
    assert ("stateDiagram-v2" in out) if fmt == "mermaid" else out.startswith('digraph "killbox"')
    escaped = "time_in_state #gt;= 3" if fmt == "mermaid" else "time_in_state >= 3"
    assert "back_off" in out and escaped in out


def test_console_script_errors_have_no_traceback(tmp_path):
    missing = tmp_path / "missing.yaml"
    proc = subprocess.run(
        [sys.executable, "-m", "opfor.cli", "run", str(missing)], capture_output=True, text=True
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"{missing}: error: behavior file not found; check the path"
    assert "Traceback" not in proc.stderr


def test_authoring_commands_do_not_import_torch_or_rerun():
    code = (
        "import sys; from opfor.cli import main; main(['validate', sys.argv[1]]); "
        "assert 'torch' not in sys.modules and 'rerun' not in sys.modules, 'heavy import'"
    )
    proc = subprocess.run([sys.executable, "-c", code, FSM], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
