"""Retention as a constraint of PPO: the PID-Lagrangian multiplier, cost advantages, logging, learning.

The learning check uses a behavior whose habit costs reward and cannot be avoided: it reloads
before every turn towards an enemy (a reload with a full magazine costs 2), in a small arena
full of enemies where turning is the job. Plain PPO trades the reloads away; constrained PPO
keeps them.
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from refine_helpers import TINY_ENEMIES

from opfor.cli import main
from opfor.policies import load_run
from opfor.refinement import RefineConfig, refine, with_overrides
from opfor.refinement.config import ConstraintConfig
from opfor.refinement.constraint import PIDLagrangian, RetentionConstraint

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"


# -- the multiplier ---------------------------------------------------------------------------------


def test_plain_lagrangian_step_rises_while_violated_and_falls_back_to_zero():
    """kp = kd = 0: lambda <- max(0, lambda + ki * (rate - allowed)), one step per rollout."""
    pid = PIDLagrangian(ConstraintConfig(ki=2.0, lambda_max=0.0))
    allowed = 0.05
    rates = [0.30, 0.30, 0.15, 0.05] + [0.0] * 15
    lambdas = [pid.update(r - allowed) for r in rates]
    expected, lam = [], 0.0
    for r in rates:
        lam = max(0.0, lam + 2.0 * (r - allowed))
        expected.append(lam)
    assert lambdas == pytest.approx(expected)
    assert lambdas[0] < lambdas[1] < lambdas[2]  # rises while the rule is broken beyond its allowance
    assert lambdas[3] == pytest.approx(lambdas[2])  # at the allowance it holds
    assert lambdas[4] < lambdas[3]  # within it, it falls ...
    assert lambdas[-1] == 0.0 and min(lambdas) == 0.0  # ... back to 0, and never below


def test_pid_terms_respond_faster_and_still_return_to_zero():
    """The proportional and derivative terms add to the integral while the error rises."""
    plain = PIDLagrangian(ConstraintConfig(ki=1.0, lambda_max=0.0))
    pid = PIDLagrangian(ConstraintConfig(ki=1.0, kp=5.0, kd=5.0, ema=0.5, d_delay=2, lambda_max=0.0))
    errors = [0.2, 0.2, 0.2] + [-0.05] * 40
    a = [plain.update(e) for e in errors]
    b = [pid.update(e) for e in errors]
    assert all(y > x for x, y in zip(a[:3], b[:3], strict=True))
    # The integrals are the same; the P term's average of the error decays, D is 0 once it falls.
    assert pid.integral == pytest.approx(plain.integral)
    assert b[-1] == 0.0 and a[-1] == 0.0


def test_multiplier_is_capped_and_leaves_the_cap_as_soon_as_the_rule_holds():
    pid = PIDLagrangian(ConstraintConfig(ki=10.0, lambda_max=5.0))
    lambdas = [pid.update(e) for e in [0.5] * 10 + [-0.01]]
    assert max(lambdas) == 5.0 and lambdas[-2] == 5.0
    assert lambdas[-1] == pytest.approx(4.9)  # no wound-up integral to work off first


def test_multiplier_state_round_trips():
    pid = PIDLagrangian(ConstraintConfig(ki=1.0, kp=2.0, kd=1.0, d_delay=3))
    for e in (0.1, 0.3, -0.1):
        pid.update(e)
    again = PIDLagrangian(ConstraintConfig(ki=1.0, kp=2.0, kd=1.0, d_delay=3))
    again.load_state_dict(pid.state_dict())
    assert again.update(0.2) == pid.update(0.2)


# -- the combined advantage -------------------------------------------------------------------------


def _fake_model(n_steps: int, n_envs: int, advantages: np.ndarray):
    from gymnasium import spaces

    from opfor.policies import PolicyConfig, build_policy

    obs_space = spaces.Box(0.0, 1.0, (5,), np.float32)
    policy = build_policy(
        PolicyConfig(kind="mlp", hidden=8, layers=1, head_hidden=8), obs_space, spaces.Discrete(3)
    )
    buf = SimpleNamespace(
        buffer_size=n_steps,
        n_envs=n_envs,
        obs_shape=(1, 5),
        observations=np.random.default_rng(0).random((n_steps, n_envs, 1, 5), dtype=np.float32),
        episode_starts=np.zeros((n_steps, n_envs), np.float32),
        advantages=advantages.copy(),
    )
    return SimpleNamespace(
        policy=policy,
        rollout_buffer=buf,
        _last_obs=np.zeros((n_envs, 1, 5), np.float32),
        _last_episode_starts=np.zeros(n_envs, bool),
        warming_up=False,
    )


def test_cost_advantage_and_combined_advantage():
    """cost_gamma 0: A_cost = cost - V_cost; PPO's advantage (A_r - lambda A_cost) / (1 + lambda)
    (the reward advantage as it is: standardize_reward is the next test's)."""
    rule = SimpleNamespace(name="r", threshold=0.9)
    n_steps, n_envs = 8, 2
    a_reward = np.linspace(-1, 1, n_steps * n_envs, dtype=np.float32).reshape(n_steps, n_envs)
    model = _fake_model(n_steps, n_envs, a_reward)
    ppo = SimpleNamespace(batch_size=4, n_epochs=1)
    c = RetentionConstraint(
        [rule],
        model.policy,
        ConstraintConfig(ki=1.0, lambda_init=0.5, charge_back=0),
        n_steps,
        n_envs,
        ppo,
    )
    for t in range(n_steps):
        broken = t in (2, 5)
        infos = [{"retention_cost": np.array([float(broken)]), "retention_trigger": np.array([1.0])}, {}]
        infos[1] = {"retention_cost": np.array([0.0]), "retention_trigger": np.array([float(t % 2)])}
        c.on_step(t, infos, np.zeros(n_envs, bool), model.policy, np.zeros(n_envs, bool))
    obs = model.rollout_buffer.observations.reshape(-1, 1, 5)
    with torch.no_grad():
        v = c.heads(model.policy.extract_features(torch.from_numpy(obs))).numpy().reshape(n_steps, n_envs)
    stats = c.end_rollout(model)
    triggers = n_steps + n_steps // 2
    rate = 2 / triggers
    assert stats["triggers"][0] == triggers and stats["violation_rate"][0] == pytest.approx(rate)
    lam = max(0.0, 0.5 + 1.0 * (rate - 0.1))
    assert stats["lambda"][0] == pytest.approx(lam)
    a_cost = c.costs[..., 0] - v
    expected = (a_reward - lam * a_cost) / (1 + lam)
    np.testing.assert_allclose(model.rollout_buffer.advantages, expected, rtol=1e-5, atol=1e-6)


def _broken_rollout(c, model, n_steps, n_envs, broken_at=(2, 5)):
    for t in range(n_steps):
        infos = [
            {"retention_cost": np.array([float(t in broken_at)]), "retention_trigger": np.array([1.0])}
            for _ in range(n_envs)
        ]
        c.on_step(t, infos, np.zeros(n_envs, bool), model.policy, np.zeros(n_envs, bool))


def test_standardized_reward_advantage_is_mixed_in_its_standard_deviations():
    """standardize_reward: (A_r - mean) / std replaces A_r in the mix, so lambda weighs a break in
    standard deviations of the reward advantage whatever the reward's scale."""
    rule = SimpleNamespace(name="r", threshold=0.9)
    n_steps, n_envs = 8, 2
    a_reward = 40.0 * np.linspace(-1, 1, n_steps * n_envs, dtype=np.float32).reshape(n_steps, n_envs) + 7
    mixes = []
    for scale in (1.0, 100.0):
        model = _fake_model(n_steps, n_envs, scale * a_reward)
        ppo = SimpleNamespace(batch_size=4, n_epochs=1)
        cfg = ConstraintConfig(ki=0.0, lambda_init=2.0, standardize_reward=True)
        c = RetentionConstraint([rule], model.policy, cfg, n_steps, n_envs, ppo)
        _broken_rollout(c, model, n_steps, n_envs)
        obs = model.rollout_buffer.observations.reshape(-1, 1, 5)
        with torch.no_grad():
            v = c.heads(model.policy.extract_features(torch.from_numpy(obs))).numpy().reshape(n_steps, n_envs)
        stats = c.end_rollout(model)
        z = (scale * a_reward - scale * a_reward.mean()) / (scale * a_reward.std())
        expected = (z - 2.0 * (c.costs[..., 0] - v)) / 3.0
        np.testing.assert_allclose(model.rollout_buffer.advantages, expected, rtol=1e-4, atol=1e-5)
        assert stats["reward_advantage_std"][0] == pytest.approx(scale * a_reward.std(), rel=1e-5)
        mixes.append(model.rollout_buffer.advantages.copy())
    np.testing.assert_allclose(mixes[0], mixes[1], rtol=1e-4, atol=1e-5)  # the reward's scale is gone


def test_the_multiplier_holds_still_during_the_critic_warm_up():
    """A rollout whose update trains only the critic leaves lambda where it was (no windup on an error
    the policy cannot act on); the violation rate is still measured, and the next rollout steps."""
    rule = SimpleNamespace(name="r", threshold=0.9)
    n_steps, n_envs = 8, 2
    model = _fake_model(n_steps, n_envs, np.zeros((n_steps, n_envs), np.float32))
    ppo = SimpleNamespace(batch_size=4, n_epochs=1)
    cfg = ConstraintConfig(ki=1.0, hold_in_warmup=True)
    c = RetentionConstraint([rule], model.policy, cfg, n_steps, n_envs, ppo)
    model.warming_up = True
    for _ in range(3):
        _broken_rollout(c, model, n_steps, n_envs, broken_at=range(n_steps))  # every decision broken
        stats = c.end_rollout(model)
        assert stats["lambda"][0] == 0.0 and stats["violation_rate"][0] == 1.0
    model.warming_up = False
    _broken_rollout(c, model, n_steps, n_envs, broken_at=range(n_steps))
    assert c.end_rollout(model)["lambda"][0] == pytest.approx(0.9)  # one step: ki * (1.0 - 0.1)
    # Without the setting the warm-up's rollouts step it as any other.
    c = RetentionConstraint([rule], model.policy, ConstraintConfig(ki=1.0), n_steps, n_envs, ppo)
    model.warming_up = True
    _broken_rollout(c, model, n_steps, n_envs, broken_at=range(n_steps))
    assert c.end_rollout(model)["lambda"][0] == pytest.approx(0.9)


def test_a_broken_rule_is_charged_to_the_decisions_before_it_in_its_episode():
    """charge_back 1: the decision before the break (the skipped reload) shares its cost; not across
    an episode start, and not past the rollout's first decision. The rate counts each break once."""
    rule = SimpleNamespace(name="r", threshold=0.9)
    n_steps, n_envs = 8, 2
    model = _fake_model(n_steps, n_envs, np.zeros((n_steps, n_envs), np.float32))
    ppo = SimpleNamespace(batch_size=4, n_epochs=1)
    c = RetentionConstraint([rule], model.policy, ConstraintConfig(charge_back=1), n_steps, n_envs, ppo)
    broken = {(0, 0), (3, 0), (5, 1), (6, 1)}
    starts = {(5, 1)}  # arena 1's decision 5 opens a new episode
    for t in range(n_steps):
        infos = [
            {"retention_cost": np.array([float((t, i) in broken)]), "retention_trigger": np.array([1.0])}
            for i in range(n_envs)
        ]
        c.on_step(
            t, infos, np.zeros(n_envs, bool), model.policy, np.array([(t, i) in starts for i in range(2)])
        )
    expected = np.zeros((n_steps, n_envs))
    for t, i in broken:
        expected[t, i] += 1
    expected[2, 0] += 1  # the decision before the break at 3
    expected[5, 1] += 1  # 6's break reaches back to 5, the episode's first; 5's own reaches nowhere
    np.testing.assert_array_equal(c.charges[..., 0], expected)
    stats = c.end_rollout(model)
    assert stats["violation_rate"][0] == pytest.approx(len(broken) / (n_steps * n_envs))


def test_the_correction_step_moves_probability_to_the_actions_that_keep_the_rule():
    """At the decisions that broke the rule, -log pi(allowed) falls; with lambda 0 there is nothing to do."""
    rule = SimpleNamespace(name="r", threshold=0.9)
    n_steps, n_envs = 8, 2
    model = _fake_model(n_steps, n_envs, np.zeros((n_steps, n_envs), np.float32))
    ppo = SimpleNamespace(batch_size=4, n_epochs=4)
    cfg = ConstraintConfig(lambda_init=2.0, ki=0.0, correction=10.0)
    c = RetentionConstraint([rule], model.policy, cfg, n_steps, n_envs, ppo)
    allowed = np.array([True, False, False])
    for t in range(n_steps):
        broken = t % 3 == 0
        info = {"retention_cost": np.array([float(broken)]), "retention_trigger": np.array([1.0])}
        infos = [
            dict(info, retention_allowed=allowed) if broken else info,
            {**info, "retention_cost": np.zeros(1)},
        ]
        c.on_step(t, infos, np.zeros(n_envs, bool), model.policy, np.zeros(n_envs, bool))
    c.end_rollout(model)
    obs = torch.as_tensor(model.rollout_buffer.observations[[0, 3, 6], 0])
    before = model.policy.get_distribution(obs).distribution.probs[:, 0]
    stats = c.correct(model.policy, learning_rate=1e-3, max_grad_norm=0.5)
    after = model.policy.get_distribution(obs).distribution.probs[:, 0]
    assert stats["decisions"] == 3 and stats["loss_after"] < stats["loss_before"]
    assert (after > before).all()
    free = RetentionConstraint([rule], model.policy, replace(cfg, lambda_init=0.0), n_steps, n_envs, ppo)
    for t in range(n_steps):
        info = {"retention_cost": np.ones(1), "retention_trigger": np.ones(1), "retention_allowed": allowed}
        free.on_step(t, [info, info], np.zeros(n_envs, bool), model.policy, np.zeros(n_envs, bool))
    free.end_rollout(model)
    assert free.correct(model.policy, 1e-3, 0.5) == {}


# -- the expected cost ------------------------------------------------------------------------------


def test_clipped_expected_cost_is_the_weighted_probability_clipped_as_ppo_clips():
    """Its value is sum_i w_i P(breaking rule i); no gradient where pi fell below (1 - clip) * pi_old,
    the full slope where it is inside the clip or above it; the log form's slope is p / (1 - P)."""
    from opfor.refinement.constraint import clipped_expected_cost

    old = torch.tensor([[0.5, 0.3, 0.2], [0.5, 0.3, 0.2]])
    # Rule 0 is broken by action 1, rule 1 by actions 1 and 2.
    breaking = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [0.0, 1.0]]] * 2)
    weights = torch.tensor([1.0, 0.5])
    probs = torch.tensor([[0.5, 0.3, 0.2], [0.62, 0.2, 0.18]], requires_grad=True)
    loss = clipped_expected_cost(probs, old, breaking, weights, clip=0.1)
    # Row 2: action 1 fell to 0.2 < 0.27 (clipped at 0.27); action 2 at 0.18 is inside the clip.
    assert loss.item() == pytest.approx(((0.3 + 0.5 * 0.5) + (0.27 + 0.5 * 0.45)) / 2)
    loss.backward()
    np.testing.assert_allclose(probs.grad.numpy(), [[0.0, 0.75, 0.25], [0.0, 0.0, 0.25]])
    probs.grad = None
    log = clipped_expected_cost(probs, old, breaking, weights, clip=0.1, log=True)
    assert log.item() == pytest.approx(
        (-np.log(0.7) - 0.5 * np.log(0.5) - np.log(0.73) - 0.5 * np.log(0.55)) / 2, rel=1e-5
    )
    log.backward()
    np.testing.assert_allclose(
        probs.grad.numpy(),
        [[0.0, (1 / 0.7 + 0.5 / 0.5) / 2, 0.5 / 0.5 / 2], [0.0, 0.0, 0.5 / 0.55 / 2]],
        rtol=1e-5,
    )


