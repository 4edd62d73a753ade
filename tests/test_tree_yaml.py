"""Behavior trees from YAML: what a designer writes, what it does tick by tick, and every mistake."""

from __future__ import annotations

import random
import textwrap
from pathlib import Path

import pytest

from opfor.arena import PERCEPT_NAMES, VOCABULARY
from opfor.behavior import load_behavior
from opfor.behavior.tree import DEFAULT_LABEL
from opfor.cli import main
from opfor.errors import OpforError

ROOT = Path(__file__).resolve().parents[1]
BT = str(ROOT / "behaviors" / "killbox_bt.yaml")
P = {name: i for i, name in enumerate(PERCEPT_NAMES)}
A = VOCABULARY.actions


def percepts(**values):
    p = [0.0] * len(PERCEPT_NAMES)
    for k, v in values.items():
        p[P[k]] = float(v)
    return p


def write(tmp_path, text, name="t.yaml"):
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return path


def tree(tmp_path, text, warnings=None):
    return load_behavior(write(tmp_path, text), VOCABULARY, warnings)


def errors_of(tmp_path, text, name="t.yaml"):
    path = write(tmp_path, text, name)
    with pytest.raises(OpforError) as info:
        load_behavior(path, VOCABULARY)
    return [
        (d.location.line if d.location else 0, d.location.col if d.location else 0, d.message)
        for d in info.value.diagnostics
        if d.severity == "error"
    ]


HEADER = "kind: behavior_tree\nname: t\ndefault_action: noop\n"  # lines 1-3 of every test tree


def src(body):
    """A tree file: the header, then ``body`` from line 4."""
    return HEADER + textwrap.dedent(body).lstrip("\n")


# The first tree of docs/behavior-trees.md (tests/test_tree_docs.py runs its tick-by-tick table).
EXAMPLE = """
    kind: behavior_tree
    name: example
    default_action: noop
    root:
      selector: root
      memory: false
      children:
        - sequence: engage
          memory: false
          children:
            - condition: enemy_ahead
              name: enemy
            - action: fire
              duration: forever
        - sequence: patrol
          memory: true
          children:
            - action: reload
            - action: forward
              name: advance
              until: blocked_ahead
            - action: turn_right
              name: turn
              duration: 2
"""


def test_labels_are_action_paths_then_the_default(tmp_path):
    bt = tree(tmp_path, EXAMPLE)
    assert bt.labels == (
        "root/engage/fire",
        "root/patrol/reload",
        "root/patrol/advance",
        "root/patrol/turn",
        DEFAULT_LABEL,
    )
    assert bt.label == DEFAULT_LABEL and bt.kind == "behavior_tree"
    bt.act(percepts())
    assert bt.label_index == 1


def test_a_root_that_fails_at_once_takes_the_default_action(tmp_path):
    bt = tree(
        tmp_path,
        """
        kind: behavior_tree
        default_action: turn_left
        root:
          sequence: root
          memory: false
          children:
            - condition: enemy_ahead
            - action: fire
        """,
    )
    assert A[bt.act(percepts())] == "turn_left" and bt.label == DEFAULT_LABEL
    assert A[bt.act(percepts(enemy_ahead=1))] == "fire" and bt.label == "root/fire"
    assert A[bt.act(percepts())] == "turn_left" and bt.label == DEFAULT_LABEL


def test_the_root_starts_over_in_the_same_decision_when_it_finishes(tmp_path):
    bt = tree(
        tmp_path,
        src("""
    root:
      sequence: root
      memory: true
      children:
        - action: reload
        - action: forward
          duration: 2
    """),
    )
    assert [A[bt.act(percepts())] for _ in range(7)] == ["reload", "forward", "forward"] * 2 + ["reload"]


