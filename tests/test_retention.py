"""Retention end to end: the reference keeps its rules, a machine that never reloads fails, reports agree."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import pytest

from opfor.arena import ArenaConfig
from opfor.cli import main
from opfor.retention import evaluate_retention, load_rules
from opfor.retention.rules import format_rate

# The reference machine with one change: entering advance no longer reloads, so it never reloads
# (and stops firing once its magazine is empty).
NO_RELOAD_EDIT = ("    on_enter: reload\n", "")


@pytest.fixture
def no_reload_path(tmp_path: Path, fsm_path: Path) -> Path:
    """The reference machine without the reload on entering advance (its rules kept)."""
    text = fsm_path.read_text()
    assert text.count(NO_RELOAD_EDIT[0]) == 1
    path = tmp_path / "no_reload.yaml"
    path.write_text(text.replace(*NO_RELOAD_EDIT).replace("name: killbox", "name: no_reload"))
    return path


def test_reference_rollouts_satisfy_the_shipped_rules(fsm):
    # Full-size arena and episodes: the rules are written for it.
    result = evaluate_retention(fsm, fsm, ArenaConfig(), episodes=8, seed=3)
    assert result.passed, [r.reason for r in result.rules]
    for r in result.rules:
        assert r.rate == 1.0 and r.triggers > 0, r.reason
    assert result.rule("reload-on-forward").triggers > 100
    assert result.rule("no-friendly-fire").triggers == 8
    # Beside itself the behavior agrees everywhere, and its states are its shadow's.
    assert result.agreement.overall == 1.0
    assert (result.trace.own_labels == result.trace.labels).all()
    assert result.summary["episodes"] == 8 and len(result.trace) == sum(e.steps for e in result.episodes)


def test_a_machine_that_never_reloads_fails_reload_on_forward(no_reload_path, fsm, small_arena):
    result = evaluate_retention(no_reload_path, fsm, small_arena, episodes=4, seed=0)
    r = result.rule("reload-on-forward")
    assert not r.passed and r.rate == 0.0 and r.triggers > 20
    assert result.failures == ["reload-on-forward"]
    assert result.rule("fire-only-at-enemies").passed
    # The shadow would have reloaded where the copy went straight to forward.
    assert r.violations and all(v["shadow"] == "reload" for v in r.violations)
    assert 0.5 < result.agreement.overall < 1.0
    # Thresholds can be overridden by name, as the refinement gate does.
    lenient = evaluate_retention(
        no_reload_path, fsm, small_arena, 4, 0, thresholds={"reload-on-forward": 0.0}
    )
    assert lenient.passed and lenient.rates["reload-on-forward"] == r.rate


def test_an_agent_protocol_object_is_a_source(fsm, small_arena):
    class AlwaysForward:
        def reset(self) -> None:
            pass

        def act(self, obs, percepts) -> int:
            return 1

    result = evaluate_retention(AlwaysForward(), fsm, small_arena, episodes=2, seed=1)
    assert result.source.kind == "agent"
    # It never changes action, so reload-on-forward never triggers: a vacuous pass, said so.
    r = result.rule("reload-on-forward")
    assert r.rate is None and r.passed and "vacuously" in r.reason
    assert result.transitions.counts.sum() == len(result.trace) - 2


@pytest.fixture
def small_arena_path(tmp_path: Path) -> Path:
    """The conftest's small arena as a file, for the command line."""
    path = tmp_path / "small.yaml"
    path.write_text("kind: arena\nsize: 40.0\nsoldiers:\n  count: 20\nepisode_steps: 200\n")
    return path


