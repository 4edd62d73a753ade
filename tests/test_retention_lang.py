"""The retention rule language and schema on hand-made traces: every operator, every located error."""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from opfor.arena import ACTIONS, PERCEPT_NAMES, VOCABULARY
from opfor.behavior import load_behavior
from opfor.errors import Diagnostics, Location, OpforError
from opfor.evaluate import EpisodeResult
from opfor.retention.lang import EpisodeScope, StepScope, compile_rule_expr
from opfor.retention.measures import agreement, fingerprint, js_divergence, transitions, wilson_interval
from opfor.retention.rules import apply_thresholds, parse_retain, parse_rules
from opfor.retention.trace import EPISODE_TOTALS, EVENTS, Trace, step_columns
from opfor.yamlio import load_yaml_text

LABELS = ("advance", "engage", "turn_left", "root/engage/fire", "root/engage/reload")


def make_trace(
    episodes: list[list[str]], percepts: dict[str, list[list[float]]] | None = None, **cols
) -> Trace:
    """A trace of the given action names per episode; other columns default to zeros."""
    actions = [ACTIONS.index(a) for ep in episodes for a in ep]
    n = len(actions)
    p = np.zeros((n, len(PERCEPT_NAMES)))
    for name, per_ep in (percepts or {}).items():
        p[:, PERCEPT_NAMES.index(name)] = [v for ep in per_ep for v in ep]
    events = np.zeros(n, dtype=np.int64)
    for name, per_ep in cols.pop("events", {}).items():
        events |= np.array([EVENTS[name] if v else 0 for ep in per_ep for v in ep], dtype=np.int64)
    labels = cols.pop("labels", None)
    labels = (
        np.zeros(n, dtype=np.int64)
        if labels is None
        else np.array([LABELS.index(x) for ep in labels for x in ep])
    )
    totals = cols.pop("totals", [{} for _ in episodes])
    starts = np.cumsum([0, *(len(ep) for ep in episodes)])
    results = [
        EpisodeResult(
            episode=k,
            seed=100 + k,
            steps=len(ep),
            episode_return=t.get("episode_return", 0.0),
            kills=t.get("kills", 0),
            friendly_kills=t.get("friendly_kills", 0),
            misses=0,
            dry_fires=0,
            wall_hits=0,
            reloads=0,
        )
        for k, (ep, t) in enumerate(zip(episodes, totals, strict=True))
    ]
    shadow = cols.pop("shadow", None)
    return Trace(
        actions=np.array(actions, dtype=np.int64),
        shadow=np.array(actions if shadow is None else [ACTIONS.index(a) for ep in shadow for a in ep]),
        labels=labels,
        percepts=p,
        events=events,
        rewards=np.array(cols.pop("rewards", [0.0] * n), dtype=float),
        starts=starts,
        episodes=results,
        percept_names=PERCEPT_NAMES,
        action_names=ACTIONS,
        label_names=LABELS,
    )


STEP = StepScope(step_columns(PERCEPT_NAMES), ACTIONS, LABELS)
EPISODE = EpisodeScope(EPISODE_TOTALS, STEP)
HERE = Location("rules.yaml", 3, 10)


def step(text: str, trace: Trace) -> list[bool]:
    """Evaluate a step expression; one bool per decision."""
    value = compile_rule_expr(text, STEP, HERE).fn(trace)
    return np.broadcast_to(value, (len(trace),)).tolist()


def per_episode(text: str, trace: Trace) -> list:
    """Evaluate a per-episode condition; one bool per episode."""
    return np.broadcast_to(compile_rule_expr(text, EPISODE, HERE).fn(trace), (trace.num_episodes,)).tolist()


T2 = make_trace([["reload", "forward", "forward", "fire"], ["forward", "turn_left", "reload", "forward"]])


def test_action_names_are_constants_and_prev_next_stop_at_episode_edges():
    assert step("action == forward", T2) == [False, True, True, False, True, False, False, True]
    # prev() before an episode's first decision is "nothing": equal to no action, unequal to all.
    assert step("prev(action) == reload", T2) == [False, True, False, False, False, False, False, True]
    assert step("prev(action) != reload", T2) == [True, False, True, True, True, True, True, False]
    assert step("next(action) == forward", T2) == [True, True, False, False, False, False, True, False]
    assert step("prev(action, 2) == reload", T2) == [False, False, True, False, False, False, False, False]
    assert step("next(action, 3) == fire", T2) == [True, False, False, False, False, False, False, False]
    assert step("prev(prev(action)) == forward", T2) == [False, False, False, True, False, False, True, False]


