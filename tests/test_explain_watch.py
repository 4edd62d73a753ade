"""See why, and edit while watching (issue 16 section 3).

`opfor run --explain / --trace`, the warning of a behavior stuck on one label, the explanations
`opfor inspect` logs, `opfor watch` on a headless machine, and `opfor show --format svg|png` with
mermaid labels that escape `<` and `>`.
"""

from __future__ import annotations

import io
import json
import shutil
import socket
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from opfor.arena import VOCABULARY
from opfor.behavior import load_behavior
from opfor.cli import main

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
BT = ROOT / "behaviors" / "killbox_bt.yaml"
SMALL = "kind: arena\nsize: 40\nsoldiers: {count: 12}\nepisode_steps: 120\n"


def run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def arena(tmp_path) -> Path:
    path = tmp_path / "small.yaml"
    path.write_text(SMALL)
    return path


def test_explain_counts_where_the_decisions_went(arena, capsys):
    code, out, err = run(
        ["run", FSM, "--arena", arena, "--episodes", "3", "--seed", "2", "--json", "--explain"], capsys
    )
    assert code == 0 and "warning" not in err
    data = json.loads(out)
    explain = data["explain"]
    steps = sum(e["steps"] for e in data["episodes"])
    assert explain["decisions"] == steps
    labels = {row["label"]: row for row in explain["labels"]}
    assert set(labels) == set(load_behavior(FSM, VOCABULARY).labels)
    assert sum(row["decisions"] for row in labels.values()) == steps
    assert abs(sum(row["share"] for row in labels.values()) - 1) < 1e-9
    for row in labels.values():
        if row["visits"]:
            assert row["mean_visit"] == pytest.approx(row["decisions"] / row["visits"])
    # a visit begins an episode (3 of them) or is entered through a transition that fired
    fired = sum(t["count"] for t in explain["transitions"])
    visits = sum(row["visits"] for row in labels.values())
    assert visits - 3 <= fired <= visits
    assert all(t["when"] and t["line"] for t in explain["transitions"])
    # the explained rollout plays the same episodes as a plain one
    code, plain, _ = run(["run", FSM, "--arena", arena, "--episodes", "3", "--seed", "2", "--json"], capsys)
    assert json.loads(plain)["episodes"] == data["episodes"]


def test_trace_says_what_fired_and_the_percepts_that_made_it_true(arena, capsys):
    code, out, _ = run(["run", FSM, "--arena", arena, "--episodes", "1", "--trace", "40", "--json"], capsys)
    assert code == 0
    trace = json.loads(out)["trace"]
    assert len(trace) == 40 and [d["step"] for d in trace] == list(range(40))
    fired = [d for d in trace if d["fired"]]
    assert fired, "40 decisions of the kill-box machine change state"
    d = fired[0]
    assert d["before"] != d["label"] or d["fired"]["what"].startswith("->")
    assert f"because '{d['fired']['when']}' (line {d['fired']['line']}" in d["why"]
    # the values shown are the ones the condition read, and they make it true
    names = [n for n in VOCABULARY.percepts if n in d["fired"]["when"]]
    assert names and all(f"{n}=" in d["why"] for n in names)
    for d in trace:
        assert (d["fired"] is None) == all(
            not c["held"] for c in d["checks"] if c["what"].startswith(("->", "from_any"))
        )
    code, out, _ = run(["run", BT, "--arena", arena, "--episodes", "1", "--trace", "5"], capsys)
    lines = [line for line in out.splitlines() if line.startswith("episode 0 step")]
    assert len(lines) == 5 and all("root/" in line for line in lines)
    assert (
        "held: 'tick == 0 and (blocked_ahead or enemy_left or enemy_right)'" in lines[0]
        or "did not hold" in lines[0]
    )


def test_explain_tables_for_a_tree(arena, capsys):
    code, out, _ = run(["run", BT, "--arena", arena, "--episodes", "1", "--explain"], capsys)
    assert code == 0
    for title in ("where the decisions went", "switches from one path to another", "conditions"):
        assert title in out
    assert "enemy_ahead and not magazine_empty (24)" in out