def test_blackboard_counter_set_on_an_action_read_in_a_condition(tmp_path):
    bt = tree(
        tmp_path,
        src("""
    blackboard:
      shots: 0
    root:
      selector: root
      memory: false
      children:
        - sequence:
          memory: false
          children:
            - condition: shots >= 3
            - set: {shots: 0}
            - action: reload
        - action: fire
          set: {shots: shots + 1}
    """),
    )
    assert [A[bt.act(percepts())] for _ in range(5)] == ["fire"] * 3 + ["reload", "fire"]
    assert bt.blackboard() == {"shots": 1}
    bt.reset()
    assert bt.blackboard() == {"shots": 0}


def test_tick_counts_decisions_from_zero(tmp_path):
    bt = tree(
        tmp_path,
        src("""
    root:
      selector: root
      memory: false
      children:
        - sequence:
          memory: false
          children:
            - condition: tick % 3 == 0
            - action: reload
        - action: forward
    """),
    )
    assert [A[bt.act(percepts())] for _ in range(4)] == ["reload", "forward", "forward", "reload"]
    bt.reset()
    assert A[bt.act(percepts())] == "reload" and bt.tick_count == 1


def test_cooldown_and_timeout_from_yaml(tmp_path):
    bt = tree(
        tmp_path,
        src("""
    root:
      selector: root
      memory: false
      children:
        - cooldown: rest
          steps: 2
          child:
            action: reload
        - timeout: limit
          steps: 2
          child:
            action: forward
            duration: forever
    """),
    )
    got = [A[bt.act(percepts())] for _ in range(7)]
    # The reload ends at tick 1: ticks 2 and 3 cool down, so forward runs (a fresh timeout at
    # tick 1 and again at tick 3, when its two ticks are up); at tick 4 the reload is ready again.
    assert got == ["reload", "forward", "forward", "forward", "reload", "forward", "forward"]


def test_subtrees_are_instantiated_per_reference_and_named_by_it(tmp_path):
    bt = tree(
        tmp_path,
        src("""
    subtrees:
      step:
        sequence:
        memory: true
        children:
          - action: forward
          - action: turn_left
    root:
      sequence: root
      memory: true
      children:
        - subtree: step
          name: first
        - subtree: step
          name: second
    """),
    )
    assert bt.labels[:-1] == (
        "root/first/forward",
        "root/first/turn_left",
        "root/second/forward",
        "root/second/turn_left",
    )
    seen = []
    for _ in range(5):
        bt.act(percepts())
        seen.append(bt.label)
    assert seen == [*bt.labels[:4], "root/first/forward"]


def test_include_brings_subtrees_and_blackboard_names_of_another_file(tmp_path):
    write(
        tmp_path,
        """
        kind: behavior_tree
        blackboard: {turns: 0}
        subtrees:
          spin:
            action: turn_left
            set: {turns: turns + 1}
        """,
        "lib/common.yaml",
    )
    bt = tree(tmp_path, src("include: [lib/common.yaml]\nroot: {subtree: spin}\n"))
    assert [A[bt.act(percepts())] for _ in range(3)] == ["turn_left"] * 3
    assert bt.labels[0] == "spin/turn_left" and bt.blackboard() == {"turns": 3}
    assert len(bt.sources) == 2
    again = tree(tmp_path, src("include: [lib/common.yaml]\nroot: {subtree: spin}\n"))
    assert again.sha256 == bt.sha256  # the hash covers the included file too:
    (tmp_path / "lib/common.yaml").write_text((tmp_path / "lib/common.yaml").read_text() + "# edited\n")
    assert tree(tmp_path, src("include: [lib/common.yaml]\nroot: {subtree: spin}\n")).sha256 != bt.sha256


def test_unused_subtree_is_a_warning(tmp_path):
    warnings = []
    tree(tmp_path, HEADER + "subtrees:\n  spare: {action: fire}\nroot: {action: noop}\n", warnings)
    assert [(w.location.line, w.message) for w in warnings] == [
        (5, "subtree 'spare' is never used by the root")
    ]


