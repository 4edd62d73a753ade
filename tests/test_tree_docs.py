"""The behavior-tree pages say what the code does: their trees load, their table is what ticks give."""

from __future__ import annotations

import re
from pathlib import Path

from opfor.arena import PERCEPT_NAMES, VOCABULARY
from opfor.behavior import load_behavior
from opfor.behavior.tree import STATUS_NAMES
from opfor.yamlio import load_yaml_file, load_yaml_text

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = (ROOT / "docs" / "behavior-trees.md").read_text()
TUTORIAL = (ROOT / "docs" / "behavior-trees-tutorial.md").read_text()
LETTER = {"INVALID": "-", "SUCCESS": "S", "FAILURE": "F", "RUNNING": "R"}


def yaml_blocks(text):
    return re.findall(r"```yaml\n(.*?)```", text, flags=re.S)


def load(tmp_path, text, name="t.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return load_behavior(path, VOCABULARY)


def test_the_tick_by_tick_table_is_what_the_first_tree_does(tmp_path):
    bt = load(tmp_path, yaml_blocks(REFERENCE)[0])
    section = REFERENCE.split("## Tick by tick")[1].split("\n\n(R running")[0]
    header, _, *rows = [line for line in section.splitlines() if line.startswith("|")]
    columns = [c.strip() for c in header.strip("|").split("|")]
    nodes = {node.name: node for node in bt.nodes() if node.name}
    assert len(rows) == 8
    for row in rows:
        cells = dict(zip(columns, (c.strip() for c in row.strip("|").split("|")), strict=True))
        percepts = [0.0] * len(PERCEPT_NAMES)
        if cells["percepts"] != "–":
            percepts[PERCEPT_NAMES.index(cells["percepts"])] = 1.0
        action = VOCABULARY.actions[bt.act(percepts)]
        got = {name: LETTER[STATUS_NAMES[node.status]] for name, node in nodes.items()}
        want = {name: cells[name] for name in nodes}
        assert (action, bt.label, got) == (cells["action"], cells["label"], want), cells["tick"]


def test_the_reference_trees_load_with_the_labels_it_names(tmp_path):
    first, common, spinner = (b for b in yaml_blocks(REFERENCE) if b.startswith(("kind:", "# behaviors/")))
    assert load(tmp_path, first).labels == (
        "root/engage/fire",
        "root/patrol/reload",
        "root/patrol/advance",
        "root/patrol/turn",
        "(default)",
    )
    (tmp_path / "common.yaml").write_text(common)
    assert load(tmp_path, spinner, "spinner.yaml").labels[:-1] == (
        "root/spin/turn_left",
        "root/again/turn_left",
    )


def test_the_tutorial_builds_the_shipped_tree():
    listing = load_yaml_text(yaml_blocks(TUTORIAL)[-1], "tutorial")
    shipped = load_yaml_file(ROOT / "behaviors" / "killbox_bt.yaml")
    del shipped["retention"]
    assert listing == shipped
    named = re.search(r"```\n(root/engage/fire.*?)```", TUTORIAL, flags=re.S).group(1)
    assert tuple(named.split()) == load_behavior(ROOT / "behaviors" / "killbox_bt.yaml", VOCABULARY).labels


def test_the_tutorials_quoted_mean_is_what_both_behaviors_score():
    from opfor.arena import ArenaConfig
    from opfor.evaluate import BehaviorAgent, rollout, summarize

    quoted = float(re.search(r"mean return ([0-9.]+) over these ten", TUTORIAL).group(1))
    for name in ("killbox_bt.yaml", "killbox_fsm.yaml"):
        b = load_behavior(ROOT / "behaviors" / name, VOCABULARY)
        assert round(summarize(rollout(BehaviorAgent(b), ArenaConfig(), 10, 0))["mean"], 2) == quoted
