"""Inputs that used to crash or hang a command: each is exit 1 with one located message, fast.

Every case of the trial in issue 16 section 1: deep and long expressions (conditions and
retention rules), YAML alias bombs, huge files, non-finite and absurd numbers, bad arguments,
files that are empty, lists, binary or not UTF-8, exponent numbers, include-only libraries.
"""

from __future__ import annotations

import importlib
import json
import time
import tracemalloc
from pathlib import Path

import pytest

from opfor.cli import main
from opfor.yamlio import MAX_DEPTH, MAX_FILE_BYTES, MAX_NODES

ROOT = Path(__file__).resolve().parents[1]
FSM = str(ROOT / "behaviors" / "killbox_fsm.yaml")


def run(args: list[str], capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def machine(when: str) -> str:
    # The condition starts at line 7, column 15.
    return (
        "initial: a\nstates:\n  a:\n    action: forward\n    transitions:\n      - to: a\n"
        f"        when: {when}\n"
    )


def rule(expect: str) -> str:
    # The rule expression starts at line 6, column 13.
    return (
        "initial: a\nstates:\n  a: {action: forward}\nretention:\n  r:\n"
        f"    expect: {expect}\n    threshold: 0.9\n"
    )


def write(tmp_path: Path, text: str | bytes, name: str = "b.yaml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def located_error(err: str, path: Path, line: int, col: int, *words: str) -> None:
    """Exactly one error, at FILE:LINE:COL, containing every word; no traceback."""
    errors = [e for e in err.splitlines() if ": error: " in e]
    assert len(errors) == 1, err
    assert errors[0].startswith(f"{path}:{line}:{col}: error: "), err
    for word in words:
        assert word in errors[0], err
    assert "Traceback" not in err and "internal error" not in err


# -- deep and long expressions ---------------------------------------------------------------------

DEEP = [
    ("(" * 10_000 + "enemy_ahead" + ")" * 10_000, 32, "nest more than 32 deep"),
    ("(" * 150 + "enemy_ahead" + ")" * 150, 32, "nest more than 32 deep"),
    (" + ".join(["ammo"] * 500) + " > 3", 5 + 7 * 99, "nest more than 100 deep"),
    ("not " * 10_000 + "enemy_ahead", 4 * 100, "nest more than 100 deep"),
    ("ammo < " + "- " * 200 + "1", 7 + 2 * 100, "nest more than 100 deep"),
    (" and ".join(["enemy_ahead"] * 20_000), 16 * 10_000, "more than 20000 words"),
]


@pytest.mark.parametrize(
    ("text", "pos", "message"), DEEP, ids=["parens", "150", "sum", "nots", "minus", "long"]
)
@pytest.mark.parametrize("where", ["condition", "rule"])
def test_deep_and_long_expressions_are_refused_at_their_column(where, text, pos, message, tmp_path, capsys):
    path = write(tmp_path, machine(text) if where == "condition" else rule(text))
    start = time.process_time()
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    line, col = (7, 15) if where == "condition" else (6, 13)
    located_error(err, path, line, col + pos, message)
    assert time.process_time() - start < 5


@pytest.mark.parametrize("where", ["condition", "rule"])
def test_a_flat_chain_of_500_terms_is_parsed_and_means_what_it_says(where, tmp_path, capsys):
    text = " and ".join(["ammo > 0"] * 499 + ["enemy_ahead"])
    path = write(tmp_path, machine(text) if where == "condition" else rule(text))
    assert run(["validate", path], capsys)[0] == 0
    from opfor.arena import VOCABULARY
    from opfor.behavior.expr import parse_expr

    node, depth = parse_expr(text), 0
    stack = [(node, 1)]
    while stack:  # balanced: log2(500) levels of 'and', not 500
        n, d = stack.pop()
        depth = max(depth, d)
        stack += [(c, d + 1) for c in (getattr(n, "left", None), getattr(n, "right", None)) if c]
    assert depth <= 12
    if where == "condition":
        from opfor.behavior import load_behavior

        b = load_behavior(path, VOCABULARY)
        percepts = dict.fromkeys(VOCABULARY.percepts, 0.0)
        act = b.states[0].transitions[0].when
        values = [percepts | {"ammo": 3.0, "enemy_ahead": e} for e in (1.0, 0.0)]
        assert [bool(act([*(v[p] for p in VOCABULARY.percepts), 0])) for v in values] == [True, False]


def test_ten_thousand_nested_yaml_brackets(tmp_path, capsys):
    path = write(tmp_path, "initial: a\nstates: " + "[" * 10_000 + "\n")
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    assert f"{path}:2:" in err and f"nest more than {MAX_DEPTH} deep" in err and "Traceback" not in err


def test_exponent_numbers_say_they_are_not_part_of_the_language(tmp_path, capsys):
    path = write(tmp_path, machine("ammo < 1e999999"))
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    located_error(err, path, 7, 15 + 7, "'1e999999' is a number with an exponent", "write the number out")


def test_a_quoted_name_in_a_condition_is_refused(tmp_path, capsys):
    path = write(tmp_path, machine("ammo > 'three'"))
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    located_error(err, path, 7, 15 + 7, "in quotes names a state or an action")


# -- limits of a YAML file ---------------------------------------------------------------------------

BOMB = "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n" + "".join(
    f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
)


def bounded(args: list, capsys, seconds: float, megabytes: float) -> tuple[int, str]:
    """Run a command; assert it used under ``seconds`` of CPU and under ``megabytes`` at its peak."""
    tracemalloc.start()
    start = time.process_time()
    try:
        code, _, err = run(args, capsys)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.process_time() - start < seconds
    assert peak < megabytes * 2**20, f"peak {peak / 2**20:.1f} MiB"
    return code, err


def test_an_alias_bomb_is_refused_in_milliseconds(tmp_path, capsys):
    path = write(
        tmp_path, "initial: a\nstates:\n  a: {action: forward}\nbomb:\n  " + BOMB.replace("\n", "\n  ")
    )
    code, err = bounded(["validate", path], capsys, seconds=3, megabytes=20)
    assert code == 1
    located_error(err, path, 11, 10, f"more than {MAX_NODES:,} YAML values (the limit", "*f here repeats")


def test_a_recursive_alias_is_refused(tmp_path, capsys):
    path = write(tmp_path, "initial: a\nstates: &s\n  a: {action: forward, loop: *s}\n")
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    located_error(err, path, 3, 30, "alias *s is inside the value it refers to")


def test_a_50_megabyte_file_is_refused_before_it_is_read(tmp_path, capsys):
    path = tmp_path / "huge.yaml"
    state = b"  s%07d:\n    action: forward\n    transitions: [{to: s0000000, when: enemy_ahead}]\n"
    with path.open("wb") as f:
        f.write(b"initial: s0000000\nstates:\n")
        block = b"".join(state % i for i in range(10_000))
        while f.tell() < 50 * 2**20:
            f.write(block)
    code, err = bounded(["validate", path], capsys, seconds=3, megabytes=3 * MAX_FILE_BYTES / 2**20)
    assert code == 1
    located_error(err, path, 1, 1, "this YAML file is 50.", "MiB, more than the limit of 1.0 MiB")


def test_a_file_of_too_many_values_is_refused_at_the_first_one_past_the_limit(tmp_path, capsys):
    path = write(tmp_path, "initial: a\nstates:\n  a: {action: forward}\nmany: [" + "1," * MAX_NODES + "1]\n")
    start = time.process_time()
    code, _, err = run(["validate", path], capsys)
    assert time.process_time() - start < 10
    assert code == 1
    # value 100,001 is item 99,990 of the list: 11 values (mappings, keys, values) come before it
    located_error(err, path, 4, 8 + 2 * (MAX_NODES - 11), f"more than {MAX_NODES:,} YAML values (the limit")


# -- numbers out of range ----------------------------------------------------------------------------


def test_arena_numbers_must_be_finite_and_sensible(tmp_path, capsys):
    path = write(
        tmp_path,
        "kind: arena\nsize: .inf\nsoldiers: {enemy_fraction: .nan, count: 10000000000}\n"
        "agent: {turn_rate: 1.0e+300}\nrewards: {enemy_kill: -.inf}\n",
    )
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    for line, col, message in [
        (2, 7, "'size' must be a finite number, got inf"),
        (3, 28, "'soldiers.enemy_fraction' must be a finite number, got nan"),
        (3, 41, "'soldiers.count' must be at most 5000, got 10000000000"),
        (4, 20, "'agent.turn_rate' must be at most 3600.0, got 1e+300"),
        (5, 23, "'rewards.enemy_kill' must be a finite number, got -inf"),
    ]:
        assert f"{path}:{line}:{col}: error: {message}" in err.splitlines(), err


def test_an_infinite_arena_no_longer_gets_as_far_as_run(tmp_path, capsys):
    arena = write(tmp_path, "kind: arena\nsize: .inf\n", "arena.yaml")
    code, _, err = run(["run", FSM, "--arena", arena, "--episodes", "1"], capsys)
    assert code == 1
    located_error(err, arena, 2, 7, "'size' must be a finite number")


@pytest.mark.parametrize(
    ("node", "message"),
    [
        ("{action: forward, duration: 10000000000}", "must be a whole number from 1 to 1,000,000,000"),
        ("{timeout: t, steps: 0, child: {action: fire}}", "must be a whole number from 1 to"),
        ("{repeat: r, times: .inf, child: {action: fire}}", "must be a whole number from 1 to"),
    ],
)
def test_tree_counts_have_a_range(node, message, tmp_path, capsys):
    path = write(tmp_path, f"kind: behavior_tree\ndefault_action: noop\nroot: {node}\n")
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    assert f"{path}:3:" in err and message in err


def test_blackboard_values_must_be_finite(tmp_path, capsys):
    path = write(
        tmp_path, "kind: behavior_tree\ndefault_action: noop\nblackboard: {x: .inf}\nroot: {action: fire}\n"
    )
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    located_error(err, path, 3, 17, "must be true/false or a number between")


def test_rule_thresholds_must_be_fractions(tmp_path, capsys):
    path = write(tmp_path, rule("enemy_ahead").replace("0.9", ".nan"))
    code, _, err = run(["validate", path], capsys)
    assert code == 1
    located_error(err, path, 7, 16, "'threshold' must be a fraction between 0 and 1")


# -- files that are not a YAML mapping ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "line", "col", "message"),
    [
        (b"", 1, 1, "it is empty"),
        (b"# only a comment\n", 1, 1, "it is empty"),
        (b"- advance\n- engage\n", 1, 1, "it is a list"),
        (b"just words\n", 1, 1, "it holds a single str value"),
        (b"\x89PNG\r\n\x1a\n\x00\x00", 1, 1, "not UTF-8 text: byte 0x89"),
        (b"initial: a\nstates:\n  caf\xe9: {action: forward}\n", 3, 6, "not UTF-8 text: byte 0xe9"),
        (b"initial: a\n\x00\x01\x02", 2, 1, "character U+0000 cannot appear in YAML text"),
    ],
    ids=["empty", "comment", "list", "scalar", "png", "latin-1", "nul"],
)
@pytest.mark.parametrize("command", ["validate", "run", "show"])
def test_files_that_are_not_a_mapping_are_located_like_every_other_mistake(
    command, content, line, col, message, tmp_path, capsys
):
    path = write(tmp_path, content)
    code, _, err = run([command, path], capsys)
    assert code == 1
    located_error(err, path, line, col, message)


# -- include-only libraries and rules files -----------------------------------------------------------


def test_an_include_only_library_validates_on_its_own(tmp_path, capsys):
    lib = write(
        tmp_path,
        "kind: behavior_tree\nblackboard: {turns: 0}\nsubtrees:\n  spin:\n    action: turn_left\n"
        "    set: {turns: turns + 1}\n  shoot: {action: fire}\n",
        "common.yaml",
    )
    user = write(
        tmp_path,
        "kind: behavior_tree\ndefault_action: noop\ninclude: [common.yaml]\n"
        "root: {sequence: r, memory: true, children: [{subtree: spin}, {subtree: shoot}]}\n",
        "user.yaml",
    )
    code, out, _ = run(["validate", lib, user], capsys)
    assert code == 0
    assert f"{lib}: ok (behavior tree library, 2 subtrees: used through include:)" in out
    # it cannot run by itself, and a broken library is still an error, located
    assert run(["run", lib, "--episodes", "1"], capsys)[0] == 1
    lib.write_text("kind: behavior_tree\nsubtrees:\n  spin: {action: turn_lft}\n")
    code, _, err = run(["validate", lib], capsys)
    assert code == 1
    located_error(err, lib, 3, 18, "unknown action 'turn_lft' (did you mean 'turn_left'?)")


# -- arguments, checked before any work ---------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["run", FSM, "--seed", "-1"],
        ["eval", FSM, "--seed", "-1"],
        ["inspect", FSM, "--seed", "-1", "--out", "x.rrd"],
        ["retention", FSM, "--behavior", FSM, "--out", "rep", "--seed", "-1"],
        ["run", FSM, "--seed", str(2**32)],
    ],
    ids=["run", "eval", "inspect", "retention", "too-big"],
)
def test_a_negative_or_huge_seed_is_refused(args, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(args, capsys)
    assert code == 1
    assert "error: --seed must be a whole number from 0 to 4294967295" in err
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "rep").exists()


