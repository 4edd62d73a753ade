"""opfor refine: settings and their errors, the gate, critic warm-up, BC, determinism, resume, CLI, learning.

Everything runs in a small enemy-only arena (30 m, 24 soldiers, 200-decision episodes) where
the reference state machine scores ~46 and a clone of 40k of its decisions ~40, so that a
refinement of a few thousand decisions says something.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from refine_helpers import TINY_ENEMIES

from opfor.cli import main
from opfor.errors import OpforError
from opfor.policies import load_run
from opfor.refinement import EvalPoint, RefineConfig, choose, load_refine_config, refine, with_overrides
from opfor.typedconfig import to_plain

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"

ARENA = TINY_ENEMIES

# Small and quick: rollouts of 4 x 256 decisions, evaluation every 2 rollouts.
QUICK = {
    "envs": 4,
    "ppo.n_steps": 256,
    "critic_warmup.steps": 1024,
    "eval.every": 2048,
    "eval.episodes": 10,
    "eval.final_episodes": 10,
}


def quick(**overrides) -> RefineConfig:
    """The quick settings with some replaced (keys as in RefineConfig, dots as double underscores)."""
    return with_overrides(RefineConfig(), QUICK | {k.replace("__", "."): v for k, v in overrides.items()})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 40k-decision recording of the FSM, a good mlp clone of it and a deliberately weak one."""
    from opfor.clone import CloneConfig, clone
    from opfor.data import load_dataset, record_dataset
    from opfor.policies import PolicyConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("refine")
    ds = load_dataset(record_dataset(FSM, root / "ds", arena=ARENA, steps=40_000, seed=0, progress=False))
    small = PolicyConfig(kind="mlp", hidden=64, layers=2, head_hidden=64)
    good = clone(ds, root / "good", small, CloneConfig(epochs=6, batch_size=256), progress=False)
    # One epoch at a learning rate 100x too small: a nearly uniform policy that has seen the data.
    weak = clone(ds, root / "weak", small, CloneConfig(epochs=1, batch_size=256, lr=1e-5), progress=False)
    arena_file = root / "arena.yaml"
    arena_file.write_text(yaml.safe_dump({"kind": "arena", **to_plain(ARENA)}))
    return SimpleNamespace(root=root, dataset=ds, good=good.path, weak=weak.path, arena_file=arena_file)


# -- settings ----------------------------------------------------------------------------------


def test_config_file_unknown_keys_are_located(tmp_path):
    path = tmp_path / "refine.yaml"
    path.write_text("steps: 1000\nppo:\n  learnin_rate: 0.001\nbogus: 1\n")
    with pytest.raises(OpforError) as err:
        load_refine_config(path)
    text = str(err.value)
    assert f"{path}:3:3: error: unknown key 'ppo.learnin_rate' (did you mean 'learning_rate'?)" in text
    assert f"{path}:4:1: error: unknown key 'bogus'" in text


def test_config_file_bad_values(tmp_path):
    path = tmp_path / "refine.yaml"
    path.write_text("steps: -5\nppo:\n  gamma: 1.5\n  n_epochs: many\n")
    with pytest.raises(OpforError) as err:
        load_refine_config(path)
    text = str(err.value)
    assert f"{path}:1:8: error: 'steps' must be at least 1, got -5" in text
    assert "'ppo.gamma' must be at most 1.0, got 1.5" in text
    assert "'ppo.n_epochs' must be an integer, got 'many'" in text


def test_config_relations_are_checked(tmp_path):
    path = tmp_path / "refine.yaml"
    path.write_text("envs: 2\nppo:\n  n_steps: 64\n  batch_size: 256\nselect: worst\n")
    with pytest.raises(OpforError) as err:
        load_refine_config(path)
    assert "'ppo.batch_size' (256) is larger than a rollout (ppo.n_steps 64 x envs 2 = 128)" in str(err.value)
    assert "'select' must be one of best, best-both, last, got 'worst'" in str(err.value)
    path.write_text("select: best-both\n")
    with pytest.raises(
        OpforError, match=r"scores the points in both modes: set 'eval.both_modes' \(--gate-both"
    ):
        load_refine_config(path)


