"""Cycle-of-Learning: the combined loss by hand, the memories and their batches, interventions, save/load."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from col_helpers import pendulum_demos, play
from stable_baselines3 import TD3

from opfor.col.algorithm import CoL
from opfor.col.buffers import SumTree, TransitionTable
from opfor.col.dapg import DAPG
from opfor.col.rlpd import EnsembleCritic

TINY = {"policy_kwargs": {"net_arch": [8, 8]}, "batch_size": 8, "pretrain_steps": 0, "device": "cpu"}


def _mlp(
    x: th.Tensor, layers: list[th.nn.Linear], act=th.nn.functional.elu, squash: bool = False
) -> th.Tensor:
    """A forward pass written out from the layers' weights."""
    for i, layer in enumerate(layers):
        x = x @ layer.weight.T + layer.bias
        if i < len(layers) - 1:
            x = act(x)
    return th.tanh(x) if squash else x


def _linears(module: th.nn.Module) -> list[th.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, th.nn.Linear)]


def test_combined_loss_matches_a_hand_computation():
    demos = pendulum_demos(1)
    model = CoL(
        "MlpPolicy", gym.make("Pendulum-v1"), demos, seed=3, lambda_bc=0.7, lambda_a=1.3, lambda_q=0.9, **TINY
    )
    model.lambda_l2 = 0.01
    t = model.table
    t.add_agent(*(np.ones((1, 3)), np.zeros((1, 1)), [2.0], np.zeros((1, 3)), [1.0]))
    batch = t.batch(np.array([0, 1, 2, t.expert_capacity, t.expert_capacity]))
    got = model.losses(batch)

    obs, act, rew, nxt, term = batch[:5]
    actor, actor_t = _linears(model.actor), _linears(model.actor_target)
    q_net, q_net_t = _linears(model.critic), _linears(model.critic_target)
    q = _mlp(th.cat([obs, act], 1), q_net)
    y = rew + 0.99 * (1 - term) * _mlp(th.cat([nxt, _mlp(nxt, actor_t, squash=True)], 1), q_net_t)
    pi = _mlp(obs, actor, squash=True)
    hand = {
        "q": ((q - y.detach()) ** 2).mean(),
        "bc": ((pi[:3] - act[:3]) ** 2).mean(),  # the three expert rows only
        "a": -_mlp(th.cat([obs, pi], 1), q_net).mean(),
        "l2_actor": 0.5 * sum((m.weight**2).sum() for m in actor),
        "l2_critic": 0.5 * sum((m.weight**2).sum() for m in q_net),
    }
    for name, value in hand.items():
        assert float(got[name].detach()) == pytest.approx(float(value.detach()), rel=1e-5), name
    total = (
        0.7 * hand["bc"] + 1.3 * hand["a"] + 0.9 * hand["q"] + 0.01 * (hand["l2_actor"] + hand["l2_critic"])
    )
    assert float((got["actor"] + got["critic"]).detach()) == pytest.approx(float(total.detach()), rel=1e-5)

    # L_A moves the actor only: the critic's gradient is that of λ_Q·L_Q1 + λ_L2·L2(critic) alone.
    (got["actor"] + got["critic"]).backward()
    expected = th.autograd.grad(0.9 * hand["q"] + 0.01 * hand["l2_critic"], list(model.critic.parameters()))
    for p, g in zip(model.critic.parameters(), expected, strict=True):
        assert th.allclose(p.grad, g, atol=1e-6)