def test_shipped_tree_validates_shows_and_runs(capsys):
    assert main(["validate", BT]) == 0
    assert "ok (behavior tree 'killbox', 8 labels, 3 retention rules)" in capsys.readouterr().out
    assert main(["show", BT]) == 0
    mermaid = capsys.readouterr().out
    assert mermaid.startswith("flowchart TD") and "root/engage/fire" in mermaid and "n0 --> n1" in mermaid
    assert main(["show", BT, "--format", "dot"]) == 0
    dot = capsys.readouterr().out
    assert dot.startswith('digraph "killbox"') and "#gt;" not in dot and "ahead_distance >= 10" in dot
    assert main(["run", BT, "--episodes", "1"]) == 0
    assert "return: mean" in capsys.readouterr().out


# ------------------------------------------------------------------------------------- errors


def test_unknown_node_kind_says_what_was_meant(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    root:
      sequense: root
      memory: false
      children:
        - fallback:
          children:
            - action: fier
    """),
    )
    assert errors == [
        (5, 3, "unknown node kind 'sequense' (did you mean 'sequence'?); kinds are: " + ", ".join(KINDS)),
        (8, 7, "unknown node kind 'fallback' (opfor calls it 'selector'); kinds are: " + ", ".join(KINDS)),
        (10, 19, "unknown action 'fier' (did you mean 'fire'?); actions are: " + ", ".join(A)),
    ]


def test_missing_children_and_a_decorator_with_two(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    root:
      selector: root
      memory: false
      children:
        - sequence: empty
          memory: true
        - inverter: two
          child:
            - action: fire
            - action: reload
        - repeat: many
          children:
            - action: fire
            - action: reload
        - retry: none
    """),
    )
    assert errors == [
        (8, 7, "sequence 'empty' has no children: give 'children:', a list of nodes"),
        (
            12,
            9,
            "inverter 'two' is a decorator with 2 children; it takes exactly one (wrap them in a "
            "sequence or selector)",
        ),
        (
            15,
            7,
            "repeat 'many' is a decorator: it takes exactly one child under 'child:', not 2 children "
            "(wrap them in a sequence or selector)",
        ),
        (18, 7, "retry 'none' has no child: give 'child:', one node"),
    ]


def test_unknown_subtree_and_subtree_cycles(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    subtrees:
      loop_a:
        subtree: loop_b
      loop_b:
        inverter:
        child:
          subtree: loop_a
    root:
      selector: root
      memory: false
      children:
        - subtree: loop_a
        - subtree: engag
    """),
    )
    assert errors == [
        (10, 7, "subtree 'loop_a' contains itself: loop_a -> loop_b -> loop_a"),
        (16, 16, "unknown subtree 'engag'; subtrees are: loop_a, loop_b"),
    ]


def test_include_cycle_missing_include_and_not_a_tree(tmp_path):
    write(tmp_path, "kind: behavior_tree\ninclude: [b.yaml]\nsubtrees:\n  x: {action: fire}\n", "a.yaml")
    write(tmp_path, "kind: behavior_tree\ninclude:\n  - a.yaml\n", "b.yaml")
    write(tmp_path, "kind: state_machine\ninitial: s\nstates:\n  s: {action: noop}\n", "fsm.yaml")
    main_file = write(
        tmp_path, src("include: [a.yaml, nowhere.yaml, fsm.yaml]\nroot: {subtree: x}\n"), "main.yaml"
    )
    with pytest.raises(OpforError) as info:
        load_behavior(main_file, VOCABULARY)
    assert [str(d) for d in info.value.diagnostics] == [
        # the cycle is reported where it closes: in b.yaml, which includes a.yaml again
        f"{tmp_path / 'b.yaml'}:3:5: error: include cycle: a.yaml -> b.yaml -> a.yaml",
        f"{main_file}:4:19: error: cannot include 'nowhere.yaml': included file not found; check the path "
        f"({tmp_path / 'nowhere.yaml'})",
        f"{main_file}:4:33: error: 'fsm.yaml' is not a behavior tree file or a rules file (kind: "
        "state_machine); a tree includes files with 'kind: behavior_tree' (subtrees, blackboard) or "
        "'kind: retention' (rules)",
    ]


def test_bad_conditions_are_located_at_their_column(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    blackboard: {seen: 0}
    root:
      sequence: root
      memory: false
      children:
        - condition: enemy_ahed and seen > 1
        - condition: "enemy_ahead && seen"
        - action: fire
          until: elapsed >= 3 and
        - condition: elapsed > 2
    """),
    )
    assert errors == [
        (
            9,
            18,
            "in condition 'enemy_ahed and seen > 1': unknown name 'enemy_ahed' (did you mean 'enemy_ahead'?)",
        ),
        (10, 31, "in condition 'enemy_ahead && seen': unexpected '&&': use 'and'"),
        (12, 30, "in condition 'elapsed >= 3 and': the condition ends where a value was expected"),
        (
            13,
            18,
            "in condition 'elapsed > 2': unknown name 'elapsed' ('elapsed' is an action's own count: "
            "it is read in that action's until: and set:)",
        ),
    ]