def test_the_actions_priced_at_a_decision_are_those_that_break_the_rule_there():
    """info["retention_breaking"] of the action taken is the cost charged for it; stepping forward
    after a turn breaks reload-on-forward, after a reload it does not."""
    from opfor.arena import ACTIONS, VOCABULARY, KillBoxEnv
    from opfor.behavior import load_behavior
    from opfor.policies.history import HistoryWrapper
    from opfor.refinement.costs import RuleCosts
    from opfor.retention import load_rules

    behavior = load_behavior(FSM, VOCABULARY)
    kept = [r for r in load_rules(behavior) if r.name == "reload-on-forward"]
    env = RuleCosts(HistoryWrapper(KillBoxEnv(config=ARENA), 4), kept, behavior, 0.0, ARENA, True)
    env.reset(seed=3)
    forward = ACTIONS.index("forward")
    script = ["turn_left", "forward", "reload", "forward", "turn_left", "forward", "forward"]
    rng = np.random.default_rng(0)
    script += [ACTIONS[i] for i in rng.integers(len(ACTIONS), size=200)]
    breaks_forward = []
    for name in script:
        a = ACTIONS.index(name)
        *_, info = env.step(a)
        assert info["retention_breaking"].shape == (len(ACTIONS), 1)
        assert info["retention_breaking"][a, 0] == bool(info["retention_cost"][0])
        # Only a step forward can break this rule.
        assert not np.delete(info["retention_breaking"][:, 0], forward).any()
        breaks_forward.append(bool(info["retention_breaking"][forward, 0]))
    assert breaks_forward[:7] == [False, True, False, False, False, True, False]
    assert 0 < sum(breaks_forward) < len(script)