def test_config_file_round_trip(tmp_path):
    cfg = quick(ppo__learning_rate=3e-4, retain__rules=["reload-on-forward>=0.9"])
    path = tmp_path / "refine.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    assert load_refine_config(path) == cfg


def test_cli_rejects_negative_steps(tiny, tmp_path, capsys):
    assert main(["refine", str(tiny.good), "--out", str(tmp_path / "o"), "--steps", "-5"]) == 1
    assert "--steps must be at least 1, got -5" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_an_entropy_penalty_is_a_setting_within_bounds(tiny, tmp_path, capsys):
    # Below 0 the entropy term sharpens the policy (docs/results.md, tenth session); -0.1 at most.
    assert quick(ppo__ent_coef=-0.01).ppo.ent_coef == -0.01
    assert main(["refine", str(tiny.good), "--out", str(tmp_path / "o"), "--ent-coef", "-0.5"]) == 1
    assert "--ent-coef must be at least -0.1, got -0.5" in capsys.readouterr().err


def test_not_a_clone(tmp_path, capsys):
    (tmp_path / "plain").mkdir()
    with pytest.raises(OpforError, match="not a run directory"):
        refine(tmp_path / "plain", tmp_path / "out", quick())
    assert not (tmp_path / "out").exists()
    assert main(["refine", str(tmp_path / "plain"), "--out", str(tmp_path / "out2")]) == 1
    assert "not a run directory (no run.json)" in capsys.readouterr().err


def test_run_and_from_scratch_exclusive(tiny, tmp_path):
    with pytest.raises(OpforError, match="not both"):
        refine(tiny.good, tmp_path / "o", quick(from_scratch=True))
    with pytest.raises(OpforError, match="no run to refine"):
        refine(None, tmp_path / "o", quick())


def test_bc_from_scratch_needs_a_dataset(tmp_path):
    with pytest.raises(OpforError, match="BC from scratch needs a dataset"):
        refine(None, tmp_path / "o", quick(from_scratch=True, bc__strength=1.0))


# -- the gate ----------------------------------------------------------------------------------


def _point(steps: int, mean: float, rate: float | None = None, threshold: float = 0.95) -> EvalPoint:
    rules = {}
    if rate is not None:
        rules = {"reload-on-forward": {"rate": rate, "threshold": threshold, "passed": rate >= threshold}}
    return EvalPoint(steps, {"mean": mean}, rules)


def test_gate_chooses_best_passing_point():
    points = [_point(0, 30, 0.99), _point(10, 50, 0.97), _point(20, 70, 0.80), _point(30, 45, 0.96)]
    sel = choose(points, "best")
    assert sel.point.steps == 10 and sel.gate_passed
    assert [r["steps"] for r in sel.rejected] == [20]
    assert "refused step 20 (reload-on-forward 80.0% < 95.0%)" in sel.reason
    assert choose(points, "last").point.steps == 30


def test_gate_without_a_passing_point_says_so():
    sel = choose([_point(0, 30, 0.5), _point(10, 40, 0.6)], "best")
    assert sel.point.steps == 10 and not sel.gate_passed
    assert "no evaluation point meets every --retain requirement" in sel.reason


def test_gate_in_both_modes_refuses_a_point_whose_other_mode_breaks_the_rule():
    def point(steps: int, mean: float, argmax: float, sampled: float) -> EvalPoint:
        p = _point(steps, mean, argmax, threshold=0.98)
        r = p.rules["reload-on-forward"]
        other = {"mode": "sampled", "rate": sampled, "triggers": 250, "passed": sampled >= 0.98}
        r["other"], r["passed_in_mode"], r["passed"] = other, r["passed"], r["passed"] and other["passed"]
        return p

    points = [point(0, 50, 1.0, 0.984), point(25, 56, 0.996, 0.971), point(50, 53, 0.97, 0.99)]
    sel = choose(points, "best")
    assert sel.point.steps == 0 and sel.gate_passed
    assert "step 25 (reload-on-forward (sampled) 97.1% < 98.0%)" in sel.reason
    assert points[2].failures == ["reload-on-forward 97.0% < 98.0%"]