def test_cli_report_fails_with_exit_3_and_files_agree(
    no_reload_path, fsm_path, small_arena_path, tmp_path, capsys
):
    out = tmp_path / "report"
    status = main(
        [
            "retention",
            str(no_reload_path),
            "--behavior",
            str(fsm_path),
            "--against",
            str(fsm_path),
            "--arena",
            str(small_arena_path),
            "--episodes",
            "3",
            "--seed",
            "5",
            "--out",
            str(out),
        ]
    )
    assert status == 3
    stdout = capsys.readouterr().out
    assert "no_reload: FAIL (reload-on-forward)" in stdout
    data = json.loads((out / "retention.json").read_text())
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    assert data["passed"] is False and data["episodes"] == 3 and data["seed"] == 5
    roles = [(s["role"], s["name"]) for s in data["sources"]]
    assert roles == [("reference", "killbox (behavior)"), ("checked", "no_reload"), ("checked", "killbox")]
    ref, bad, good = data["sources"]
    assert bad["failures"] == ["reload-on-forward"] and good["passed"] and ref["passed"]
    assert good["fingerprint"]["transition_divergence"] == 0.0
    assert bad["fingerprint"]["transition_divergence"] > 0.0
    # The same numbers in all three files.
    for src in data["sources"]:
        for rule in src["rules"]:
            cell = f"{format_rate(rule['rate'], rule['threshold'])} of {rule['triggers']}"
            assert cell in md and cell in page, (src["name"], rule["name"], cell)
        mean = f"{src['returns']['mean']:.2f}"
        assert f"| {src['name']} | {mean} |" in md and f"<td>{mean}</td>" in page
    for src in (bad, good):
        assert f"{src['agreement']['overall']:.1%}" in md and f"{src['agreement']['overall']:.1%}" in page
    # Self-contained HTML: every plot embedded, nothing fetched.
    assert page.count('src="data:image/png;base64,') == 5
    assert "http://" not in page and "https://" not in page
    for name in ("rules", "states", "transitions", "confusion", "returns"):
        png = out / "plots" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"(plots/{name}.png)" in md
    assert not list(out.glob(".*.tmp*"))


def test_cli_exit_0_when_every_rule_holds_and_retain_overrides(
    no_reload_path, fsm_path, small_arena_path, tmp_path, capsys
):
    args = ["retention", str(no_reload_path), "--behavior", str(fsm_path), "--episodes", "1"]
    args += ["--arena", str(small_arena_path)]
    assert main([*args, "--out", str(tmp_path / "a"), "--retain", "reload-on-forward>=0%"]) == 0
    reference = ["retention", str(fsm_path), "--behavior", str(fsm_path), "--episodes", "1"]
    assert main([*reference, "--arena", str(small_arena_path), "--out", str(tmp_path / "b")]) == 0
    data = json.loads((tmp_path / "a" / "retention.json").read_text())
    assert data["passed"] and data["rules"][0]["threshold"] == 0.0


