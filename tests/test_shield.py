"""The shield: a triggering decision never breaks a shielded rule, overrides are counted, refine trains
behind it, and the ONNX export with the shield acts as the Python agent does."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior
from opfor.cli import main
from opfor.errors import OpforError
from opfor.policies import PolicyAgent, load_run

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
BASE = ArenaConfig()
# Sparse enough that the agent walks, so reload-on-forward triggers often.
ARENA = replace(BASE, name="sparse", size=40.0, soldiers=replace(BASE.soldiers, count=16), episode_steps=300)
RULES = ["reload-on-forward", "fire-only-at-enemies"]


@pytest.fixture(scope="module")
def weak(tmp_path_factory):
    """A barely trained mlp clone: it breaks the authored habits all the time."""
    from opfor.clone import CloneConfig, clone
    from opfor.data import record_dataset
    from opfor.policies import PolicyConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("shield")
    ds = record_dataset(FSM, root / "ds", arena=ARENA, steps=6_000, seed=0, progress=False)
    small = PolicyConfig(kind="mlp-fs", frames=4, hidden=32, layers=1, head_hidden=32)
    run = clone(ds, root / "weak", small, CloneConfig(epochs=1, batch_size=256), progress=False)
    return SimpleNamespace(root=root, run=run.path, dataset=ds)


def _check(agent, episodes=3, seed=5):
    from opfor.retention import evaluate_retention
    from opfor.retention.rules import load_rules

    behavior = load_behavior(FSM, VOCABULARY)
    rules = [r for r in load_rules(behavior) if r.name in RULES]
    return evaluate_retention(agent, behavior, ARENA, episodes, seed, rules=rules)


def test_shield_never_lets_a_triggering_decision_break_its_rule(weak):
    from opfor.refinement.shield import ShieldedAgent, shield_rules

    behavior = load_behavior(FSM, VOCABULARY)
    run = load_run(weak.run)
    bare = _check(PolicyAgent(run, deterministic=False, seed=1))
    assert bare.rule("reload-on-forward").rate < 0.9  # the policy alone breaks the habit
    shielded = ShieldedAgent(
        PolicyAgent(run, deterministic=False, seed=1), behavior, shield_rules(behavior, RULES)
    )
    result = _check(shielded)
    for name in RULES:
        r = result.rule(name)
        assert r.triggers > 10 and r.rate == 1.0, (name, r.triggers, r.rate)
    stats = shielded.stats.to_json()
    assert stats["overrides"] > 0 and stats["decisions"] == sum(e.steps for e in result.episodes)
    assert stats["by_rule"]["reload-on-forward"] > 0 and stats["unavoidable"] == 0


def test_forced_reloads_plays_a_run_behind_the_shield(weak):
    import importlib.util

    spec = importlib.util.spec_from_file_location("forced_reloads", ROOT / "tools" / "forced_reloads.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    bare = tool.measure(str(weak.run), episodes=2, seed=5, sampled=True)
    shielded = tool.measure(str(weak.run), episodes=2, seed=5, sampled=True, shield=["reload-on-forward"])
    assert bare["broken"] > 0 and "overrides" not in bare
    assert shielded["starts"] > 5 and shielded["broken"] == 0 and shielded["rule_rate"] == 1.0
    assert shielded["overrides"] > 0 and shielded["forced_cost"] == 0.0


def test_a_penalised_proposal_costs_its_penalty_behind_the_shield():
    """The arena takes the shield's action, so the proposal, not what was taken, pays --retain-penalty."""
    from opfor.arena import ACTIONS, KillBoxEnv
    from opfor.policies.history import HistoryWrapper
    from opfor.refinement.costs import RuleCosts, penalised_rules
    from opfor.refinement.shield import ShieldWrapper, shield_rules
    from opfor.retention.rules import load_rules

    behavior = load_behavior(FSM, VOCABULARY)
    kept = penalised_rules([r for r in load_rules(behavior) if r.name == "reload-on-forward"])
    shielded = shield_rules(behavior, ["reload-on-forward"])
    costs = RuleCosts(HistoryWrapper(KillBoxEnv(config=ARENA), 4), kept, behavior, 2.0, ARENA)
    env = ShieldWrapper(costs, behavior, shielded, ARENA, charged=[(0, 0)], penalty=2.0)
    env.reset(seed=3)
    seen = []
    for name in ["turn_left", "forward", "forward", "reload", "forward", "turn_left", "forward"]:
        _, _, _, _, info = env.step(ACTIONS.index(name))
        seen.append((info["shield_override"], info["retention_penalty"], float(info["retention_cost"][0])))
    # Each breaking start is overridden and pays 2 (the second one too: the shield took the
    # machine's action, not a reload); the start after a reload is free.
    free, paid = (0.0, 0.0, 0.0), (1.0, 2.0, 1.0)
    assert seen[:5] == [free, paid, paid, free, free] and seen[6] == paid


