"""State machines: decision semantics (priorities, timers, on_enter) and every kind of bad input."""

from __future__ import annotations

import itertools
import textwrap

import pytest

from opfor.arena import PERCEPT_NAMES, VOCABULARY
from opfor.behavior import load_behavior
from opfor.errors import OpforError

P = {name: i for i, name in enumerate(PERCEPT_NAMES)}
A = {name: i for i, name in enumerate(VOCABULARY.actions)}


def percepts(**values):
    p = [0.0] * len(PERCEPT_NAMES)
    for k, v in values.items():
        p[P[k]] = float(v)
    return p


def machine(tmp_path, text, warnings=None):
    path = tmp_path / "m.yaml"
    path.write_text(textwrap.dedent(text))
    return load_behavior(path, VOCABULARY, warnings)


def errors_of(tmp_path, text):
    with pytest.raises(OpforError) as info:
        machine(tmp_path, text)
    return [
        (d.location.line if d.location else 0, d.message)
        for d in info.value.diagnostics
        if d.severity == "error"
    ]


TWO_STATES = """
    initial: idle
    states:
      idle:
        action: noop
        transitions:
          - {to: shoot, when: enemy_ahead}
          - {to: walk, when: enemy_ahead or enemy_left}
          - {to: walk, when: enemy_right}
      shoot:
        action: fire
        transitions:
          - {to: idle, when: time_in_state >= 3}
      walk:
        action: forward
        on_enter: reload
        transitions:
          - {to: idle, when: not enemy_left and not enemy_right}
"""


def test_first_matching_transition_wins(tmp_path):
    m = machine(tmp_path, TWO_STATES)
    assert m.act(percepts(enemy_ahead=1, enemy_left=1)) == A["fire"] and m.label == "shoot"


def test_transition_acts_in_the_new_state_in_the_same_decision(tmp_path):
    m = machine(tmp_path, TWO_STATES)
    assert m.act(percepts()) == A["noop"] and m.label == "idle"
    assert m.act(percepts(enemy_ahead=1)) == A["fire"]


def test_time_in_state_counts_decisions_spent_in_the_state(tmp_path):
    m = machine(tmp_path, TWO_STATES)
    seen = [m.act(percepts(enemy_ahead=1)) for _ in range(5)]
    # entered at decision 1; fires at decisions 1, 2, 3; time_in_state reads 3 at decision 4.
    assert seen == [A["fire"]] * 3 + [A["noop"], A["fire"]]


def test_on_enter_is_a_one_step_action(tmp_path):
    m = machine(tmp_path, TWO_STATES)
    seen = [m.act(percepts(enemy_left=1)) for _ in range(3)]
    assert seen == [A["reload"], A["forward"], A["forward"]]
    assert m.label == "walk"


def test_reset_returns_to_the_initial_state(tmp_path):
    m = machine(tmp_path, TWO_STATES)
    m.act(percepts(enemy_ahead=1))
    m.reset()
    assert m.label == "idle" and m.time_in_state == 0


def test_from_any_interrupts_first_and_initial_on_enter_runs_first(tmp_path):
    m = machine(
        tmp_path,
        """
        initial: walk
        from_any:
          - {to: shoot, when: enemy_ahead}
        states:
          walk: {action: forward, on_enter: reload}
          shoot:
            action: fire
            transitions: [{to: walk, when: not enemy_ahead}]
    """,
    )
    assert m.act(percepts()) == A["reload"]  # entering the initial state
    assert m.act(percepts()) == A["forward"]
    assert m.act(percepts(enemy_ahead=1)) == A["fire"]
    assert m.act(percepts(enemy_ahead=1)) == A["fire"]  # from_any into the current state is skipped
    assert m.act(percepts()) == A["reload"]


def test_reference_machine_reloads_whenever_it_enters_advance(fsm):
    from opfor.arena import ArenaConfig
    from opfor.evaluate import BehaviorAgent, rollout

    labels = []

    def hook(env, obs, action, reward):
        labels.append((fsm.label, action))

    rollout(BehaviorAgent(fsm), ArenaConfig(), episodes=2, seed=0, on_step=hook)
    entries = [a1 for (l0, _), (l1, a1) in itertools.pairwise(labels) if l1 == "advance" != l0]
    assert len(entries) > 20 and set(entries) == {A["reload"]}