def test_gate_best_both_ranks_points_by_the_mean_of_both_modes():
    def point(steps: int, argmax: float, sampled: float, rate: float = 0.99) -> EvalPoint:
        p = _point(steps, argmax, rate)
        p.summary["mean_other_mode"] = sampled
        return p

    points = [point(0, 66, 60), point(10, 64, 65), point(20, 70, 70, rate=0.5), point(30, 63, 66)]
    assert choose(points, "best").point.steps == 0
    sel = choose(points, "best-both")
    assert sel.point.steps == 10 and sel.gate_passed
    assert "highest mean return over both modes of the 3 of 4 evaluation points" in sel.reason
    assert [r["steps"] for r in sel.rejected] == [20]


def test_evaluation_points_in_both_modes(tiny, tmp_path):
    """--gate-both-modes: each point plays the episodes sampled beside argmax, on the line and in the csv."""
    from opfor.refinement.evaluation import Evaluator

    behavior, rules = _rules(FSM)
    rule = [r for r in rules if r.name == "reload-on-forward"]
    policy = load_run(tiny.good).policy
    summary, verdicts = Evaluator(ARENA, 2, 0, behavior, rule, True, both_modes=True)(policy, tiny.good)
    sampled_summary, sampled = Evaluator(ARENA, 2, 0, behavior, rule, False)(policy, tiny.good)
    v = verdicts["reload-on-forward"]
    assert v["other"]["mode"] == "sampled" and v["other"]["rate"] == sampled["reload-on-forward"]["rate"]
    assert summary["mean_other_mode"] == sampled_summary["mean"]
    assert v["passed"] == (v["passed_in_mode"] and sampled["reload-on-forward"]["passed"])
    no_rules, _ = Evaluator(ARENA, 2, 0, both_modes=True)(policy, tiny.good)
    assert no_rules["mean_other_mode"] == sampled_summary["mean"]
    cfg = quick(
        steps=1024,
        retain__rules=["reload-on-forward>=0.5"],
        retain__constrain=False,
        eval__both_modes=True,
        select="best-both",
    )
    run = refine(tiny.good, tmp_path / "b", cfg, progress=False, lines=False)
    header = (run.path / "evaluations.csv").read_text().splitlines()[0].split(",")
    assert {"mean_return_other_mode", "rate_other_mode:reload-on-forward"} <= set(header)
    assert run.metrics["evaluations"][0]["rules"]["reload-on-forward"]["other"]["mode"] == "sampled"
    points = [EvalPoint.from_json(p) for p in run.metrics["evaluations"]]
    assert run.metrics["selection"]["steps"] == choose(points, "best-both").point.steps


def test_a_refined_source_chosen_on_the_gates_episodes_gets_a_note(tiny, tmp_path, capsys):
    cfg = quick(steps=1024, eval__every=1024)
    first = refine(tiny.good, tmp_path / "first", cfg, progress=False, lines=False)
    args = ["--steps", "1024", "--envs", "4", "--n-steps", "256", "--critic-warmup-steps", "0"]
    args += ["--eval-every", "1024", "--eval-episodes", "2", "--final-episodes", "2", "--no-progress"]
    assert main(["refine", str(first.path), "--out", str(tmp_path / "same"), *args]) == 0
    err = capsys.readouterr().err
    assert f"note: {first.path} was chosen on the evaluation episodes of seed 1000, which this gate" in err
    assert "--eval-seed N" in err
    assert (
        main(["refine", str(first.path), "--out", str(tmp_path / "fresh"), "--eval-seed", "2000", *args]) == 0
    )
    assert "note:" not in capsys.readouterr().err
    # A clone was chosen on no evaluation episodes.
    assert main(["refine", str(tiny.good), "--out", str(tmp_path / "clone"), *args]) == 0
    assert "note:" not in capsys.readouterr().err


def test_without_requirements_best_return_ties_to_earliest():
    sel = choose([_point(0, 30), _point(10, 40), _point(20, 40)], "best")
    assert sel.point.steps == 10 and sel.gate_passed and sel.rejected == []