def test_record_with_a_negative_seed_leaves_no_dataset(tmp_path, capsys):
    out = tmp_path / "data"
    code, _, err = run(["record", FSM, "--out", out, "--steps", "2000", "--seed", "-1"], capsys)
    assert code == 1
    assert "--seed must be a whole number from 0 to 4294967295" in err and "--resume" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["record", FSM, "--out", "{file}", "--steps", "2000"], "--out must be a directory"),
        (["record", FSM, "--out", "d", "--steps", "0"], "--steps must be at least 1"),
        (["record", FSM, "--out", "d", "--workers", "0"], "--workers must be at least 1"),
        (
            ["record", FSM, "--out", "d", "--test-fraction", "1"],
            "--test-fraction must be at least 0 and below 1",
        ),
        (["clone", "nowhere", "--out", "{file}"], "--out must be a directory"),
        (["clone", "nowhere", "--out", "run", "--epochs", "0"], "--epochs must be at least 1, got 0"),
        (["clone", "nowhere", "--out", "run", "--lr", "nan"], "--lr must be a finite number"),
        (["clone", "nowhere", "--out", "run", "--seed", "-3"], "--seed must be a whole number from 0"),
        (
            ["export", "nowhere", "--onnx", "{file}"],
            "--onnx writes an ONNX model: give a file name ending in .onnx",
        ),
        (["retention", FSM, "--behavior", FSM, "--out", "{file}"], "--out must be a directory"),
        (["inspect", FSM, "--episodes", "0"], "--episodes must be at least 1"),
        (["dataset", "split", "nowhere", "--test-fraction", "-0.5"], "--test-fraction must be at least 0"),
        (["refine", "nowhere", "--out", "o", "--seed", "-1"], "--seed must be at least 0, got -1"),
    ],
)
def test_arguments_are_checked_before_any_work(args, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    existing = write(tmp_path, "keep me\n", "notes.txt")
    importlib.import_module("opfor.clone")  # torch, which the parser of clone's options reads: not work

    start = time.process_time()
    code, _, err = run([a.replace("{file}", str(existing)) for a in args], capsys)
    assert code == 1 and message in err, err
    assert time.process_time() - start < 3  # no rollout, no training, no recording
    assert existing.read_text() == "keep me\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_run_json_never_holds_nan(tmp_path):
    from opfor.policies.run import write_json_atomic

    path = tmp_path / "metrics.json"
    write_json_atomic(
        path, {"test_accuracy": float("nan"), "history": [{"loss": float("inf")}, {"loss": 1.5}]}
    )
    assert json.loads(path.read_text()) == {"test_accuracy": None, "history": [{"loss": None}, {"loss": 1.5}]}