def test_composite_parameters(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    root:
      parallel: both
      policy: success_on_any
      name: oops
      children:
        - sequence: a
          children:
            - action: fire
              duraton: 3
        - selector:
          memory: sometimes
          children:
            - action: reload
    """),
    )
    assert errors == [
        (
            6,
            11,
            "unknown policy 'success_on_any' (did you mean 'success_on_one'?); policies are: "
            "success_on_all, success_on_one",
        ),
        (7, 3, "a parallel is named by its value: write 'parallel: NAME'"),
        (
            9,
            7,
            "sequence 'a' needs 'memory: true' (resume the running child at the next tick) or "
            "'memory: false' (start again from the first child every tick)",
        ),
        (
            12,
            11,
            "unknown key 'duraton' in action 'fire' (did you mean 'duration'?); an action takes: "
            "name, duration, until, set",
        ),
        (
            13,
            7,
            "parallel 'both' has 2 branches that act (lines 9, 13); the arena takes one action per "
            "decision, so a parallel runs conditions beside at most one acting branch",
        ),
        (14, 15, "'memory' must be true or false, got 'sometimes'"),
    ]


def test_a_parallel_runs_one_acting_branch_and_it_comes_last(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    subtrees:
      shoot: {action: fire}
    root:
      sequence: root
      memory: true
      children:
        - parallel: two
          policy: success_on_one
          children:
            - action: forward
            - subtree: shoot
        - parallel: order
          policy: success_on_all
          children:
            - action: forward
              duration: forever
            - condition: enemy_ahead
    """),
    )
    assert errors == [
        (
            14,
            11,
            "parallel 'two' has 2 branches that act (lines 13, 14); the arena takes one action per "
            "decision, so a parallel runs conditions beside at most one acting branch",
        ),
        (
            18,
            11,
            "the branch of parallel 'order' that acts must be its last child, after the conditions it "
            "runs beside",
        ),
    ]


def test_blackboard_and_path_mistakes(tmp_path):
    errors = errors_of(
        tmp_path,
        src("""
    blackboard:
      ammo: 3
      turns: many
    root:
      sequence: root
      memory: true
      children:
        - set: {turnz: 1}
        - action: fire
        - action: fire
        - action: reload
          name: two words
    """),
    )
    assert errors == [
        (5, 3, "blackboard name 'ammo' is taken: it is a percept"),
        (
            6,
            10,
            "the initial value of blackboard name 'turns' must be true/false or a number between "
            "-1e+15 and 1e+15, got 'many'",
        ),
        (11, 13, "unknown blackboard name 'turnz': declare it under 'blackboard:' with its initial value"),
        (
            13,
            7,
            f"two actions have the path 'root/fire' (the other is at {tmp_path / 't.yaml'}:12:7); "
            "give one of them, or a node above it, another name",
        ),
        (
            15,
            13,
            "the name of an action must be one word of letters, digits, '_' or '-' (it becomes part of "
            "paths like root/engage/fire), got 'two words'",
        ),
    ]