# -- mechanics ---------------------------------------------------------------------------------


def _state(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path / "policy.safetensors"))


def test_a_requirement_never_triggered_is_not_met(tiny, tmp_path):
    """A policy cannot pass the gate by never entering the situation a rule is about."""
    from opfor.refinement.evaluation import Evaluator

    path = tmp_path / "idle_rule.yaml"
    path.write_text(
        FSM.read_text()
        + "\n  idle-reloads:\n    when: action == noop\n    expect: prev(action) == reload\n"
        + "    threshold: 0.5\n"
    )
    behavior, rules = _rules(path)
    rule = [r for r in rules if r.name == "idle-reloads"]
    _, verdicts = Evaluator(ARENA, 2, 0, behavior, rule, True)(load_run(tiny.good).policy, tiny.good)
    assert verdicts["idle-reloads"]["triggers"] == 0 and verdicts["idle-reloads"]["passed"] is False


def test_critic_warmup_trains_only_the_value_head(tiny, tmp_path, monkeypatch):
    from opfor.refinement.evaluation import Evaluator

    played = []
    evaluate = Evaluator.__call__
    monkeypatch.setattr(Evaluator, "__call__", lambda e, *a: played.append(e.seed) or evaluate(e, *a))
    run = refine(
        tiny.good,
        tmp_path / "r",
        quick(steps=2048, critic_warmup__steps=4096, select="last"),
        progress=False,
        lines=False,
    )
    before, after = _state(tiny.good), _state(run.path)
    value_head = [k for k in before if k.startswith(("value_net.", "mlp_extractor.value_net."))]
    assert value_head
    for key in before:
        if key in value_head:
            continue
        assert torch.equal(before[key], after[key]), f"{key} changed during the critic warm-up"
    assert any(not torch.equal(before[k], after[k]) for k in value_head)
    # The policy acted alike at both points (0 and 2048), so the second reuses the first's rollouts.
    points = run.metrics["evaluations"]
    assert [p["steps"] for p in points] == [0, 2048] and points[0]["summary"] == points[1]["summary"]
    assert played.count(quick().eval.seed) == 1, played


def test_bc_regulariser_pulls_towards_the_dataset(tiny):
    from opfor.clone import WindowSource, batch_loss, epoch_batches
    from opfor.refinement import BCConfig
    from opfor.refinement.ppo import BCRegulariser

    ds = tiny.dataset
    policy = load_run(tiny.weak).policy
    source = WindowSource(ds, 1, 0.99)
    rows = source.rows(ds.test_episodes)
    held_out = list(epoch_batches(source, rows, False, 4096, np.random.default_rng(0)))

    def test_loss() -> float:
        with torch.no_grad():
            return float(np.mean([float(batch_loss(policy, b, 0.0)[1]) for b in held_out]))

    bc = BCRegulariser(
        policy,
        source,
        source.rows(ds.train_episodes),
        BCConfig(strength=2.0, anneal_steps=1000),
        base_lr=1e-3,
        batches_per_update=10,
        seed=0,
    )
    assert bc.strength(0) == 2.0 and bc.strength(500) == 1.0 and bc.strength(1000) == 0.0
    bc.boost = 0.5
    assert bc.strength(1000) == 0.5
    bc.boost = 0.0
    start = test_loss()
    for _ in range(5):
        stats = bc.update(0, max_grad_norm=0.5)
    assert stats["strength"] == 2.0 and 0.0 <= stats["accuracy"] <= 1.0
    assert test_loss() < start - 0.2
    assert bc.update(1000, max_grad_norm=0.5) == {"strength": 0.0}


def test_same_seed_same_result(tiny, tmp_path):
    cfg = quick(steps=3072, select="last", bc__strength=0.5, bc__batches=2, eval__every=1024)
    a = refine(tiny.good, tmp_path / "a", cfg, progress=False, lines=False)
    b = refine(tiny.good, tmp_path / "b", cfg, progress=False, lines=False)
    assert _without_times(a.metrics) == _without_times(b.metrics)
    sa, sb = _state(a.path), _state(b.path)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], v) for k, v in _state(tiny.good).items())
    c = refine(tiny.good, tmp_path / "c", with_overrides(cfg, {"seed": 1}), progress=False, lines=False)
    assert not all(torch.equal(sa[k], v) for k, v in _state(c.path).items())