def test_shield_refuses_rules_it_cannot_enforce(tmp_path):
    from opfor.refinement.shield import shield_rules

    text = FSM.read_text() + (
        "\n  kills-when-firing:\n    when: action == fire\n    expect: kill\n    threshold: 0.5\n"
        "\n  reload-soon:\n    when: magazine_empty\n    expect: within(2, action == reload)\n"
        "    threshold: 0.5\n"
    )
    path = tmp_path / "b.yaml"
    path.write_text(text)
    behavior = load_behavior(path, VOCABULARY)
    with pytest.raises(OpforError, match="reads kill, the outcome of the decision itself"):
        shield_rules(behavior, ["kills-when-firing"])
    with pytest.raises(OpforError, match="looks ahead"):
        shield_rules(behavior, ["reload-soon"])
    with pytest.raises(OpforError, match="is per episode"):
        shield_rules(behavior, ["no-friendly-fire"])
    with pytest.raises(
        OpforError, match=r"no retention rule 'reload-on-froward' \(did you mean 'reload-on-forward'"
    ):
        shield_rules(behavior, ["reload-on-froward"])


def test_refine_with_the_shield_trains_and_tests_the_shielded_policy(weak, tmp_path, capsys):
    out = tmp_path / "r"
    options = (
        "--steps 1024 --envs 2 --n-steps 256 --critic-warmup-steps 0 --eval-every 1024 --eval-episodes 2"
    )
    options += " --final-episodes 2 --stochastic-eval --no-progress --gate-only"
    options += " --shield reload-on-forward --retain reload-on-forward>=0.99"
    args = ["refine", str(weak.run), "--out", str(out), *options.split()]
    assert main(args) == 0, capsys.readouterr().err
    assert "shield overrides" in capsys.readouterr().err
    m = load_run(out).metrics
    assert m["test"]["retention"]["reload-on-forward"]["rate"] == 1.0 and m["test"]["shield_overrides"] > 0
    assert m["test_other_mode"]["retention"]["reload-on-forward"]["rate"] in (None, 1.0)
    assert "shield_override_rate" in (out / "evaluations.csv").read_text().splitlines()[0]


def test_the_shields_graph_computes_what_the_python_shield_does(weak):
    """Percepts, the state machine's step and every candidate's verdict, decision by decision,
    on a trajectory of sampled actions (so the rules trigger and break often)."""
    import numpy as np

    from opfor.arena import ACTIONS, KillBoxEnv, PerceptReader, episode_seed
    from opfor.refinement.online import DecisionChecker
    from opfor.refinement.shield import shield_rules
    from opfor.refinement.shield_graph import ShieldedActingPolicy
    from opfor.retention.check import shadow_of

    behavior = load_behavior(FSM, VOCABULARY)
    rules = shield_rules(behavior, RULES)
    graph = ShieldedActingPolicy(load_run(weak.run).policy, behavior, rules, ARENA)
    shadow, checker, reader = shadow_of(behavior), DecisionChecker(rules, behavior), PerceptReader(ARENA)
    env, rng = KillBoxEnv(config=ARENA), np.random.default_rng(0)
    broken_seen = 0
    for k in range(2):
        obs, _ = env.reset(seed=episode_seed(9, k))
        shadow.reset()
        checker.reset()
        carried = graph.initial_state(1)
        for _ in range(150):
            percepts = reader.read(obs)
            t = torch.from_numpy(obs)[None]
            np.testing.assert_allclose(graph.percepts(t)[0].numpy(), percepts, rtol=0, atol=1e-12)
            want = shadow.act(percepts)
            got, state, time, pending = graph.machine(
                graph.percepts(t), carried["behavior_state"], carried["time_in_state"], carried["pending"]
            )
            assert (int(got[0]), int(state[0])) == (want, shadow.label_index)
            breaks = graph.rules(carried["history"], graph.percepts(t), got, state)[0].numpy()
            expected = [
                checker.would_break(a, want, shadow.label_index, percepts).any() for a in range(len(ACTIONS))
            ]
            np.testing.assert_array_equal(breaks, expected)
            broken_seen += int(breaks.any())
            action = int(rng.integers(len(ACTIONS)))
            checker.record(action, want, shadow.label_index, percepts, 0, 0.0)
            row = torch.tensor([[1.0, action, want, shadow.label_index, *percepts]], dtype=torch.float64)
            carried = {
                "behavior_state": state,
                "time_in_state": time,
                "pending": pending,
                "history": torch.cat([carried["history"][:, 1:], row[:, None]], dim=1),
            }
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    assert broken_seen > 20


def test_export_with_the_shield_acts_as_the_python_agent(weak, tmp_path, capsys):
    path = tmp_path / "shielded.onnx"
    args = ["export", str(weak.run), "--onnx", str(path), "--shield", "reload-on-forward"]
    assert main([*args, "--check-steps", "200"]) == 0
    out = capsys.readouterr().out
    assert "onnxruntime chose the Python ShieldedAgent's action at 200 of 200 decisions" in out
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert '"reload-on-forward"' in meta["opfor.shield.rules"] and "history" in meta["opfor.shield.initial"]
    assert main(["export", str(weak.run), "--onnx", str(tmp_path / "x.onnx"), "--behavior", str(FSM)]) == 1
    assert "--behavior is the shield's behavior; it needs --shield RULE" in capsys.readouterr().err