def test_becomes_never_fires_at_an_episode_start_and_the_shipped_reload_rule():
    assert step("becomes(action == forward)", T2) == [False, True, False, False, False, False, False, True]
    ok = step("not becomes(action == forward) or prev(action) == reload", T2)
    assert ok == [True] * 8
    assert step("changed(action)", T2) == [False, True, False, True, False, True, True, True]
    assert step("first", T2) == [True, False, False, False, True, False, False, False]
    assert step("last", T2) == [False, False, False, True, False, False, False, True]
    assert step("step == 2", T2) == [False, False, True, False, False, False, True, False]


def test_windows_are_inclusive_and_cut_at_the_episode_end():
    # within(k, c): now or one of the next k decisions; recently: now or one of the last k.
    assert step("within(2, action == fire)", T2) == [False, True, True, True, False, False, False, False]
    assert step("within(0, action == fire)", T2) == step("action == fire", T2)
    assert step("recently(1, action == reload)", T2) == [True, True, False, False, False, False, True, True]
    # throughout(k, c): now and each of the next k (as far as the episode goes).
    assert step("throughout(1, action == forward)", T2) == [
        False,
        True,
        False,
        False,
        False,
        False,
        False,
        True,
    ]


def test_percepts_events_numbers_and_nothing():
    t = make_trace(
        [["fire", "fire", "reload"]],
        percepts={"enemy_ahead": [[1, 0, 0]], "ammo": [[2, 1, 0]]},
        events={"kill": [[1, 0, 0]], "miss": [[0, 1, 0]]},
        rewards=[1.0, -2.0, 1.0],
    )
    assert step("action == fire and enemy_ahead", t) == [True, False, False]
    assert step("kill or miss", t) == [True, True, False]
    assert step("ammo * 2 - 1 >= 1", t) == [True, True, False]
    assert step("reward < 0", t) == [False, True, False]
    assert step("ammo / 0 == 0", t) == [True, True, True]  # as in conditions, x / 0 is 0
    assert step("ammo % 2 == 1", t) == [False, True, False]
    # A number before the first decision is nothing: false, and every comparison but != is false.
    assert step("prev(ammo) < 5", t) == [False, True, True]
    assert step("prev(ammo) >= 0", t) == [False, True, True]
    assert step("prev(ammo)", t) == [False, True, True]
    assert step("prev(enemy_ahead)", t) == [False, True, False]
    assert step("not prev(enemy_ahead)", t) == [True, False, True]
    assert step("true", t) == [True, True, True]
    assert step("enemy_ahead + kill == 2", t) == [True, False, False]  # a true condition counts 1


def test_state_names_resolve_against_label_even_when_an_action_has_the_name():
    t = make_trace(
        [["turn_left", "turn_left", "fire", "reload"]],
        labels=[["turn_left", "advance", "root/engage/fire", "root/engage/reload"]],
        shadow=[["turn_left", "forward", "fire", "fire"]],
    )
    assert step("label == turn_left", t) == [True, False, False, False]
    assert step("action == turn_left", t) == [True, True, False, False]
    assert step("turn_left == label", t) == [True, False, False, False]
    assert step("label == prev(label)", t) == [False, False, False, False]
    assert step("action == shadow", t) == [True, False, True, False]
    assert step("in_state(root/engage)", t) == [False, False, True, True]
    assert step("in_state(root/engage/fire)", t) == [False, False, True, False]
    assert step("in_state(advance)", t) == [False, True, False, False]