def test_reference_machine_has_timed_states(fsm):
    timed = {s.name for s in fsm.states for t in s.transitions if "time_in_state" in t.when_text}
    # Backing off and turning away are timed: what the machine does there depends on history.
    assert {"back_off", "turn_away"} <= timed


def test_unreachable_state_is_a_warning(tmp_path):
    warnings = []
    machine(
        tmp_path,
        """
        initial: a
        states:
          a: {action: noop}
          b: {action: fire}
    """,
        warnings,
    )
    assert len(warnings) == 1 and "state 'b' is unreachable" in warnings[0].message
    assert warnings[0].location.line == 5


# -- bad input: each kind with its message and line ---------------------------------------------


def test_yaml_syntax_error(tmp_path):
    ((line, message),) = errors_of(tmp_path, "initial: a\nstates:\n  a: {action: noop\n  b: 1\n")
    assert message.startswith("YAML syntax:") and line == 4


def test_unknown_keys_with_suggestions(tmp_path):
    errs = errors_of(
        tmp_path,
        """
        initial: a
        stats: {}
        states:
          a:
            acton: noop
            transitions: [{to: a, whn: true}]
    """,
    )
    assert any(line == 3 and "unknown key 'stats'" in m and "did you mean 'states'" in m for line, m in errs)
    assert any(line == 6 and "unknown key 'acton'" in m and "did you mean 'action'" in m for line, m in errs)
    assert any(line == 7 and "unknown key 'whn'" in m for line, m in errs)


def test_unknown_percept_and_action(tmp_path):
    errs = errors_of(
        tmp_path,
        """
        initial: a
        states:
          a:
            action: fier
            transitions:
              - to: a
                when: enemy_ahaed and ammo > 0
    """,
    )
    assert errs[0][0] == 5 and "unknown action 'fier'" in errs[0][1] and "did you mean 'fire'" in errs[0][1]
    assert errs[1][0] == 8 and "unknown name 'enemy_ahaed'" in errs[1][1] and "'enemy_ahead'" in errs[1][1]


def test_condition_error_column_points_into_the_condition(tmp_path):
    path = tmp_path / "m.yaml"
    path.write_text(
        "initial: a\nstates:\n  a:\n    action: noop\n    transitions:\n"
        '      - {to: a, when: "ammo > 1 and and"}\n'
    )
    with pytest.raises(OpforError) as info:
        load_behavior(path, VOCABULARY)
    assert str(info.value).startswith(f"{path}:6:37: error: in condition 'ammo > 1 and and'")


def test_unknown_target_and_initial_and_missing_initial(tmp_path):
    errs = errors_of(
        tmp_path,
        """
        initial: b
        states:
          a:
            action: noop
            transitions: [{to: c, when: true}]
    """,
    )
    assert any(line == 6 and "unknown target state 'c'" in m for line, m in errs)
    assert any(line == 2 and "initial state 'b' is not a state" in m for line, m in errs)
    errs = errors_of(tmp_path, "states:\n  a: {action: noop}\n")
    assert "missing 'initial'" in errs[0][1]


def test_missing_pieces(tmp_path):
    errs = errors_of(
        tmp_path,
        """
        initial: a
        states:
          a:
            transitions: [{when: true}, {to: a}]
    """,
    )
    text = " | ".join(m for _, m in errs)
    assert "has no 'action'" in text and "has no 'to'" in text and "has no 'when'" in text


def test_all_errors_of_a_file_are_reported_at_once(tmp_path):
    errs = errors_of(
        tmp_path,
        """
        initial: a
        states:
          a: {action: jump}
          b: {action: fly}
    """,
    )
    assert [line for line, _ in errs] == [4, 5]


def test_no_states_and_non_mapping(tmp_path):
    assert "needs 'states:'" in errors_of(tmp_path, "initial: a\n")[0][1]
    with pytest.raises(OpforError, match="must be a YAML mapping"):
        machine(tmp_path, "- a\n- b\n")


def test_unknown_kind(tmp_path):
    with pytest.raises(OpforError, match=r"unknown kind 'state_mashine'.*did you mean 'state_machine'"):
        machine(tmp_path, "kind: state_mashine\n")


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(OpforError, match="behavior file not found"):
        load_behavior(tmp_path / "nope.yaml", VOCABULARY)


def test_yaml_cannot_construct_python_objects(tmp_path):
    errs = errors_of(tmp_path, "initial: !!python/object/apply:os.system ['echo hi']\nstates: {}\n")
    assert "YAML" in errs[0][1]