def test_the_expected_cost_joins_ppos_loss_and_lowers_the_probability_of_breaking(habit, tmp_path):
    """With every advantage zeroed and no value loss, only the expected cost moves the policy: one
    update takes probability from the actions that would break the rule at the rollout's decisions."""
    from opfor.refinement.loop import Refinement, _Callback
    from opfor.refinement.plan import make_plan

    cfg = quick(
        steps=1024,
        critic_warmup__steps=0,
        retain__rules=["reload-before-turn>=0.9"],
        constraint__lambda_init=5.0,
        constraint__ki=0.0,
        constraint__expected_cost=3.0,
        ppo__learning_rate=1e-3,
        ppo__target_kl=0.0,
        ppo__vf_coef=0.0,
        ppo__anneal_lr=False,  # annealed, the run's only update would have a learning rate of 0
    )
    refinement = Refinement(make_plan(load_run(habit.clone), tmp_path / "e", cfg), None, False, False, None)
    refinement.next_eval = refinement.next_checkpoint = 10**9  # no evaluation point, no checkpoint
    model = refinement.model
    c = model.constraint
    end_rollout = c.end_rollout
    seen = {}

    def expected(obs: torch.Tensor, breaking: torch.Tensor) -> float:
        with torch.no_grad():
            return float((model.policy.get_distribution(obs).distribution.probs * breaking).sum())

    def then_zero(m):
        stats = end_rollout(m)
        buf = m.rollout_buffer
        buf.advantages[:] = 0.0  # neither the reward nor the sampled cost moves the policy now
        seen["obs"] = torch.as_tensor(buf.observations.reshape(-1, *buf.obs_shape))
        seen["breaking"] = torch.from_numpy(
            c.breaking[..., 0].reshape(len(seen["obs"]), -1).astype(np.float32)
        )
        seen["before"] = expected(seen["obs"], seen["breaking"])
        return stats

    c.end_rollout = then_zero
    model.learn(total_timesteps=1024, callback=_Callback(refinement))
    assert seen["breaking"].sum() > 0 and seen["before"] > 0
    assert c.expected_losses and c.expected_losses[0] > 0
    assert expected(seen["obs"], seen["breaking"]) < 0.97 * seen["before"]
    assert "evaluate_actions" not in vars(model.policy) and "_get_samples" not in vars(model.rollout_buffer)