def test_nstep_returns_follow_each_trajectory_to_its_end_within_its_memory():
    t = TransitionTable(obs_dim=1, act_dim=1, buffer_size=6, expert_capacity=6)
    # One demonstration episode of 3 steps (the last terminal), rewards 1, 2, 3.
    t.add_demonstrations([[0], [1], [2]], np.zeros((3, 1)), [1, 2, 3], [[1], [2], [3]], [0, 0, 1])
    # Interventions: two consecutive steps, a hand-back, one more step.
    for o, r in ((10, 5), (11, 6), (20, 7)):
        t.add_expert([[o]], [[0]], [r], [[o + 1]], [0])
    # Agent: an episode cut by its time limit after 3 steps (100-102), then one from 200 on; the
    # ring of 6 rows keeps t2..t7, the two newest (t6, t7) in the rows of the two oldest.
    for i, o in enumerate((100, 101, 102, 200, 201, 202, 203, 204)):
        t.add_agent([[o]], [[0]], [i + 1], [[o + 1]], [0])
    a = t.expert_capacity
    rows = np.array([0, 1, 2, 3, 5, a + 5, a, a + 1, a + 2])  # demo 0-2, interventions, t5 t6 t7 t2
    ns = t.nstep(rows, 3, 0.5)
    assert ns.rewards.ravel().tolist() == [2.75, 3.5, 3.0, 8.0, 7.0, 11.5, 11.0, 8.0, 3.0]
    assert ns.next_observations.ravel().tolist() == [3, 3, 3, 12, 21, 205, 205, 205, 103]
    assert ns.terminated.ravel().tolist() == [1, 1, 1, 0, 0, 0, 0, 0, 0]
    assert ns.discounts.ravel().tolist() == [0.125, 0.25, 0.5, 0.25, 0.5, 0.125, 0.25, 0.5, 0.5]
    # A fourth intervention step continues the third and overwrites the oldest intervention row.
    t.add_expert([[21]], [[0]], [8], [[22]], [0])
    ns = t.nstep(np.array([5, 3]), 3, 0.5)
    assert ns.rewards.ravel().tolist() == [11.0, 8.0] and ns.next_observations.ravel().tolist() == [22, 22]


def test_the_nstep_loss_matches_a_hand_computation_and_joins_the_critics_loss():
    model = CoL("MlpPolicy", gym.make("Pendulum-v1"), pendulum_demos(1), seed=3, **TINY)
    assert model._next_batch(8, expert_only=True).nstep is None  # n_step 1: the paper's loss
    model.n_step, model.lambda_qn, model.lambda_q = 4, 0.6, 0.9
    assert model._next_batch(8, expert_only=True).nstep is not None
    t = model.table
    idx = np.array([0, 5, 190, 198, 199])  # 199 ends the episode: its chain is itself
    batch = t.batch(idx)._replace(nstep=t.nstep(idx, 4, model.gamma))
    got = model.losses(batch)
    ns = batch.nstep
    obs, act, nxt = batch.observations, batch.actions, batch.next_observations
    q_net, q_net_t = _linears(model.critic), _linears(model.critic_target)
    actor_t = _linears(model.actor_target)
    y_n = ns.rewards + (1 - ns.terminated) * ns.discounts * _mlp(
        th.cat([ns.next_observations, _mlp(ns.next_observations, actor_t, squash=True)], 1), q_net_t
    )
    q = _mlp(th.cat([obs, act], 1), q_net)
    hand_qn = ((q - y_n) ** 2).mean()
    assert got["qn"].item() == pytest.approx(hand_qn.item(), rel=1e-5)
    first_four = t.rows[0:4, t.cols["rew"]].ravel()  # row 0's trajectory: rows 0-3
    assert ns.rewards[0].item() == pytest.approx(float(first_four @ 0.99 ** np.arange(4)), rel=1e-5)
    critic = 0.9 * got["q"] + 0.6 * hand_qn + model.lambda_l2 * got["l2_critic"]
    assert got["critic"].item() == pytest.approx(critic.item(), rel=1e-5)
    assert ns.discounts[-1].item() == pytest.approx(0.99) and nxt.shape == ns.next_observations.shape


def test_training_with_nstep_returns_logs_their_loss_online():
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        pendulum_demos(1),
        seed=5,
        n_step=5,
        learning_starts=50,
        train_freq=50,
        gradient_steps=5,
        **{**TINY, "pretrain_steps": 10},
    )
    model.learn(150)
    logged = model.logger.name_to_value
    assert model._n_updates > 0 and logged["train/q_n_loss"] > 0 and logged["train/q_loss"] > 0


def _marked_table(n_expert: int = 10, n_agent: int = 50) -> TransitionTable:
    """Expert rows have reward 1, agent rows reward 0, and actions that tell them apart."""
    t = TransitionTable(obs_dim=2, act_dim=1, buffer_size=40, expert_capacity=n_expert + 5)
    t.add_demonstrations(
        np.zeros((n_expert, 2)),
        np.full((n_expert, 1), 0.5),
        np.ones(n_expert),
        np.zeros((n_expert, 2)),
        np.zeros(n_expert),
    )
    for _ in range(n_agent):  # more than the 40 rows: the oldest go
        t.add_agent(np.zeros((1, 2)), np.full((1, 1), -0.5), [0.0], np.zeros((1, 2)), [0.0])
    return t