def test_run_warns_when_a_tree_sits_on_default_action(tmp_path, arena, capsys):
    lazy = tmp_path / "lazy.yaml"
    lazy.write_text(
        "kind: behavior_tree\nname: lazy\ndefault_action: noop\nroot:\n  sequence: root\n  memory: false\n"
        "  children:\n    - condition: enemy_ahead and ammo > 100\n    - action: fire\n"
    )
    code, _, err = run(["run", lazy, "--arena", arena, "--episodes", "1"], capsys)
    assert code == 0
    assert f"{lazy}:3:17: warning: no leaf acted at 100.0% of its 120 decisions" in err
    assert "default_action (noop)" in err and "--trace 20" in err
    stuck = tmp_path / "stuck.yaml"
    stuck.write_text(
        "initial: wait\nstates:\n  wait:\n    action: turn_left\n    transitions:\n"
        "      - {to: go, when: ammo > 100}\n  go: {action: forward}\n"
    )
    code, _, err = run(["run", stuck, "--arena", arena, "--episodes", "1", "--explain"], capsys)
    assert f"{stuck}:3:3: warning: it stayed in 'wait' for 100.0% of its 120 decisions" in err
    code, _, err = run(["run", FSM, "--arena", arena, "--episodes", "2"], capsys)
    assert "warning" not in err
    # eval of a behavior file and a recording say the same
    code, _, err = run(["eval", lazy, "--arena", arena, "--episodes", "1"], capsys)
    assert code == 0 and f"{lazy}:3:17: warning: no leaf acted at 100.0%" in err
    args = ["record", lazy, "--arena", arena, "--out", tmp_path / "data", "--steps", "240", "--workers", "1"]
    code, _, err = run([*args, "--no-progress"], capsys)
    assert code == 0 and f"{lazy}:3:17: warning: no leaf acted at 100.0% of its 240 decisions" in err


def test_run_refuses_a_negative_trace(capsys):
    assert run(["run", FSM, "--trace", "-2"], capsys)[0] == 1


def test_inspect_logs_why_and_the_percepts_of_each_decision(tmp_path, arena, capsys):
    import rerun as rr

    out = tmp_path / "fsm.rrd"
    assert run(["inspect", FSM, "--arena", arena, "--out", out], capsys)[0] == 0
    why, percepts = [], 0
    for chunk in rr.chunk.RrdReader(str(out)).stream():
        if chunk.entity_path == "/a/behavior/why":
            batch = chunk.to_record_batch()
            why += [row[0] for row in batch.column("TextLog:text").to_pylist()]
        elif chunk.entity_path == "/a/percepts" and not chunk.is_static:
            percepts += chunk.num_rows
    steps = json.loads(run(["run", FSM, "--arena", arena, "--episodes", "1", "--json"], capsys)[1])[
        "episodes"
    ][0]["steps"]
    assert len(why) == steps and percepts == steps
    assert any(" -> " in w and "because '" in w for w in why) and any("stayed in" in w for w in why)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_watch_replays_each_save_and_survives_a_broken_one(tmp_path, arena):
    import rerun as rr

    from opfor.inspect.watch import Watch

    path = tmp_path / "b.yaml"
    text = FSM.read_text()
    path.write_text(text)
    out, err = io.StringIO(), io.StringIO()
    saved = tmp_path / "watched.rrd"
    watch = Watch(
        path,
        seed=4,
        arena_path=arena,
        web_port=_free_port(),
        grpc_port=_free_port(),
        save=saved,
        out=out,
        err=err,
    )
    stop = threading.Event()
    thread = threading.Thread(target=watch.run, kwargs={"stop": stop, "interval": 0.05})
    thread.start()

    def wait_for(condition, what: str) -> None:
        # Generous: a replay is an episode logged to rerun, and CI machines can be busy; a hang still ends.
        deadline = time.monotonic() + 300
        while not condition():
            assert time.monotonic() < deadline, f"no {what}: out={out.getvalue()!r} err={err.getvalue()!r}"
            time.sleep(0.05)

    try:
        wait_for(lambda: len(watch.versions) == 1, "first version")
        assert urllib.request.urlopen(watch.url, timeout=10).status == 200  # the web viewer is served
        time.sleep(0.05)
        path.write_text(text.replace("when: blocked_ahead", "when: blocked_ahaed"))  # a broken save
        wait_for(lambda: watch.errors == 1, "error")
        path.write_text(text.replace("time_in_state >= 3", "time_in_state >= 6"))  # a fixed one
        wait_for(lambda: len(watch.versions) == 2, "second version")
    finally:
        stop.set()
        thread.join(timeout=60)
        watch.close()
    assert (
        f"{path}:22:15: error: in condition 'blocked_ahaed': unknown name 'blocked_ahaed'" in err.getvalue()
    )
    assert "not played (fix it and save again; still watching)" in err.getvalue()
    assert "v1: killbox" in out.getvalue() and "v2: killbox" in out.getvalue()
    # both versions reached the stream, on the same seed: the same steps side by side
    rows = {"/v1": 0, "/v2": 0, "/v3": 0}
    for chunk in rr.chunk.RrdReader(str(saved)).stream():
        for prefix in rows:
            if chunk.entity_path == f"{prefix}/behavior/why":
                rows[prefix] += chunk.num_rows
    assert rows["/v1"] == rows["/v2"] == watch.versions[0].results[0].steps and rows["/v3"] == 0
    assert watch.versions[0].results[0].seed == watch.versions[1].results[0].seed