def _without_times(metrics: dict) -> list[dict]:
    return [{k: v for k, v in p.items() if k != "seconds"} for p in metrics["evaluations"]]


def test_run_dir_outputs(tiny, tmp_path):
    from stable_baselines3 import PPO

    run = refine(tiny.good, tmp_path / "r", quick(steps=2048), progress=False, lines=False)
    for name in (
        "policy.zip",
        "policy.safetensors",
        "policy.json",
        "metrics.json",
        "run.json",
        "evaluations.csv",
    ):
        assert (run.path / name).is_file(), name
    assert not (run.path / "checkpoints").exists()
    assert any((run.path / "tb").rglob("events.out.tfevents.*"))
    rows = (run.path / "evaluations.csv").read_text().splitlines()
    assert rows[0].startswith(
        "steps,episodes,mean_return,median_return,max_return,min_return,std_return,kills,"
    )
    assert "friendly_kills,wall_hits" in rows[0]
    assert [int(r.split(",")[0]) for r in rows[1:]] == [0, 2048]
    m = json.loads((run.path / "metrics.json").read_text())
    assert m["made_by"] == "opfor refine" and m["source_run"] == str(tiny.good)
    assert m["test"]["episodes"] == 10 and m["reference"]["behavior"] == "killbox"
    assert m["test"]["deterministic"] and not m["test_other_mode"]["deterministic"]
    assert m["selection"]["steps"] in (0, 2048)
    info = json.loads((run.path / "run.json").read_text())
    assert info["made_by"] == "opfor refine" and info["dataset"]["sha256"] == tiny.dataset.sha256
    model = PPO.load(run.path / "policy.zip", device="cpu")
    assert model.n_steps == 256 and model.n_epochs == 4
    assert model.lr_schedule(1.0) == pytest.approx(1e-4) and model.lr_schedule(0.5) == pytest.approx(5e-5)
    # the refined run is itself a run: refine it again
    again = refine(run.path, tmp_path / "r2", quick(steps=1024), progress=False, lines=False)
    assert again.metrics["source_run"] == str(run.path)


def test_out_dir_guards(tiny, tmp_path):
    with pytest.raises(OpforError, match="already holds a finished run"):
        refine(tiny.good, tiny.weak, quick(steps=1024))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(OpforError, match="is not a refinement's directory"):
        refine(tiny.good, tmp_path / "other", quick(steps=1024))


def test_bc_dataset_must_be_the_clones(tiny, tmp_path):
    from opfor.data import load_dataset, record_dataset

    other = load_dataset(
        record_dataset(FSM, tmp_path / "other-ds", arena=ARENA, steps=1000, seed=5, progress=False)
    )
    run_json = json.loads((tiny.good / "run.json").read_text())
    moved = tmp_path / "moved-clone"
    moved.mkdir()
    for f in tiny.good.iterdir():
        if f.is_file():
            (moved / f.name).write_bytes(f.read_bytes())
    run_json["dataset"]["path"] = str(other.path)
    (moved / "run.json").write_text(json.dumps(run_json))
    with pytest.raises(OpforError, match=r"is not the dataset .* was cloned from"):
        refine(moved, tmp_path / "o", quick(steps=1024, bc__strength=1.0))
    # naming a dataset explicitly is the user's choice
    run = refine(
        moved,
        tmp_path / "o2",
        quick(steps=1024, bc__strength=1.0, bc__dataset=str(other.path)),
        progress=False,
        lines=False,
    )
    assert run.metrics["steps"] == 1024