def test_retention_checks_the_shielded_policy_as_it_ships(weak, tmp_path, capsys):
    import json

    out = tmp_path / "report"
    args = ["retention", str(weak.run), "--behavior", str(FSM), "--episodes", "3", "--seed", "5"]
    assert main([*args, "--stochastic", "--out", str(out), "--shield", "reload-on-forward"]) in (0, 3)
    printed = capsys.readouterr().out
    checked = json.loads((out / "retention.json").read_text())["sources"][1]
    assert checked["name"] == "weak (sampled) + shield"
    rule = {r["name"]: r for r in checked["rules"]}["reload-on-forward"]
    assert rule["triggers"] > 10 and rule["rate"] == 1.0, rule
    assert "shield: " in printed and " overrides in " in printed
    behavior_args = ["retention", str(FSM), "--behavior", str(FSM), "--episodes", "1"]
    assert main([*behavior_args, "--out", str(tmp_path / "b"), "--shield", "reload-on-forward"]) == 1
    assert "--shield wraps a policy run" in capsys.readouterr().err


def test_in_training_a_proposal_the_shield_overrides_is_charged_to_the_constraint(weak):
    """The arena takes the shield's action, the constraint sees the verdict on the policy's proposal."""
    import numpy as np

    from opfor.policies import make_env
    from opfor.refinement.costs import RuleCosts
    from opfor.refinement.shield import ShieldWrapper, shield_rules

    behavior = load_behavior(FSM, VOCABULARY)
    rules = shield_rules(behavior, ["reload-on-forward"])
    run = load_run(weak.run)

    def wrap(env):
        return ShieldWrapper(RuleCosts(env, rules, behavior, 0.0, ARENA), behavior, rules, ARENA, [(0, 0)])

    env = make_env(run.policy_config, 1, arena=ARENA, seed=3, wrapper=wrap)
    env.reset()
    forward = VOCABULARY.actions.index("forward")
    turn = VOCABULARY.actions.index("turn_left")
    shield = env.envs[0]
    charged = overridden = 0
    taken = []
    for t in range(300):
        # Turn, then step forward twice: every start forward skips the reload.
        _, _, _, infos = env.step(np.array([forward if t % 3 else turn]))
        info = infos[0]
        taken.append(shield.shield.checker.rows[-1][0] if shield.shield.checker.rows else None)
        if info["shield_override"]:
            overridden += 1
            assert info["retention_cost"][0] == 1.0 and info["retention_trigger"][0] == 1.0
            assert info["retention_allowed"].sum() == 1  # the correction's target: what was let through
        charged += int(info["retention_cost"][0])
    assert 50 < overridden <= 200 and charged == overridden
    # Without the policy's probabilities the stand-in makes the next step forward keep the rule
    # (a reload), so the shield does not hold the arena in a loop of stand-ins (a noop was first).
    assert VOCABULARY.actions.index("noop") not in taken
    env.close()


def test_the_shielded_export_skips_void_actions_as_the_python_agent(weak, tmp_path):
    """A policy made to prefer reloading, and one made to prefer firing (so its magazine empties),
    cloned from a behavior that never reloads twice in a row: the exported graph never proposes a
    reload right after a reload or a dry fire, and chooses the Python ShieldedAgent's action at
    every decision."""
    import copy

    import numpy as np

    from opfor.arena import KillBoxEnv
    from opfor.arena.killbox import FIRE, RELOAD
    from opfor.export import check_shielded_export, export_onnx
    from opfor.refinement.shield import shield_rules

    behavior = load_behavior(FSM, VOCABULARY)
    rules = shield_rules(behavior, ["reload-on-forward"])
    for preferred in (RELOAD, FIRE):
        run = copy.deepcopy(load_run(weak.run))
        run.void_repeated_reload = True  # as a clone of a behavior that never reloads twice in a row
        with torch.no_grad():
            run.policy.action_net.bias[preferred] += 8.0
        path = export_onnx(run, tmp_path / f"prefers-{preferred}.onnx", shield=(behavior, rules))
        c = check_shielded_export(run, path, behavior, rules, 300)
        assert c["agree"] == c["total"] == 300, (preferred, c)
        agent = PolicyAgent(run)
        env = KillBoxEnv(config=run.arena)
        obs, _ = env.reset(seed=1)
        taken = []
        for _ in range(300):
            taken.append(agent.act(obs))
            obs, *_ = env.step(taken[-1])
        taken = np.array(taken)
        assert not ((taken[1:] == RELOAD) & (taken[:-1] == RELOAD)).any()
        assert env.stats.dry_fires == 0