def test_per_episode_aggregates_and_totals():
    t = make_trace(
        [["fire", "fire", "forward", "reload"], ["forward", "forward"]],
        percepts={"ammo": [[3, 2, 1, 1], [10, 8]]},
        events={"kill": [[1, 1, 0, 0], [0, 0]]},
        totals=[{"friendly_kills": 1, "kills": 2}, {"friendly_kills": 0}],
    )
    assert per_episode("friendly_kills <= 0", t) == [False, True]
    assert per_episode("count(kill) == kills", t) == [True, True]
    assert per_episode("rate(action == forward) == 0.25", t) == [True, False]
    assert per_episode("any(action == fire)", t) == [True, False]
    assert per_episode("all(action == forward)", t) == [False, True]
    assert per_episode("sum(ammo) == 7", t) == [True, False]
    assert per_episode("mean(ammo) == 9", t) == [False, True]
    assert per_episode("min(ammo) == 1 and max(ammo) == 3", t) == [True, False]
    # Nothing (prev() at the start) is left out of a mean, not counted as zero.
    assert per_episode("mean(prev(ammo)) == 2", t) == [True, False]
    assert per_episode("count(becomes(action == forward)) == 1", t) == [True, False]
    assert per_episode("steps == 2", t) == [False, True]


ERRORS = [
    ("actoin == forward", STEP, 0, "unknown name 'actoin' (did you mean 'action'?)"),
    ("action == engage", STEP, 10, "'engage' is not an action but a state; actions are: noop"),
    ("label == forwrd", STEP, 9, "'forwrd' is not a state; states are: advance"),
    ("label == advanse", STEP, 9, "'advanse' is not a state (did you mean 'advance'?)"),
    ("forward", STEP, 0, "'forward' is an action, not a condition; write action == forward"),
    ("action", STEP, 0, "'action' is an action, not a condition"),
    ("action == enemy_ahead", STEP, 7, "cannot compare an action with a number"),
    ("action < reload", STEP, 0, "'action' is an action, not a number for '<'"),
    ("label == action", STEP, 6, "cannot compare a state with an action"),
    ("forward == reload", STEP, 8, "compares two names"),
    ("prevv(action) == reload", STEP, 0, "unknown function 'prevv()' (did you mean 'prev'?)"),
    ("count(kill) > 0", STEP, 0, "count() aggregates an episode: use it in a 'per_episode:' rule"),
    ("prev(action, k) == fire", STEP, 13, "the shift must be a whole number written in the rule"),
    ("prev(action, 0) == fire", STEP, 13, "the shift must be at least 1"),
    ("within(2.5, kill)", STEP, 7, "the window of within() must be a whole number"),
    ("within(kill)", STEP, 0, "takes 2 arguments, got 1"),
    ("in_state(retreat)", STEP, 9, "no state 'retreat'"),
    ("prev(forward) == fire", STEP, 5, "'forward' is an action, not a value that changes"),
    ("action == forward &&  kill", STEP, 18, "unexpected '&&': use 'and'"),
    (
        "friendly_kill <= 0",
        EPISODE,
        0,
        "'friendly_kill' is a per-decision value (did you mean 'friendly_kills'?); a per_episode rule",
    ),
    ("prev(kills) > 0", EPISODE, 0, "prev() works on decisions: put it inside an aggregate"),
    ("count(kill, miss) > 0", EPISODE, 0, "takes 1 argument, got 2"),
    ("count(action) > 0", EPISODE, 6, "'action' is an action, not a condition"),
]


@pytest.mark.parametrize(("text", "scope", "col", "message"), ERRORS)
def test_bad_expressions_are_located_errors(text, scope, col, message):
    with pytest.raises(OpforError) as exc:
        compile_rule_expr(text, scope, HERE)
    (d,) = exc.value.diagnostics
    assert message in d.message
    assert (d.location.path, d.location.line, d.location.col) == ("rules.yaml", 3, 10 + col), d.message
    assert str(d).startswith(f"rules.yaml:3:{10 + col}: error: in rule expression ")


def rules_from(text: str, tmp_path, fsm):
    node = load_yaml_text(text, str(tmp_path / "b.yaml"))
    diags = Diagnostics()
    rules = parse_rules(node["retention"], node.value_loc("retention"), fsm, diags)
    return rules, diags