def test_every_batch_holds_exactly_the_ratio_expert_rows_first():
    t = _marked_table()
    assert (t.n_expert, t.n_agent) == (10, 40)
    rng = np.random.default_rng(0)
    for _ in range(20):
        b = t.batch(t.sample_rows(rng, *t.split(128, 512)))
        assert b.n_expert == 128 and len(b.rewards) == 512
        assert b.rewards[:128].eq(1).all() and b.rewards[128:].eq(0).all()


def test_the_bc_loss_reads_expert_rows_only():
    model = CoL("MlpPolicy", gym.make("Pendulum-v1"), pendulum_demos(1), seed=0, **TINY)
    t = model.table
    for _ in range(20):
        t.add_agent(np.zeros((1, 3)), np.ones((1, 1)), [0.0], np.zeros((1, 3)), [0.0])
    idx = t.sample_rows(np.random.default_rng(1), 4, 12)

    def bc_loss() -> float:
        return model.losses(t.batch(idx))["bc"].item()

    before = bc_loss()
    t.rows[t.expert_capacity :, t.cols["act"]] = -1.0  # every agent action changes
    assert bc_loss() == pytest.approx(before)
    t.rows[: t.n_expert, t.cols["act"]] += 0.5  # an expert action changes: the loss does
    assert bc_loss() != pytest.approx(before)


def test_the_q_filter_keeps_the_expert_rows_the_critic_rates_above_the_actor_online_only():
    model = CoL("MlpPolicy", gym.make("Pendulum-v1"), pendulum_demos(1), seed=2, q_filter=True, **TINY)
    t = model.table
    for _ in range(20):
        t.add_agent(np.zeros((1, 3)), np.ones((1, 1)), [0.0], np.zeros((1, 3)), [0.0])
    batch = t.batch(t.sample_rows(np.random.default_rng(1), 6, 12))
    obs, act = batch.observations[:6], batch.actions[:6]
    with th.no_grad():
        pi = model.actor(obs)
        keep = model.critic.q1_forward(obs, act) > model.critic.q1_forward(obs, pi)
    assert 0 < int(keep.sum()) < 6  # this seed's batch has rows on both sides
    hand = (((pi - act) ** 2) * keep).mean()
    online = model.losses(batch, online=True)
    assert online["bc"].item() == pytest.approx(hand.item(), rel=1e-5)
    assert online["q_filter_kept"].item() == pytest.approx(keep.float().mean().item())
    # pre-training (and q_filter off) imitates every expert row
    full = ((pi - act) ** 2).mean().item()
    assert model.losses(batch)["bc"].item() == pytest.approx(full, rel=1e-5)
    # with a warm-up, the filtered rows keep a weight falling from 1 to 0 over the first steps
    model.q_filter_warmup, model.num_timesteps = 100, 25
    eased = (((pi - act) ** 2) * (keep + 0.75 * ~keep)).mean().item()
    assert model.losses(batch, online=True)["bc"].item() == pytest.approx(eased, rel=1e-5)
    model.num_timesteps = 100
    assert model.losses(batch, online=True)["bc"].item() == pytest.approx(hand.item(), rel=1e-5)
    # after a critic warm-up the easing starts where the warm-up ends
    model.critic_warmup, model.num_timesteps = 50, 75
    assert model.losses(batch, online=True)["bc"].item() == pytest.approx(eased, rel=1e-5)


def test_the_independent_q_filter_judges_with_the_critic_the_actor_does_not_climb():
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        pendulum_demos(1),
        seed=5,
        n_critics=2,
        q_filter=True,
        q_filter_independent=True,
        **TINY,
    )
    batch = model.table.batch(np.arange(8))  # expert rows only
    obs, act = batch.observations, batch.actions
    with th.no_grad():
        pi = model.actor(obs)
        keep = model.critic(obs, act)[1] > model.critic(obs, pi)[1]
        first = model.critic(obs, act)[0] > model.critic(obs, pi)[0]
    assert not th.equal(keep, first)  # this seed's two critics disagree on some rows
    hand = (((pi - act) ** 2) * keep).mean()
    assert model.losses(batch, online=True)["bc"].item() == pytest.approx(hand.item(), rel=1e-5)
    with pytest.raises(ValueError, match="n_critics"):
        CoL("MlpPolicy", gym.make("Pendulum-v1"), pendulum_demos(1), q_filter_independent=True, **TINY)