def test_the_expected_cost_needs_a_constrained_rule_it_can_price(tmp_path):
    from opfor.errors import OpforError
    from opfor.refinement.config import check_config

    with pytest.raises(OpforError, match="no rule is constrained"):
        check_config(with_overrides(RefineConfig(), {"constraint.expected_cost": 1.0}))


# -- a constrained refinement ---------------------------------------------------------------------------

ARENA = TINY_ENEMIES
TURN_RULE = """\
  reload-before-turn:
    description: Whenever it starts turning towards an enemy, it has just reloaded.
    when: becomes(action == turn_left) or becomes(action == turn_right)
    expect: prev(action) == reload
    threshold: 0.9

"""


def _reload_before_turn_behavior(path: Path) -> Path:
    text = FSM.read_text()
    for state in ("turn_left", "turn_right"):
        text = text.replace(f"    action: {state}\n", f"    action: {state}\n    on_enter: reload\n", 1)
    text = text.replace("retention:\n", "retention:\n" + TURN_RULE, 1)
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def habit(tmp_path_factory):
    """A recording of a behavior that reloads before every turn, and a clone that keeps the habit."""
    from opfor.clone import CloneConfig, clone
    from opfor.data import load_dataset, record_dataset
    from opfor.policies import PolicyConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("constraint")
    behavior = _reload_before_turn_behavior(root / "turn_reload.yaml")
    ds = load_dataset(
        record_dataset(behavior, root / "ds", arena=ARENA, steps=40_000, seed=0, progress=False)
    )
    # The raw window (frame_features=0), the network this test was sized with.
    small = PolicyConfig(kind="mlp-fs", frames=4, hidden=64, layers=2, head_hidden=64, frame_features=0)
    run = clone(ds, root / "clone", small, CloneConfig(epochs=6, batch_size=256), progress=False)
    return SimpleNamespace(root=root, behavior=behavior, clone=run.path)