def test_bc_rows_are_the_actions_and_their_neighbours_in_the_same_episode(tiny):
    from opfor.clone import WindowSource
    from opfor.refinement.ppo import bc_rows

    source = WindowSource(tiny.dataset, 1, 0.99)
    rows = source.rows(tiny.dataset.train_episodes)
    reloads = bc_rows(source, rows, ["reload"])
    assert len(reloads) and (source.actions[reloads] == 6).all()
    assert len(reloads) == (source.actions[rows] == 6).sum()
    near = bc_rows(source, rows, ["reload"], context=2)
    assert set(reloads) <= set(near) and np.isin(near, rows).all()
    for r in near:
        # every chosen row is within 2 steps of a reload of its own episode
        lo, hi = max(r - 2, source.first[r]), r + 3
        window = np.arange(lo, hi)
        window = window[(window < len(source.first)) & (source.first[window] == source.first[r])]
        assert (source.actions[window] == 6).any()


def test_bc_restricted_to_actions_teaches_only_those(tiny, tmp_path):
    """BC on the reload steps alone makes a near-uniform policy reload where the machine reloads."""
    from opfor.clone import WindowSource, predict_actions

    ds = tiny.dataset
    source = WindowSource(ds, 1, 0.99)
    rows = source.rows(ds.test_episodes)
    reload_rows = rows[source.actions[rows] == 6]
    cfg = quick(
        steps=1024,
        select="last",
        critic_warmup__steps=0,
        bc__strength=20.0,
        bc__batches=40,
        bc__actions=["reload"],
        ppo__learning_rate=1e-5,
    )
    run = refine(tiny.weak, tmp_path / "o", cfg, progress=False, lines=False)
    before = predict_actions(load_run(tiny.weak).policy, source, reload_rows, 4096)
    after = predict_actions(load_run(run.path).policy, source, reload_rows, 4096)
    assert (before == 6).mean() < 0.5 < (after == 6).mean()
    with pytest.raises(OpforError, match=r"unknown action 'relaod' \(did you mean 'reload'\?\)"):
        refine(tiny.weak, tmp_path / "o2", quick(steps=1024, bc__strength=1.0, bc__actions=["relaod"]))
    with pytest.raises(OpforError, match="no training step of the dataset has the action"):
        refine(tiny.weak, tmp_path / "o3", quick(steps=1024, bc__strength=1.0, bc__actions=["noop"]))


def _rules(text: str):
    from opfor.arena import VOCABULARY
    from opfor.behavior import load_behavior
    from opfor.retention import load_rules

    return load_behavior(text, VOCABULARY), load_rules(load_behavior(text, VOCABULARY))


def test_retention_penalty_charges_exactly_the_violating_decisions(tmp_path):
    """Starting forward without a reload costs the penalty; with one it costs nothing."""
    from opfor.arena import ACTIONS, KillBoxEnv
    from opfor.policies.history import HistoryWrapper
    from opfor.refinement.costs import RuleCosts, penalised_rules

    behavior, rules = _rules(FSM)
    kept = penalised_rules([r for r in rules if r.name == "reload-on-forward"])
    plain = HistoryWrapper(KillBoxEnv(config=ARENA), 4)
    charged = RuleCosts(HistoryWrapper(KillBoxEnv(config=ARENA), 4), kept, behavior, 5.0, ARENA)
    script = ["turn_left", "forward", "reload", "forward", "turn_left", "forward", "forward"]
    plain.reset(seed=3)
    charged.reset(seed=3)
    costs = []
    for name in script:
        a = ACTIONS.index(name)
        _, r_plain, *_ = plain.step(a)
        _, r_charged, _, _, info = charged.step(a)
        assert r_plain - r_charged == info["retention_penalty"]
        costs.append(info["retention_penalty"])
    assert costs == [0.0, 5.0, 0.0, 0.0, 0.0, 5.0, 0.0]