def test_the_q_filter_margin_falls_to_zero_over_its_decay_once_the_filter_is_fully_on():
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        pendulum_demos(1),
        seed=5,
        q_filter=True,
        q_filter_warmup=100,
        q_filter_margin=0.5,
        q_filter_margin_decay=200,
        **TINY,
    )
    batch = model.table.batch(np.arange(8))  # expert rows only
    obs, act = batch.observations, batch.actions
    with th.no_grad():
        pi = model.actor(obs)
        q_expert, q_actor = model.critic.q1_forward(obs, act), model.critic.q1_forward(obs, pi)

    def by_hand(share: float) -> float:
        keep = q_expert + share * q_expert.abs().mean() > q_actor
        return (((pi - act) ** 2) * keep).mean().item()

    assert by_hand(0.5) != pytest.approx(by_hand(0.0))  # the margin keeps rows on this seed
    for steps, share in ((100, 0.5), (200, 0.25), (300, 0.0), (400, 0.0)):
        model.num_timesteps = steps
        assert model.losses(batch, online=True)["bc"].item() == pytest.approx(by_hand(share), rel=1e-5)
    model.q_filter_margin_decay = 0  # no decay: the margin stays
    assert model.losses(batch, online=True)["bc"].item() == pytest.approx(by_hand(0.5), rel=1e-5)


def test_a_critic_warmup_keeps_the_pretrained_actor_while_the_critic_and_targets_learn():
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        pendulum_demos(1),
        seed=4,
        critic_warmup=200,
        learning_starts=50,
        train_freq=50,
        gradient_steps=5,
        **{**TINY, "pretrain_steps": 20},
    )

    def snapshot(module: th.nn.Module) -> list[th.Tensor]:
        return [p.detach().clone() for p in module.parameters()]

    def moved(before: list[th.Tensor], module: th.nn.Module) -> bool:
        return any(not th.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))

    model.learn(0)  # pre-training only
    actor, actor_target = snapshot(model.actor), snapshot(model.actor_target)
    critic, critic_target = snapshot(model.critic), snapshot(model.critic_target)
    model.learn(200, reset_num_timesteps=False)
    assert model._n_updates > 0 and not moved(actor, model.actor)
    assert moved(critic, model.critic) and moved(critic_target, model.critic_target)
    assert moved(actor_target, model.actor_target)  # it follows the (fixed) actor, as every step does
    model.learn(100, reset_num_timesteps=False)
    assert moved(actor, model.actor)


def test_sum_tree_samples_in_proportion_to_priority():
    tree = SumTree(5)
    tree.set(np.array([0, 1, 2, 3, 4, 4]), np.array([1.0, 0.0, 3.0, 0.0, 9.0, 4.0]))  # row 4: last write
    assert tree.total == pytest.approx(8.0)
    rows = tree.find(np.random.default_rng(0).uniform(0, tree.total, 40_000))
    counts = np.bincount(rows, minlength=5) / len(rows)
    assert counts == pytest.approx([1 / 8, 0, 3 / 8, 0, 4 / 8], abs=0.01)


class EveryOtherStep:
    """Takes over every other step with full positive torque."""

    def __init__(self):
        self.resets, self.steps, self.taken = 0, 0, 0

    def reset(self, obs):
        self.resets += 1

    def act(self, obs, agent_action):
        self.steps += 1
        if self.steps % 2:
            return None
        self.taken += 1
        return np.array([2.0], np.float32)


def test_interventions_land_in_the_expert_memory():
    demos = pendulum_demos(1)
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        demos,
        seed=0,
        learning_starts=50,
        train_freq=50,
        gradient_steps=2,
        **TINY,
    )
    model.intervener = EveryOtherStep()
    model.learn(400)
    t = model.table
    assert model.intervener.taken == model.intervened_steps == 200
    assert t.n_expert == len(demos) + 200 and t.n_agent == 200
    assert model.intervener.resets == 3  # the first episode and the two that followed it
    taken = t.rows[len(demos) : t.n_expert, t.cols["act"]]
    assert np.all(taken == 1.0)  # the intervener's torque 2.0, stored scaled to [-1, 1]
    assert np.all(t.rows[t.expert_capacity : t.expert_capacity + 200, t.cols["act"]] != 1.0)


