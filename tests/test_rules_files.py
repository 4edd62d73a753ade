"""validate checks everything a file holds; rules files (kind: retention) stand alone and are reused.

Issue 16 section 2: retention rules are validated (located, with did-you-mean) by `opfor validate`;
a rules file validates on its own, is included by state machines and trees, and is passed to
`opfor retention --rules`; every label, `(default)` included, can be named in a rule.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from opfor.arena import VOCABULARY
from opfor.behavior import load_behavior
from opfor.cli import main
from opfor.retention import evaluate_retention, load_rules

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"

RULES = """\
kind: retention
description: habits every kill-box variant keeps
rules:
  reload-on-forward:
    when: becomes(action == forward)
    expect: prev(action) == reload
    threshold: 0.95
  engage-fires:
    when: label == engage
    expect: action == fire
    threshold: 0.9
"""


def run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_validate_checks_a_behaviors_rules_located_with_did_you_mean(tmp_path, capsys):
    bad = tmp_path / "b.yaml"
    bad.write_text(
        "initial: advance\nstates:\n  advance: {action: forward}\n  engage: {action: fire}\nretention:\n"
        "  r1:\n    when: label == engag\n    expect: action == fier\n    threshold: 0.9\n"
        "  r2:\n    expct: enemy_ahead\n    threshold: 2\n"
    )
    code, _, err = run(["validate", bad], capsys)
    assert code == 1
    lines = err.splitlines()
    assert f"{bad}:7:20: error: in rule expression 'label == engag': 'engag' is not a state" in err
    assert "(did you mean 'engage'?)" in err
    assert any(line.startswith(f"{bad}:8:23: error:") and "did you mean 'fire'" in line for line in lines)
    assert any(line.startswith(f"{bad}:11:5: error: unknown key 'expct'") for line in lines)
    assert any(line.startswith(f"{bad}:12:16: error: 'threshold' must be a fraction") for line in lines)


def test_a_rules_file_validates_on_its_own(tmp_path, capsys):
    rules = tmp_path / "habits.yaml"
    rules.write_text(RULES)
    code, out, _ = run(["validate", rules], capsys)
    assert code == 0 and f"{rules}: ok (rules file, 2 rules)" in out
    # everything but the states is checked there
    rules.write_text(RULES.replace("action == fire", "action == fier").replace("rules:", "rules:\n  x: 3"))
    code, _, err = run(["validate", rules], capsys)
    assert code == 1
    assert f"{rules}:4:6: error: rule 'x' must be a mapping" in err
    assert f"{rules}:11:23: error:" in err and "'fier' is not an action (did you mean 'fire'?)" in err
    rules.write_text("kind: retention\nrulez: {}\n")
    code, _, err = run(["validate", rules], capsys)
    assert f"{rules}:2:1: error: unknown key 'rulez' in a rules file (did you mean 'rules'?)" in err


def test_behaviors_include_rules_files_and_validate_them_against_their_states(tmp_path, capsys):
    (tmp_path / "rules").mkdir()
    (tmp_path / "rules" / "habits.yaml").write_text(RULES)
    fsm = tmp_path / "fsm.yaml"
    fsm.write_text(FSM.read_text().replace("retention:", "include: [rules/habits.yaml]\nretention:", 1))
    code, _, err = run(["validate", fsm], capsys)
    # the machine's own reload-on-forward and the file's: one name, twice
    assert code == 1
    assert (
        f"{tmp_path / 'rules' / 'habits.yaml'}:4:3: error: rule 'reload-on-forward' is defined twice" in err
    )
    (tmp_path / "rules" / "habits.yaml").write_text(RULES.replace("reload-on-forward", "reload-first"))
    code, out, _ = run(["validate", fsm], capsys)
    assert code == 0 and "5 retention rules" in out
    names = [r.name for r in load_rules(load_behavior(fsm, VOCABULARY))]
    assert names == [
        "reload-on-forward",
        "fire-only-at-enemies",
        "no-friendly-fire",
        "reload-first",
        "engage-fires",
    ]

    # a tree has no state 'engage': the included rule is checked against the tree's labels
    bt = tmp_path / "bt.yaml"
    bt.write_text(
        (ROOT / "behaviors" / "killbox_bt.yaml")
        .read_text()
        .replace("root:", "include: [rules/habits.yaml]\nroot:", 1)
    )
    code, _, err = run(["validate", bt], capsys)
    assert code == 1
    assert re.search(
        rf"{re.escape(str(tmp_path / 'rules' / 'habits.yaml'))}:9:20: error: .*'engage' is not a state", err
    )

    # only rules files can be included by a state machine
    fsm.write_text(FSM.read_text().replace("retention:", "include: [bt.yaml, missing.yaml]\nretention:", 1))
    code, _, err = run(["validate", fsm], capsys)
    assert (
        "'bt.yaml' is not a rules file (kind: behavior_tree)" in err
        and "cannot include 'missing.yaml'" in err
    )


def test_every_label_can_be_named_default_included(tmp_path, capsys):
    tree = tmp_path / "idle.yaml"
    tree.write_text(
        "kind: behavior_tree\ndefault_action: noop\nroot:\n  sequence: root\n  memory: false\n"
        "  children:\n    - condition: enemy_ahead\n    - action: fire\nretention:\n"
        "  mostly-idle:\n    when: label == '(default)'\n    expect: action == noop\n    threshold: 1.0\n"
        "  fires-in-its-leaf:\n    when: in_state('root/fire')\n"
        '    expect: action == "fire"\n    threshold: 1.0\n'
    )
    assert run(["validate", tree], capsys)[0] == 0
    code, out, _ = run(["show", tree, "--labels"], capsys)
    assert out.splitlines() == ["root/fire  label == 'root/fire'", "(default)  label == '(default)'"]
    result = evaluate_retention(tree, tree, episodes=1, seed=0)
    assert result.passed and result.rule("mostly-idle").triggers > 0
    # a quoted name that is no state says which states there are
    tree.write_text(tree.read_text().replace("'(default)'", "'(defualt)'"))
    code, _, err = run(["validate", tree], capsys)
    assert code == 1 and "'(defualt)' is not a state (did you mean '(default)'?)" in err


def test_retention_rules_option_checks_a_rules_file_beside_the_behaviors_own(tmp_path, capsys):
    rules = tmp_path / "habits.yaml"
    rules.write_text(RULES.replace("reload-on-forward", "reload-first"))
    out = tmp_path / "report"
    arena = tmp_path / "small.yaml"
    arena.write_text("kind: arena\nsize: 40\nsoldiers: {count: 12}\nepisode_steps: 100\n")
    args = ["retention", ROOT / "behaviors" / "killbox_bt.yaml", "--behavior", FSM, "--episodes", "1"]
    args += ["--arena", arena]
    code, _, _ = run([*args, "--rules", rules, "--out", out], capsys)
    assert code == 0
    report = json.loads((out / "retention.json").read_text())
    assert [r["name"] for r in report["rules"]] == [
        "reload-on-forward",
        "fire-only-at-enemies",
        "no-friendly-fire",
        "reload-first",
        "engage-fires",
    ]
    # a bad rules file is refused before any rollout, located
    rules.write_text(RULES.replace("label == engage", "label == engaeg"))
    code, _, err = run([*args, "--rules", rules, "--out", tmp_path / "r2"], capsys)
    assert code == 1 and f"{rules}:9:20: error:" in err and "did you mean 'engage'" in err
    assert not (tmp_path / "r2").exists()


def test_the_references_range_column_is_the_configs():
    import dataclasses

    from opfor.arena import ArenaConfig

    text = (ROOT / "docs" / "reference.md").read_text()

    def fields(cls, prefix=""):
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            if dataclasses.is_dataclass(default):
                yield from fields(type(default), f"{prefix}{f.name}.")
            else:
                yield prefix + f.name, f.metadata.get("min"), f.metadata.get("max")

    def shown(x):
        x = int(x) if isinstance(x, float) and x.is_integer() and abs(x) >= 1 else x
        return f"{x:,}" if isinstance(x, int) else f"{x:g}"

    for key, lo, hi in fields(ArenaConfig):
        if lo is None and hi is None:
            continue
        assert re.search(
            rf"\| `{re.escape(key)}` \| \w+ \| `[^`]*` \| {re.escape(shown(lo))} – {re.escape(shown(hi))} \|",
            text,
        ), key


def test_refine_rules_option_lets_retain_name_a_rules_files_rules(tmp_path):
    from opfor.cli import build_parser
    from opfor.refinement.cli import config_from_args
    from opfor.refinement.plan import _requirements

    rules = tmp_path / "habits.yaml"
    rules.write_text(RULES.replace("reload-on-forward", "reload-first"))
    argv = [
        "refine",
        "RUN",
        "--out",
        str(tmp_path / "out"),
        "--rules",
        str(rules),
        "--retain",
        "engage-fires>=0.9",
    ]
    cfg = config_from_args(build_parser("refine").parse_args(argv))
    assert cfg.retain.rules_files == [str(rules)]
    wanted = _requirements(load_behavior(FSM, VOCABULARY), cfg)
    assert [(r.name, r.threshold) for r in wanted] == [("engage-fires", 0.9)]