def test_retention_penalty_refuses_rules_it_cannot_check_as_they_happen(tmp_path):
    from opfor.refinement.costs import penalised_rules

    text = FSM.read_text() + (
        "\n  reload-when-empty:\n    when: magazine_empty\n    expect: within(3, action == reload)\n"
        "    threshold: 0.9\n"
        "\n  late-fire:\n    when: step > 10 and action == fire\n    expect: enemy_ahead\n"
        "    threshold: 0.9\n"
    )
    path = tmp_path / "more_rules.yaml"
    path.write_text(text)
    _, rules = _rules(path)
    by_name = {r.name: r for r in rules}
    assert [r.name for r in penalised_rules(rules[:3])] == ["reload-on-forward", "fire-only-at-enemies"]
    with pytest.raises(OpforError, match="rule 'reload-when-empty' looks ahead"):
        penalised_rules([by_name["reload-when-empty"]])
    with pytest.raises(OpforError, match="rule 'late-fire' reads step"):
        penalised_rules([by_name["late-fire"]])
    with pytest.raises(OpforError, match=r"'retain\.penalty' charges for breaking --retain rules"):
        refine(None, tmp_path / "o", quick(from_scratch=True, retain__penalty=1.0))


# -- resume after a kill -------------------------------------------------------------------------