def test_save_load_round_trip_and_sb3_td3_reads_the_policy(tmp_path):
    env = gym.make("Pendulum-v1")
    model = CoL("MlpPolicy", env, pendulum_demos(1), seed=0, **{**TINY, "pretrain_steps": 5})
    model.learn(100)
    model.save(tmp_path / "policy.zip")
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    want = model.predict(obs, deterministic=True)[0]
    for loader in (CoL, TD3):
        loaded = loader.load(tmp_path / "policy.zip", device="cpu")
        assert np.allclose(loaded.predict(obs, deterministic=True)[0], want)
    loaded = CoL.load(tmp_path / "policy.zip", env=env)
    assert (loaded.pretrained_updates, loaded.lambda_l2, loaded.critic_lr) == (5, 1e-5, 1e-4)


def test_dapg_and_rlpd_save_and_load(tmp_path):
    from opfor.col.rlpd import RLPD

    env = gym.make("Pendulum-v1")
    obs = np.zeros((2, 3), np.float32)
    for cls, kw in (
        (RLPD, {"learning_starts": 20, "utd_ratio": 2, "batch_size": 8}),
        (DAPG, {"n_steps": 64, "batch_size": 64}),
    ):
        model = cls("MlpPolicy", env, pendulum_demos(1), seed=0, policy_kwargs={"net_arch": [8]}, **kw)
        model.learn(64)
        model.save(tmp_path / "m.zip")
        loaded = cls.load(tmp_path / "m.zip", device="cpu")
        assert np.allclose(
            loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
        )


def test_the_ensemble_is_one_stacked_network_equal_to_its_members():
    critic = EnsembleCritic(3, 1, [16, 16], members=5, layer_norm=True)
    assert len(list(critic.parameters())) == 3 + 3 + 2 + 2  # stacked tensors, not 5 modules
    obs, act = th.randn(7, 3), th.randn(7, 1)
    q = critic(obs, act)
    assert q.shape == (5, 7, 1)
    for m in (0, 3):
        x = th.cat([obs, act], 1)
        for i in range(3):
            x = x @ critic.weights[i][m] + critic.biases[i][m]
            if i < 2:
                x = th.relu(th.nn.functional.layer_norm(x, (16,)) * critic.gains[i][m] + critic.shifts[i][m])
        assert th.allclose(q[m], x, atol=1e-5)
    assert th.allclose(critic(obs, act, th.tensor([3, 0])), q[[3, 0]], atol=1e-6)


def test_online_actor_lr_applies_after_pretraining_only():
    model = CoL(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        pendulum_demos(1),
        seed=0,
        online_actor_lr=1e-4,
        learning_starts=50,
        train_freq=50,
        gradient_steps=1,
        **{**TINY, "pretrain_steps": 3},
    )
    model.pretrain()
    assert [g["lr"] for g in model.actor.optimizer.param_groups] == [1e-3]
    model.learn(100)
    assert [g["lr"] for g in model.actor.optimizer.param_groups] == [1e-4]
    assert [g["lr"] for g in model.critic.optimizer.param_groups] == [1e-4]


def test_the_policy_switches_mode_only_when_it_changes():
    policy = CoL("MlpPolicy", gym.make("Pendulum-v1"), None, seed=0, **TINY).policy
    for mode in (False, True, True, False, False):
        policy.set_training_mode(mode)
        assert policy.actor.training is mode and policy.critic.training is mode
    calls = []
    policy.actor.train = lambda mode=True: calls.append(mode)  # type: ignore[method-assign]
    policy.set_training_mode(False)  # unchanged: no walk over the modules
    policy.set_training_mode(True)
    assert calls == [True]


def test_bc_pretraining_clones_even_when_the_online_bc_weight_is_zero():
    from opfor.col.methods import METHODS
    from opfor.col.train import make_model

    # A demonstrator whose torque is a function of the state: cloning it beats predicting zero.
    demos = play(gym.make("Pendulum-v1"), lambda obs, rng: np.clip([-obs[2]], -2, 2), 1, 0)
    overrides = {"net_arch": [16, 16], "batch_size": 32, "pretrain_steps": 300}
    model = make_model(METHODS["bc+ddpg"], gym.make("Pendulum-v1"), demos, seed=0, overrides=overrides)
    assert model.lambda_bc == 0.0  # plain DDPG once online
    obs, act = th.as_tensor(demos.observations), th.as_tensor(demos.actions / 2.0)

    def bc_loss() -> float:
        with th.no_grad():
            return float(((model.actor(obs) - act) ** 2).mean())

    model.pretrain()
    assert bc_loss() < 0.3 * float((act**2).mean())