def test_a_clone_keeps_the_double_reload_its_behavior_authored(habit):
    """The habit machine reloads on entering a turn, often right after a reload: its clone does not
    treat a second reload as void, so an agent plays what the designer wrote."""
    from opfor.data import load_dataset, reloads_after_reload
    from opfor.policies import PolicyAgent

    run = load_run(habit.clone)
    again = reloads_after_reload(load_dataset(habit.root / "ds"))
    assert again == run.metrics["behavior_reloads_after_reload"] > 1000
    assert not run.void_repeated_reload and not PolicyAgent(run).skip_repeated_reload


QUICK = {
    "envs": 4,
    "ppo.n_steps": 256,
    "critic_warmup.steps": 1024,
    "eval.every": 2048,
    "eval.episodes": 5,
    "eval.final_episodes": 5,
    "eval.deterministic": False,
}


def quick(**overrides) -> RefineConfig:
    """The quick settings with some replaced (keys as in RefineConfig, dots as double underscores)."""
    return with_overrides(RefineConfig(), QUICK | {k.replace("__", "."): v for k, v in overrides.items()})


def test_constraint_is_logged_in_evaluations_tensorboard_and_metrics(habit, tmp_path, capsys):
    out = tmp_path / "r"
    args = [
        "refine",
        str(habit.clone),
        "--out",
        str(out),
        "--steps",
        "2048",
        "--envs",
        "4",
        "--n-steps",
        "256",
    ]
    args += [
        "--critic-warmup-steps",
        "0",
        "--eval-every",
        "1024",
        "--eval-episodes",
        "2",
        "--final-episodes",
        "2",
    ]
    args += ["--retain", "reload-before-turn>=0.99", "--retain", "no-friendly-fire>=0.5", "--no-progress"]
    assert main(args) in (0, 3)
    err = capsys.readouterr().err
    assert "no-friendly-fire: gated, not constrained: rule 'no-friendly-fire' is per episode" in err
    assert "λ reload-before-turn" in err
    with open(out / "evaluations.csv") as f:
        rows = list(csv.DictReader(f))
    assert {"lambda:reload-before-turn", "violation:reload-before-turn", "cost:reload-before-turn"} <= set(
        rows[0]
    )
    assert rows[0]["lambda:reload-before-turn"] == "0.0000" and rows[0]["violation:reload-before-turn"] == ""
    assert float(rows[-1]["violation:reload-before-turn"]) >= 0.0
    m = load_run(out).metrics["constraint"]
    assert m["rules"] == ["reload-before-turn"] and "no-friendly-fire" in m["gated_only"]
    assert m["settings"]["cost_gamma"] == 0.0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (tb,) = (out / "tb").iterdir()
    tags = EventAccumulator(str(tb)).Reload().Tags()["scalars"]
    assert {"constraint/lambda/reload-before-turn", "constraint/violation_rate/reload-before-turn"} <= set(
        tags
    )