def test_rule_schema_errors_name_file_line_and_column(tmp_path, fsm):
    text = """retention:
  a:
    when: action == fire
    expct: enemy_ahead
    threshold: 0.9
  b:
    expect: enemy_ahead
  c:
    expect: enemy_ahead
    threshold: 1.5
  d:
    per_episode: friendly_kills <= 0
    expect: kill
    threshold: 1
  e:
    expect: prev(action) == relaod
    threshold: 0.9
    min_triggers: -1
  "bad name":
    expect: true
    threshold: 0.5
  f: 3
"""
    _, diags = rules_from(text, tmp_path, fsm)
    got = [(d.location.line, d.location.col, d.message) for d in diags.errors]
    path = str(tmp_path / "b.yaml")
    assert all(d.location.path == path for d in diags.errors)
    expected = [
        (4, 5, "unknown key 'expct' in rule 'a' (did you mean 'expect'?)"),
        (2, 3, "rule 'a' has no 'expect'"),
        (6, 3, "rule 'b' has no 'threshold'"),
        (10, 16, "'threshold' must be a fraction between 0 and 1"),
        (13, 5, "rule 'd' has both 'per_episode' and 'expect'"),
        (18, 19, "'min_triggers' must be a whole number from 0 to"),
        (16, 29, "'relaod' is not an action (did you mean 'reload'?)"),
        (19, 3, "rule name 'bad name' may hold only"),
        (22, 6, "rule 'f' must be a mapping"),
    ]
    for line, col, message in expected:
        assert any(g[0] == line and g[1] == col and message in g[2] for g in got), (line, col, message, got)


def test_rules_must_be_a_mapping(tmp_path, fsm):
    _, diags = rules_from("retention:\n  - name: x\n    expect: kill\n", tmp_path, fsm)
    (d,) = diags.errors
    assert d.location.line == 2 and "must be a mapping from rule names to rules" in d.message


def test_rule_evaluation_rates_vacuity_min_triggers_and_examples(tmp_path, fsm):
    text = """retention:
  reload-on-forward:
    when: becomes(action == forward)
    expect: prev(action) == reload
    threshold: 0.5
  never:
    when: action == noop
    expect: false
    threshold: 1.0
  need-evidence:
    when: action == noop
    expect: true
    threshold: 0.0
    min_triggers: 1
  clean:
    per_episode: friendly_kills <= 0
    threshold: 0.5
"""
    rules, diags = rules_from(text, tmp_path, fsm)
    assert not diags.errors
    t = make_trace(
        [["reload", "forward", "turn_left", "forward"], ["forward", "fire", "forward"]],
        totals=[{"friendly_kills": 2}, {}],
    )
    reload, never, need, clean = (r.evaluate(t) for r in rules)
    assert (reload.satisfied, reload.triggers, reload.rate, reload.passed) == (1, 3, 1 / 3, False)
    assert reload.per_episode == [0.5, 0.0]
    ex = reload.violations[0]
    assert (ex["episode"], ex["step"], ex["at"]) == (0, 3, 3)
    assert ex["actions"] == ["reload", "forward", "turn_left", "forward"]
    assert never.rate is None and never.passed and "vacuously" in never.reason
    assert need.rate is None and not need.passed and "min_triggers" in need.reason
    assert (clean.rate, clean.passed, clean.violations) == (
        0.5,
        True,
        [{"episode": 0, "seed": 100, "value": 2.0}],
    )
    lo, hi = reload.interval
    assert lo < 1 / 3 < hi


def test_thresholds_override_by_name_and_retain_parses():
    assert parse_retain("reload-on-forward>=0.95") == ("reload-on-forward", 0.95)
    assert parse_retain(" fire-only-at-enemies >= 90% ") == ("fire-only-at-enemies", 0.9)
    for bad in ("reload-on-forward>0.9", "reload-on-forward>=1.5", ">=0.5"):
        with pytest.raises(OpforError):
            parse_retain(bad)


def test_a_failing_rate_never_prints_as_its_threshold():
    from opfor.retention.rules import format_rate

    assert format_rate(0.9496, 0.95) == "94.96%"
    assert format_rate(0.95, 0.95) == "95.0%"
    assert format_rate(0.5, 0.95) == "50.0%"
    assert format_rate(None, 0.95) == "n/a"


def test_unknown_threshold_names_are_errors(fsm):
    from opfor.retention import load_rules

    rules = load_rules(fsm)
    assert apply_thresholds(rules, {"reload-on-forward": 0.5})[0].threshold == 0.5
    with pytest.raises(
        OpforError,
        match=re.escape("no retention rule 'reload-on-froward' (did you mean 'reload-on-forward'?)"),
    ):
        apply_thresholds(rules, {"reload-on-froward": 0.5})