def test_missing_root_and_default_action(tmp_path):
    errors = errors_of(tmp_path, "kind: behavior_tree\nname: t\nroot_node: {action: fire}\n")
    assert errors == [
        (
            1,
            1,
            "a behavior tree needs 'default_action': the action of a decision in which the tree finishes "
            "without acting (one of: " + ", ".join(A) + ")",
        ),
        (
            1,
            1,
            "a behavior tree needs 'root:', its top node",
        ),
        (
            3,
            1,
            "unknown key 'root_node' in a behavior tree (did you mean 'root'?); allowed: kind, name, "
            "description, default_action, blackboard, include, subtrees, root, retention",
        ),
    ]


def test_a_library_of_subtrees_says_what_it_is(tmp_path):
    errors = errors_of(tmp_path, "kind: behavior_tree\nsubtrees:\n  spin: {action: turn_left}\n")
    assert errors == [
        (
            1,
            1,
            "this file has subtrees but no 'root:' (and no 'default_action:'): it is a library that trees "
            "use through 'include:', and cannot run by itself",
        )
    ]


def test_validate_prints_every_error_located_and_exits_1(tmp_path, capsys):
    bad = write(tmp_path, HEADER + "root:\n  sequence: r\n  memory: false\n  children:\n    - acton: fire\n")
    assert main(["validate", str(bad), BT]) == 1
    captured = capsys.readouterr()
    assert f"{bad}:8:7: error: unknown node kind 'acton' (did you mean 'action'?)" in captured.err
    assert "Traceback" not in captured.err and "1 of 2 files have errors" in captured.err
    assert f"{BT}: ok (behavior tree" in captured.out


KINDS = (
    "sequence",
    "selector",
    "parallel",
    "inverter",
    "repeat",
    "retry",
    "cooldown",
    "timeout",
    "force_success",
    "force_failure",
    "condition",
    "action",
    "set",
    "subtree",
)


def test_no_mangling_of_the_shipped_tree_gets_past_the_validator_as_a_traceback(tmp_path):
    """Mangled copies of the reference tree (values swapped for lists, maps, numbers, nothing;
    keys for other kinds' keys; lines dropped and duplicated) give located errors, never a crash."""
    lines = Path(BT).read_text().splitlines()
    values = ["- x", "[a, b]", "{x: 1}", "3", "-1", "2.5", "null", "true", "''", "forever", "fire", "x y"]
    keys = ["sequence", "selector", "parallel", "repeat", "child", "children", "action", "set", "subtree"]
    keys += [
        "include",
        "name",
        "until",
        "policy",
        "memory",
        "times",
        "steps",
        "blackboard",
        "subtrees",
        "root",
    ]
    rng = random.Random(0)
    path = tmp_path / "mangled.yaml"
    for _ in range(250):
        mangled = list(lines)
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(mangled))
            line, r = mangled[i], rng.random()
            if r < 0.2:
                del mangled[i]
            elif r < 0.3:
                mangled.insert(i, rng.choice(mangled))
            elif ":" in line:
                k = line.index(":")
                if r < 0.65:
                    mangled[i] = f"{line[: k + 1]} {rng.choice(values)}"
                else:
                    key = line[:k].lstrip(" -")
                    mangled[i] = line[: k - len(key)] + rng.choice(keys) + line[k:]
        path.write_text("\n".join(mangled))
        try:
            load_behavior(path, VOCABULARY)
        except OpforError as exc:
            assert all(d.location is not None for d in exc.diagnostics)
