"""gpt2 reads runs of consecutive steps in one pass: the features equal the window-by-window ones.

Cloning and PPO's update feed the transformer runs of consecutive steps instead of one window per
decision; these tests hold the two ways equal on real kill-box rollouts, episode starts included.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from opfor.arena import ArenaConfig
from opfor.policies import OpforPolicy, PolicyConfig, make_env
from opfor.policies.networks import runs_of_windows
from opfor.refinement.ppo import RefinePPO
from opfor.refinement.runs import RunsRolloutBuffer

TINY = {"head_hidden": 32, "embed": 32, "transformer_layers": 2, "heads": 2}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small networks: one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def short_arena() -> ArenaConfig:
    """A small kill-box whose 30-decision episodes end inside every rollout."""
    base = ArenaConfig()
    return replace(base, size=40.0, soldiers=replace(base.soldiers, count=20), episode_steps=30)


def gpt2_model(run_steps: int, learning_rate: float = 3e-4) -> RefinePPO:
    """RefinePPO with a tiny 6-frame gpt2 on 2 short arenas, rollouts of 64 decisions each."""
    cfg = PolicyConfig(kind="gpt2", frames=6, **TINY).resolved()
    env = make_env(cfg, 2, arena=short_arena(), seed=0)
    return RefinePPO(
        OpforPolicy,
        env,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        policy_kwargs={"policy_config": cfg.to_dict()},
        run_steps=run_steps,
        learning_rate=learning_rate,
        device="cpu",
        seed=0,
    )


def test_runs_of_windows_rebuild_the_steps_and_episode_starts():
    """The run of steps holds the first window, then each window's newest row; a window whose
    previous slot is padding starts an episode."""
    obs = torch.rand(12, 4)
    win = torch.zeros(1, 5, 3, 4)
    episode = [obs[0], obs[1], obs[2]]  # steps 0..2 of one episode, then a new one at 3
    win[0, 0] = torch.stack([torch.zeros(4), episode[0], episode[1]])
    win[0, 1] = torch.stack([episode[0], episode[1], episode[2]])
    win[0, 2] = torch.stack([torch.zeros(4), torch.zeros(4), obs[3]])
    win[0, 3] = torch.stack([torch.zeros(4), obs[3], obs[4]])
    win[0, 4] = torch.stack([obs[3], obs[4], obs[5]])
    steps, starts = runs_of_windows(win)
    torch.testing.assert_close(
        steps[0], torch.stack([torch.zeros(4), episode[0], episode[1], episode[2], obs[3], obs[4], obs[5]])
    )
    assert starts[0].tolist() == [False, False, False, False, True, False, False]


def test_the_runs_buffer_gives_the_window_by_window_outputs():
    """On a real rollout with episode ends inside it, PPO's evaluate_actions on the runs buffer's
    minibatches equals evaluate_actions on the same decisions' windows one by one."""
    model = gpt2_model(run_steps=16)
    assert isinstance(model.rollout_buffer, RunsRolloutBuffer) and model.rollout_buffer.run_steps == 16
    model.learn(128)  # one rollout of 2 x 64 decisions (episodes of 30: several starts in each)
    buffer = model.rollout_buffer
    seen = []
    with torch.no_grad():
        for batch in buffer.get(32):
            assert batch.observations.shape == (2, 16, 6, buffer.obs_shape[1])
            values, log_prob, entropy = model.policy.evaluate_actions(
                batch.observations, batch.actions.long().flatten()
            )
            flat = batch.observations.reshape(-1, 6, buffer.obs_shape[1])
            ref_values, ref_log_prob, ref_entropy = model.policy.evaluate_actions(
                flat, batch.actions.long().flatten()
            )
            torch.testing.assert_close(values, ref_values)
            torch.testing.assert_close(log_prob, ref_log_prob)
            torch.testing.assert_close(entropy, ref_entropy)
            starts = ~(flat[:, -2] != 0).any(-1)
            seen.append(int(starts.sum()))
    assert sum(seen) >= 3  # the runs really crossed episode starts
    assert len(seen) == 4  # 128 decisions in minibatches of 32: each decision once


def test_without_run_steps_gpt2_keeps_sb3s_buffer():
    """run_steps 0: SB3's own buffer of random decisions."""
    model = gpt2_model(run_steps=0)
    assert type(model.rollout_buffer).__name__ == "RolloutBuffer"


def test_the_kv_cache_gives_the_window_features():
    """Streaming (the rollout's KV cache) equals the window pass at every decision of a real
    rollout, through episode ends, and a batch of another size leaves the cache alone."""
    model = gpt2_model(run_steps=16)
    base, env = model.policy.features_extractor, model.env
    obs = env.reset()
    rng = np.random.default_rng(0)
    with torch.no_grad(), base.streaming() as cache:
        for step in range(70):
            windows = torch.from_numpy(obs)
            streamed = base(windows)
            plain = base.forward_sequence(windows, last=1)[:, 0]
            torch.testing.assert_close(streamed, plain)
            if step == 40:
                kept = cache.windows
                base(windows[:1])  # e.g. a terminal window for bootstrapping
                assert cache.windows is kept
            obs, *_ = env.step(rng.integers(0, 7, size=2))


def test_rollout_values_equal_the_update_s():
    """What the rollout (KV cache) recorded is what the update (runs of windows) recomputes:
    with a learning rate of 0 the buffer's values and log-probabilities are reproduced."""
    model = gpt2_model(run_steps=16, learning_rate=0.0)
    model.learn(128)
    buffer = model.rollout_buffer
    with torch.no_grad():
        for batch in buffer.get(32):
            values, log_prob, _ = model.policy.evaluate_actions(
                batch.observations, batch.actions.long().flatten()
            )
            torch.testing.assert_close(values.flatten(), batch.old_values, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(log_prob, batch.old_log_prob, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind,lr", [("gpt2", 3e-4), ("mlp-fs", 1e-4), ("mlp", 1e-4)])
def test_refine_takes_the_policy_kinds_learning_rate_unless_given(tmp_path, kind, lr):
    """``ppo.learning_rate`` 0 (the default) is the kind's rate: gpt2's updates take larger steps."""
    from opfor.refinement import RefineConfig, with_overrides
    from opfor.refinement.config import ppo_learning_rate
    from opfor.refinement.model import build_model
    from opfor.refinement.plan import make_plan

    small = {f"policy.{k}": v for k, v in TINY.items()} | {"policy.frames": 6 if kind != "mlp" else 0}
    cfg = with_overrides(RefineConfig(), {"from_scratch": True, "policy.kind": kind, "envs": 2} | small)
    assert cfg.ppo.learning_rate == 0
    model = build_model(make_plan(None, tmp_path, cfg), 0, tmp_path / "tb")
    assert model.lr_schedule(1.0) == pytest.approx(lr) and ppo_learning_rate(cfg.ppo, kind) == lr
    given = with_overrides(cfg, {"ppo.learning_rate": 5e-5})
    assert build_model(make_plan(None, tmp_path, given), 0, tmp_path / "tb").lr_schedule(
        1.0
    ) == pytest.approx(5e-5)