def test_shipped_rules_parse_with_their_locations(fsm, fsm_path):
    from opfor.retention import load_rules

    rules = {r.name: r for r in load_rules(fsm)}
    assert set(rules) >= {"reload-on-forward", "fire-only-at-enemies", "no-friendly-fire"}
    lines = fsm_path.read_text().splitlines()
    for r in rules.values():
        assert lines[r.location.line - 1].strip().startswith(f"{r.name}:")


def test_bad_rule_in_a_behavior_file_fails_the_load(tmp_path, fsm_path):
    from opfor.retention import load_rules

    bad = tmp_path / "bad.yaml"
    bad.write_text(fsm_path.read_text().replace("expect: enemy_ahead", "expect: enemy_ahaed"))
    with pytest.raises(OpforError) as exc:
        load_rules(load_behavior(bad, VOCABULARY))
    (d,) = exc.value.diagnostics
    line = bad.read_text().splitlines()[d.location.line - 1]
    assert line[d.location.col - 1 :].startswith("enemy_ahaed")
    assert "did you mean 'enemy_ahead'?" in d.message


def test_measures_on_hand_made_traces():
    t = make_trace([["forward", "forward", "fire", "reload"]], shadow=[["forward", "reload", "fire", "fire"]])
    ag = agreement(t)
    assert ag.overall == 0.5
    assert ag.confusion[ACTIONS.index("reload"), ACTIONS.index("forward")] == 1
    tr = transitions(t)
    f, fi, rl = (ACTIONS.index(a) for a in ("forward", "fire", "reload"))
    assert tr.counts.sum() == 3 and tr.counts[f, f] == 1 and tr.counts[f, fi] == 1 and tr.counts[fi, rl] == 1
    assert tr.rates[f, f] == 0.5 and math.isnan(tr.rates[rl, f])
    same = fingerprint(tr, tr)
    assert same.divergence == 0.0 and same.action_divergence == 0.0 and same.largest == []
    other = transitions(make_trace([["turn_left", "turn_left", "turn_left"]]))
    apart = fingerprint(tr, other)
    assert apart.divergence == pytest.approx(1.0) and apart.action_divergence == pytest.approx(1.0)
    assert js_divergence(np.array([1, 0]), np.array([1, 1])) == pytest.approx(0.3112781, abs=1e-6)
    lo, hi = wilson_interval(95, 100)
    assert 0.88 < lo < 0.95 < hi < 0.98
    assert wilson_interval(0, 0) is None


def test_trace_shift_never_crosses_episodes():
    t = make_trace([["fire"], ["reload", "forward"]])
    assert t.shift(t.actions, -1, -1).tolist() == [-1, -1, ACTIONS.index("reload")]
    assert t.shift(t.actions, 1, -1).tolist() == [-1, ACTIONS.index("forward"), -1]
    assert t.window_count(np.ones(3, bool), -5, 5).tolist() == [1, 2, 2]


TREE_LABELS = (
    "root/engage/fire",
    "root/patrol/reload",
    "root/patrol/advance",
    "root/patrol/back_off",
    "root/patrol/turn_away",
    "root/patrol/turn_left",
    "root/patrol/turn_right",
    "(default)",
)


def test_every_rule_in_the_documentation_compiles(fsm):
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "retention.md").read_text()
    blocks = re.findall(r"```yaml\n(.*?)```", doc, flags=re.S)
    assert len(blocks) >= 2
    # Tree examples name the reference tree's paths; parsing needs only a vocabulary and labels.
    tree = SimpleNamespace(vocabulary=VOCABULARY, labels=TREE_LABELS)
    for block in blocks:
        diags = Diagnostics()
        if "kind: retention" in block:  # a rules file: checked on its own, any state name accepted
            node = load_yaml_text(block, "docs/retention.md")
            rules = parse_rules(node["rules"], node.location, None, diags, VOCABULARY)
            assert not diags.errors, [str(d) for d in diags.errors]
            continue
        text = block if block.startswith("retention:") else "retention:\n" + block
        node = load_yaml_text(text, "docs/retention.md")
        behavior = tree if "in_state(root/" in block else fsm
        rules = parse_rules(node["retention"], node.location, behavior, diags)
        assert not diags.errors, [str(d) for d in diags.errors]
        assert rules