def test_cli_bad_input_exits_1_with_a_located_message(tmp_path, fsm_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        fsm_path.read_text().replace("when: becomes(action == forward)", "when: becomes(action = forward)")
    )
    assert main(["retention", str(fsm_path), "--behavior", str(bad), "--out", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err
    line = next(i for i, t in enumerate(bad.read_text().splitlines(), 1) if "becomes(action = forward)" in t)
    assert re.search(rf"bad\.yaml:{line}:\d+: error: .*unexpected '=': use '==' to compare", err), err
    assert "Traceback" not in err
    assert (
        main(["retention", str(tmp_path / "nope"), "--behavior", str(fsm_path), "--out", str(tmp_path / "r")])
        == 1
    )
    assert "no such run directory or behavior file" in capsys.readouterr().err
    args = ["retention", str(fsm_path), "--behavior", str(fsm_path), "--out", str(tmp_path / "r")]
    assert main([*args, "--retain", "reload-on-froward>=0.9"]) == 1
    assert "did you mean 'reload-on-forward'" in capsys.readouterr().err
    assert main([*args, "--episodes", "0"]) == 1
    (tmp_path / "file").write_text("")
    assert (
        main(
            [
                "retention",
                str(fsm_path),
                "--behavior",
                str(fsm_path),
                "--episodes",
                "1",
                "--out",
                str(tmp_path / "file"),
            ]
        )
        == 1
    )


def test_shipped_rules_are_the_three_of_the_paper(fsm):
    rules = {r.name: r for r in load_rules(fsm)}
    assert rules["reload-on-forward"].expect == "prev(action) == reload"
    assert rules["fire-only-at-enemies"].when == "action == fire"
    assert rules["no-friendly-fire"].kind == "episode"


@pytest.fixture(scope="module")
def random_run(tmp_path_factory) -> Path:
    """A real run dir: a small, randomly initialised mlp policy for the 40 m arena."""
    policies = pytest.importorskip("opfor.policies")
    import torch
    from gymnasium import spaces

    from opfor.arena import ACTIONS

    base = ArenaConfig()
    arena = replace(base, size=40.0, soldiers=replace(base.soldiers, count=20), episode_steps=150)
    cfg = policies.PolicyConfig(kind="mlp", hidden=32, layers=1, head_hidden=16).resolved()
    torch.manual_seed(0)
    policy = policies.build_policy(cfg, policies.observation_space(arena), spaces.Discrete(len(ACTIONS)))
    out = tmp_path_factory.mktemp("runs") / "random-mlp"
    policies.save_run(out, policy, arena, config={"policy": cfg.to_dict()}, metrics={})
    return out


def test_a_policy_run_dir_is_checked_in_its_own_arena(random_run, fsm_path, tmp_path, capsys):
    out = tmp_path / "report"
    status = main(
        ["retention", str(random_run), "--behavior", str(fsm_path), "--episodes", "2", "--out", str(out)]
    )
    data = json.loads((out / "retention.json").read_text())
    policy = data["sources"][1]
    assert status == (0 if policy["passed"] else 3)
    assert (policy["kind"], policy["name"], policy["path"]) == ("policy", "random-mlp", str(random_run))
    # The run's arena (150-decision episodes), not the default kill-box, for both sources.
    assert data["arena"]["config"]["episode_steps"] == 150
    assert all(e["steps"] <= 150 for s in data["sources"] for e in s["episodes"])
    assert 0.0 <= policy["agreement"]["overall"] <= 1.0
    # Deterministic: the same seed gives the same trace.
    a = evaluate_retention(random_run, fsm_path, episodes=2, seed=4)
    b = evaluate_retention(random_run, fsm_path, episodes=2, seed=4)
    assert (a.trace.actions == b.trace.actions).all() and a.rates == b.rates
    # A policy cannot be checked in an arena whose observations have another size.
    arena = tmp_path / "wide.yaml"
    arena.write_text("kind: arena\nsensor:\n  rays: 13\n")
    capsys.readouterr()
    args = ["retention", str(random_run), "--behavior", str(fsm_path), "--arena", str(arena)]
    assert main([*args, "--episodes", "1", "--out", str(tmp_path / "r2")]) == 1
    assert f"made for an arena with {ArenaConfig().sensor.rays} rays" in capsys.readouterr().err


def test_stochastic_retention_samples_seeded_actions(random_run, fsm_path, tmp_path, capsys):
    """--stochastic samples the policy's actions: seeded, so the same seed gives the same report."""
    from opfor.retention.check import load_source

    def actions(stochastic: bool, seed: int):
        src = load_source(random_run, stochastic=stochastic, seed=seed)
        return evaluate_retention(src, fsm_path, episodes=2, seed=seed).trace.actions

    sampled = actions(True, 4)
    assert (sampled == actions(True, 4)).all() and not (sampled == actions(False, 4)).all()
    args = ["retention", str(random_run), "--behavior", str(fsm_path), "--episodes", "2", "--stochastic"]
    assert main([*args, "--out", str(tmp_path / "r")]) in (0, 3)
    data = json.loads((tmp_path / "r" / "retention.json").read_text())
    assert data["sources"][1]["name"] == "random-mlp (sampled)"


def test_the_tree_and_the_machine_are_the_same_behavior_to_retention(fsm_path, small_arena):
    tree_path = fsm_path.with_name("killbox_bt.yaml")
    # The machine checked against the tree: the tree's rules, the tree as shadow, tree-path states.
    result = evaluate_retention(fsm_path, tree_path, small_arena, episodes=3, seed=2)
    assert result.behavior.kind == "behavior_tree" and result.passed
    assert result.agreement.overall == 1.0
    occupancy = result.label_occupancy
    assert occupancy["root/patrol/advance"] > 0.2 and sum(occupancy.values()) == pytest.approx(1.0)
    back = evaluate_retention(tree_path, fsm_path, small_arena, episodes=3, seed=2)
    assert back.agreement.overall == 1.0 and (back.trace.actions == result.trace.actions).all()


def test_the_shadow_is_built_from_the_loaded_text_not_the_file(tmp_path, fsm_path, small_arena):
    from opfor.retention import load_reference

    path = tmp_path / "fsm.yaml"
    path.write_text(fsm_path.read_text())
    behavior = load_reference(path)
    path.write_text("an edit saved while a refinement runs: not YAML a behavior loader accepts: [")
    result = evaluate_retention(behavior, behavior, small_arena, episodes=1, seed=0)
    assert result.passed and result.agreement.overall == 1.0