def test_gate_only_builds_no_constraint(habit, tmp_path):
    cfg = quick(steps=1024, retain__rules=["reload-before-turn>=0.9"], retain__constrain=False)
    run = refine(habit.clone, tmp_path / "g", cfg, progress=False, lines=False)
    assert (
        run.metrics["constraint"]["rules"] == []
        and "lambda:" not in (tmp_path / "g/evaluations.csv").read_text()
    )


@pytest.mark.slow
def test_constrained_ppo_keeps_a_habit_plain_ppo_drops(habit, tmp_path):
    """Fast PPO settings make the drift quick; the multiplier holds the rule against it."""
    fast = {
        "steps": 12288,
        "ppo__learning_rate": 1e-3,
        "ppo__target_kl": 0.0,
        "ppo__clip_range": 0.2,
        "eval__every": 12288,
        "eval__final_episodes": 2,
        "retain__rules": ["reload-before-turn>=0.95"],
    }
    plain = refine(
        habit.clone, tmp_path / "p", quick(**fast, retain__constrain=False), progress=False, lines=False
    )
    # The shipped constraint settings (ki 10, multipliers from 0, capped at 5, undiscounted cost).
    kept = refine(habit.clone, tmp_path / "c", quick(**fast), progress=False, lines=False)

    def last_rate(run):
        return run.metrics["evaluations"][-1]["rules"]["reload-before-turn"]["rate"]

    start = plain.metrics["evaluations"][0]["rules"]["reload-before-turn"]["rate"]
    assert start >= 0.97  # the clone keeps the habit
    assert last_rate(plain) < 0.85, last_rate(plain)  # plain PPO trades it away
    assert last_rate(kept) >= 0.92, last_rate(kept)
    lam = kept.metrics["evaluations"][-1]["constraint"]["reload-before-turn"]["lambda"]
    assert lam > 2.0  # the multiplier rose from 0 to hold it


def test_forced_reloads_prices_nothing_for_the_machine_and_counts_its_starts():
    import importlib.util

    spec = importlib.util.spec_from_file_location("forced_reloads", ROOT / "tools" / "forced_reloads.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    m = tool.measure(str(FSM), episodes=2, seed=0, sampled=False)
    assert m["starts"] > 10 and m["kept"] == m["starts"] and m["broken"] == 0 and m["rule_rate"] == 1.0
    assert m["forced_cost"] == 0.0 and m["return_if_kept_at_most"] == m["return"]
    assert 0 < m["kept_unseen"] < m["kept"] and m["wasted_reloads"] > 0
    # What the return is made of, from the arena's events and rewards.
    made_of = m["kills"] + m["paid_reloads"] - 2 * (m["misses"] + m["wasted_reloads"])
    assert m["return"] == pytest.approx(made_of - 4 * m["friendly_kills"] - 10 * m["wall_hits"])
    assert 0 < m["kills"] <= 50 and m["rule_rate_lo"] <= m["rule_rate"] <= m["rule_rate_hi"]