def test_watch_checks_its_arguments(capsys):
    assert run(["watch", FSM, "--seed", "-1"], capsys)[0] == 1
    code, _, err = run(["watch", FSM, "--web-port", "70000"], capsys)
    assert code == 1 and "--web-port must be a port from 1 to 65535" in err


LESS = (
    "initial: a\nstates:\n  a:\n    action: forward\n    transitions:\n      - {to: b, when: ammo < 3}\n"
    "  b:\n    action: reload\n    transitions:\n      - {to: a, when: ammo >= 10 and time_in_state > 1}\n"
)
TREE = (
    "kind: behavior_tree\ndefault_action: noop\nroot:\n  selector: root\n  memory: false\n  children:\n"
    "    - sequence: low\n      memory: false\n      children:\n        - condition: ammo < 3\n"
    "        - action: reload\n    - action: forward\n      until: ammo > 8\n"
)


@pytest.mark.parametrize("text", [LESS, TREE], ids=["machine", "tree"])
def test_mermaid_labels_escape_angle_brackets(text, tmp_path, capsys):
    path = tmp_path / "b.yaml"
    path.write_text(text)
    code, out, _ = run(["show", path], capsys)
    assert code == 0
    assert "ammo #lt; 3" in out and "ammo #gt;" in out
    assert "<" not in out.replace("<br/>", "") and ">" not in out.replace("-->", "").replace("<br/>", "")


needs_dot = pytest.mark.skipif(
    shutil.which("dot") is None, reason="graphviz is not installed (make system-deps installs it as root)"
)


@needs_dot
@pytest.mark.parametrize("behavior", [FSM, BT], ids=["machine", "tree"])
def test_show_draws_svg_and_png(behavior, tmp_path, capsys):
    code, out, _ = run(["show", behavior, "--format", "svg"], capsys)
    assert code == 0 and "<svg" in out and "enemy_ahead and not magazine_empty" in out
    png = tmp_path / "d.png"
    assert run(["show", behavior, "--format", "png", "--out", png], capsys)[0] == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@needs_dot
def test_svg_escapes_what_it_draws(tmp_path, capsys):
    path = tmp_path / "b.yaml"
    path.write_text(LESS)
    code, out, _ = run(["show", path, "--format", "svg"], capsys)
    assert code == 0 and "ammo &lt; 3" in out and "ammo &gt;= 10" in out


def test_show_without_graphviz_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    code, _, err = run(["show", FSM, "--format", "svg"], capsys)
    assert (
        code == 1 and "graphviz's 'dot', which is not installed" in err and "apt-get install graphviz" in err
    )


def test_watch_warns_of_a_version_that_sits_on_default_action(tmp_path, arena):
    from opfor.inspect.watch import Watch

    lazy = tmp_path / "lazy.yaml"
    lazy.write_text(
        "kind: behavior_tree\ndefault_action: noop\nroot:\n  sequence: root\n  memory: false\n"
        "  children:\n    - condition: ammo > 100\n    - action: fire\n"
    )
    err = io.StringIO()
    watch = Watch(lazy, arena_path=arena, serve=False, save=tmp_path / "w.rrd", out=io.StringIO(), err=err)
    try:
        assert watch.poll() is not None
    finally:
        watch.close()
    assert f"{lazy}:2:17: warning: no leaf acted at 100.0% of its 120 decisions" in err.getvalue()