def test_resume_after_kill(tiny, tmp_path):
    out = tmp_path / "killed"
    args = [
        "refine",
        str(tiny.good),
        "--out",
        str(out),
        "--steps",
        "8192",
        "--envs",
        "4",
        "--n-steps",
        "256",
        "--eval-every",
        "1024",
        "--eval-episodes",
        "4",
        "--final-episodes",
        "4",
        "--no-progress",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "opfor.cli", *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    state_path = out / "checkpoints" / "state.json"
    deadline = time.time() + 90
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        if state_path.exists():
            state = json.loads(state_path.read_text())
            if state["num_timesteps"] >= 2048:
                proc.send_signal(signal.SIGKILL)
                killed_at = state
                break
        time.sleep(0.05)
    proc.wait()
    assert killed_at is not None, proc.stderr.read().decode()[-2000:]
    state = json.loads(state_path.read_text())  # what the kill left: the last checkpoint
    assert not (out / "run.json").exists()
    assert main(args) == 1  # without --resume it refuses to start over
    assert main([*args, "--resume"]) == 0
    m = load_run(out).metrics
    assert m["steps"] == 8192
    steps = [p["steps"] for p in m["evaluations"]]
    assert steps == list(range(0, 8193, 1024))
    # the points from before the kill are the checkpoint's, not re-measured
    for before in state["evaluations"]:
        after = next(p for p in m["evaluations"] if p["steps"] == before["steps"])
        assert after["summary"] == before["summary"] and after["seconds"] == before["seconds"]
    assert m["seconds"] >= state["seconds"]


def test_resume_refuses_other_settings(tiny, tmp_path):
    cfg = quick(steps=4096, eval__every=1024)
    stop = {"at": 0}

    def interrupt(point):
        stop["at"] += 1
        if point.steps >= 1024:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        refine(tiny.good, tmp_path / "r", cfg, progress=False, lines=False, on_eval=interrupt)
    with pytest.raises(OpforError, match=r"other settings: ppo.learning_rate: 0.0 -> 0.001"):
        refine(tiny.good, tmp_path / "r", with_overrides(cfg, {"ppo.learning_rate": 1e-3}), resume=True)
    with pytest.raises(OpforError, match="started from"):
        refine(tiny.weak, tmp_path / "r", cfg, resume=True)
    run = refine(None, tmp_path / "r", None, resume=True, progress=False, lines=False)
    assert run.metrics["steps"] == 4096 and run.metrics["source_run"] == str(tiny.good)


# -- CLI ---------------------------------------------------------------------------------------


def test_cli_json_and_config_file(tiny, tmp_path, capsys):
    config = tmp_path / "refine.yaml"
    config.write_text(yaml.safe_dump(quick(steps=2048).to_dict()))
    out = tmp_path / "r"
    assert (
        main(
            [
                "refine",
                str(tiny.good),
                "--out",
                str(out),
                "--config",
                str(config),
                "--lr",
                "3e-4",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    printed = json.loads(capsys.readouterr().out)
    assert printed["steps"] == 2048 and printed["test"]["episodes"] == 10
    assert load_run(out).info["config"]["refine"]["ppo"]["learning_rate"] == 3e-4


def test_cli_gate_failure_exits_3(tiny, tmp_path, capsys):
    out = tmp_path / "r"
    # The weak clone samples nearly uniformly: it fires at nothing far more than 1 time in 100.
    code = main(
        [
            "refine",
            str(tiny.weak),
            "--out",
            str(out),
            "--steps",
            "1024",
            "--envs",
            "4",
            "--n-steps",
            "256",
            "--eval-every",
            "1024",
            "--eval-episodes",
            "4",
            "--final-episodes",
            "4",
            "--stochastic-eval",
            "--retain",
            "fire-only-at-enemies>=0.99",
            "--no-progress",
        ]
    )
    captured = capsys.readouterr()
    assert code == 3, captured.err
    m = load_run(out).metrics
    assert not m["selection"]["gate_passed"]
    assert "no evaluation point meets every --retain requirement" in m["selection"]["reason"]
    assert all("fire-only-at-enemies" in p["rules"] for p in m["evaluations"])
    assert m["test_retention"]["fire-only-at-enemies"]["rate"] < 0.99
    assert "rate:fire-only-at-enemies" in (out / "evaluations.csv").read_text().splitlines()[0]


def test_cli_unknown_rule(tiny, tmp_path, capsys):
    code = main(["refine", str(tiny.good), "--out", str(tmp_path / "r"), "--retain", "reload-on-fwd>=0.9"])
    assert code == 1
    assert "no retention rule 'reload-on-fwd' (did you mean 'reload-on-forward'?)" in capsys.readouterr().err


def test_cli_from_scratch(tiny, tmp_path, capsys):
    out = tmp_path / "scratch"
    assert (
        main(
            [
                "refine",
                "--from-scratch",
                "--policy",
                "mlp",
                "--arena",
                str(tiny.arena_file),
                "--out",
                str(out),
                "--steps",
                "1024",
                "--envs",
                "4",
                "--n-steps",
                "256",
                "--eval-episodes",
                "2",
                "--final-episodes",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    run = load_run(out)
    assert run.metrics["from_scratch"] and run.metrics["source_run"] is None
    assert run.arena == ARENA and run.policy_config.kind == "mlp"
    assert run.metrics["reference"] is None  # no behavior to compare with
    assert "refined (mlp" in capsys.readouterr().out


# -- learning ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_refinement_improves_a_weak_clone(tiny, tmp_path):
    # Sampled evaluations: PPO improves the policy it samples from; the weak clone's argmax is a
    # single action that a few updates do not move.
    cfg = quick(
        steps=24_576,
        ppo__learning_rate=3e-4,
        eval__every=8192,
        eval__deterministic=False,
        eval__final_episodes=20,
        eval__final_seed=7,
    )
    from opfor.refinement import Evaluator

    run = refine(tiny.weak, tmp_path / "r", cfg, progress=False, lines=False)
    start, _ = Evaluator(ARENA, 20, 7, deterministic=False)(load_run(tiny.weak).policy, tiny.weak)
    end = run.metrics["test"]
    # The weak clone loses ~70 per 200-decision episode to misses; the FSM scores ~46.
    assert end["mean"] > start["mean"] + 25, (start, end)


@pytest.mark.slow
def test_refinement_does_not_collapse_a_good_clone(tiny, tmp_path):
    # The default warm-up is 8 rollouts of 2048; here 2 of 1024.
    cfg = quick(steps=6144, select="last", critic_warmup__steps=2048, eval__episodes=20)
    run = refine(tiny.good, tmp_path / "r", cfg, progress=False, lines=False)
    # killbox_fsm.yaml never reloads twice in a row: its clone, and what is refined from it, void it.
    assert load_run(tiny.good).void_repeated_reload and load_run(run.path).void_repeated_reload
    means = [p["summary"]["mean"] for p in run.metrics["evaluations"]]
    assert means[0] > 35, means  # a good clone to begin with (the FSM scores ~46 here)
    # SB3's stock PPO settings (lr 3e-4, 10 epochs of batch 64, clip 0.2, no KL stop, no warm-up)
    # take this clone from 41.7 to 28.9, 27.0, 28.3 at these points; the defaults hold ~40.
    assert all(m >= means[0] - 8 for m in means), means
