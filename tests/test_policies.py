"""Policies, the history window, run dirs, ONNX export and the clone/eval/export commands (fast tests)."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

from opfor.arena import ArenaConfig, KillBoxEnv, episode_seed
from opfor.cli import main
from opfor.clone import CloneConfig, WindowSource, check_dataset, clone, epoch_batches
from opfor.data import load_dataset, record_dataset
from opfor.errors import OpforError
from opfor.export import export_onnx, onnx_actions
from opfor.policies import (
    KINDS,
    HistoryWrapper,
    OpforPolicy,
    PolicyAgent,
    PolicyConfig,
    build_policy,
    gather_windows,
    load_run,
    make_env,
    observation_space,
)

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
OBS_DIM = 5 * ArenaConfig().sensor.rays + 2  # 5 values per ray, then ammo and shots fired
TINY = {"hidden": 32, "head_hidden": 32, "embed": 32, "transformer_layers": 2, "heads": 2}
"""Network sizes small enough that a test clone takes a second."""


def small_arena() -> ArenaConfig:
    """The 40 m, 20-soldier, 200-step arena of ``tests/conftest.py``'s ``small_arena``."""
    base = ArenaConfig()
    return replace(base, size=40.0, soldiers=replace(base.soldiers, count=20), episode_steps=200)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These networks are small: one thread is faster than two, and far faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The reference state machine recorded for 3000 steps in the small arena."""
    path = tmp_path_factory.mktemp("data") / "fsm"
    record_dataset(FSM, path, arena=small_arena(), steps=3000, progress=False, test_fraction=0.2)
    return load_dataset(path)


@pytest.fixture(scope="module")
def runs(dataset, tmp_path_factory):
    """One briefly trained run per policy kind."""
    out = tmp_path_factory.mktemp("runs")
    config = CloneConfig(epochs=1, batch_size=256)
    return {
        kind: clone(
            dataset,
            out / kind,
            PolicyConfig(kind=kind, frames=0 if kind == "mlp" else 6, **TINY),
            config,
            progress=False,
        )
        for kind in KINDS
    }


# -- the history window ------------------------------------------------------------------------
def test_online_and_offline_windows_are_the_same():
    """The wrapper's windows equal the ones gathered from recorded rows: one padding rule."""
    arena = replace(small_arena(), episode_steps=12)
    env = HistoryWrapper(KillBoxEnv(config=arena), frames=5)
    rng = np.random.default_rng(0)
    online, raw, first = [], [], []
    for k in range(3):
        window, _ = env.reset(seed=episode_seed(0, k))
        start = len(raw)
        done = False
        while not done:
            online.append(window)
            raw.append(window[-1].copy())
            first.append(start)
            window, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
            done = terminated or truncated
    rows = np.arange(len(raw))
    offline = gather_windows(np.stack(raw), rows, np.array(first), 5)
    np.testing.assert_array_equal(np.stack(online), offline)
    # The first window of an episode is zeros but for its last slot: nothing of the episode before.
    second = first.index(12)
    assert not offline[second, :-1].any() and offline[second, -1].any()
    assert env.observation_space.shape == (5, OBS_DIM) and env.observation_space.contains(online[3])


@pytest.mark.parametrize(
    ("sequence", "steps", "subset"),
    [(False, 64, False), (True, 64, False), (True, 5, False), (True, 1, False), (True, 7, True)],
)
def test_an_epoch_labels_every_train_step_once(dataset, sequence, steps, subset):
    """Batches label each train step exactly once, with its action, never a padding slot; a gpt2
    label's position has the step's whole window before it in its run of steps."""
    source = WindowSource(dataset, 6, 0.99)
    rows = source.rows(dataset.train_episodes)
    if subset:  # e.g. BC on some actions only: the steps between them are context, not labels
        rows = rows[::3]
    batches = list(epoch_batches(source, rows, sequence, 64, np.random.default_rng(0), steps))
    labelled = np.concatenate([b.rows[b.mask.numpy()] for b in batches])
    np.testing.assert_array_equal(np.sort(labelled), rows)
    for b in batches:
        m = b.mask.numpy()
        np.testing.assert_array_equal(b.actions.numpy()[m], source.actions[b.rows[m]])
        if not sequence:
            np.testing.assert_array_equal(b.windows[:, -1].numpy(), source.windows(b.rows[:, 0])[:, -1])
            continue
        assert m.shape[1] == steps and b.windows.shape[1] == steps + 5  # 5 steps of context first
        for line, pos in zip(*np.nonzero(m), strict=True):
            window = b.windows[line, pos : pos + 6].numpy()
            np.testing.assert_array_equal(window, source.windows(b.rows[line, pos : pos + 1])[0])


@pytest.mark.parametrize("kind", KINDS)
def test_every_position_pass_matches_the_acting_pass(kind):
    """What cloning trains at the last position is exactly what the policy acts on."""
    torch.manual_seed(0)
    policy = build_policy(
        PolicyConfig(kind=kind, **TINY), observation_space(ArenaConfig()), spaces.Discrete(7)
    )
    windows = torch.rand(4, policy.policy_config.frames, OBS_DIM)
    seq_logits, seq_values = policy.sequence_outputs(windows)
    logits, values = policy.logits_and_values(windows)
    torch.testing.assert_close(seq_logits[:, -1], logits)
    torch.testing.assert_close(seq_values[:, -1], values)
    assert seq_logits.shape[1] == (policy.policy_config.frames if kind == "gpt2" else 1)


def gpt2_base(frames: int = 8):
    """A tiny gpt2 policy's transformer base."""
    torch.manual_seed(0)
    policy = build_policy(
        PolicyConfig(kind="gpt2", frames=frames, **TINY), observation_space(ArenaConfig()), spaces.Discrete(7)
    )
    return policy.features_extractor


def windows_of(run: torch.Tensor, frames: int, start: int = 0) -> torch.Tensor:
    """The windows ending at every step of one episode's run ``(T, D)`` that starts at ``start``."""
    idx = torch.arange(len(run))[:, None] + torch.arange(1 - frames, 1)[None, :]
    windows = run[idx.clamp(min=start)]
    windows[idx < start] = 0.0
    return windows


def test_gpt2_one_pass_over_a_run_gives_every_step_its_window_features():
    """The masked single pass over a long run equals the per-window pass at every step: after
    zero padding (an episode that starts late) and across an episode start given explicitly."""
    base = gpt2_base(frames=8)
    run = torch.rand(2, 60, OBS_DIM)
    run[1, :17] = 0.0  # row 1: the episode begins at step 17
    with torch.no_grad():
        features = base.forward_sequence(run)
        torch.testing.assert_close(features[0], base(windows_of(run[0], 8)))
        torch.testing.assert_close(features[1, 17:], base(windows_of(run[1], 8))[17:])
        starts = torch.zeros(2, 60, dtype=torch.bool)
        starts[0, 25] = True  # row 0: one episode ends at 24, the next starts at 25
        split = base.forward_sequence(run, episode_start=starts)
        torch.testing.assert_close(split[0, :25], base(windows_of(run[0, :25], 8)))
        torch.testing.assert_close(split[0, 25:], base(windows_of(run[0, 25:], 8)))


def test_gpt2_sees_exactly_its_window():
    """Causal and local: step t depends on steps t-7..t of an 8-step window, on nothing earlier or later."""
    base = gpt2_base(frames=8)
    assert sum(base.spans) == 7
    a = torch.rand(1, 30, OBS_DIM)
    with torch.no_grad():
        for step, changes in ((20, range(20, 28)), (12, range(12, 20)), (27, range(27, 30))):
            b = a.clone()
            b[0, step] = torch.rand(OBS_DIM)
            fa, fb = base.forward_sequence(a)[0], base.forward_sequence(b)[0]
            differs = [t for t in range(30) if not torch.allclose(fa[t], fb[t])]
            assert differs == list(changes)


def test_policy_config_is_checked():
    """Bad shapes are refused with the option's name."""
    with pytest.raises(OpforError, match="mlp-fs"):
        PolicyConfig(kind="mlp", frames=4).resolved()
    with pytest.raises(OpforError, match="must divide"):
        PolicyConfig(kind="gpt2", embed=30, heads=4).resolved()
    with pytest.raises(OpforError, match="unknown policy kind"):
        PolicyConfig(kind="lstm").resolved()


# -- run dirs ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_saved_and_loaded_policies_act_identically(runs, kind):
    """The run as loaded (safetensors), the SB3 zip and the trained policy choose the same actions."""
    from stable_baselines3 import PPO

    run = runs[kind]
    loaded = load_run(run.path)
    windows = torch.rand(16, run.frames, OBS_DIM)
    ref = run.policy.logits_and_values(windows)[0]
    torch.testing.assert_close(loaded.policy.logits_and_values(windows)[0], ref)
    env = make_env(loaded, 2)
    model = PPO.load(run.path / "policy.zip", env=env, device="cpu")
    torch.testing.assert_close(model.policy.logits_and_values(windows)[0], ref)
    assert env.observation_space == model.observation_space
    a = [PolicyAgent(run).act(w[-1].numpy()) for w in windows]
    b = [PolicyAgent(loaded).act(w[-1].numpy()) for w in windows]
    assert a == b


def test_raw_window_runs_saved_before_the_frame_encoder_load_as_they_were(dataset, tmp_path):
    """mlp-fs defaults to a 32-feature frame encoder, yet a raw-window run keeps its network: one
    saved with ``frame_features`` 0, and one saved before the key existed, act as they were saved."""
    assert PolicyConfig(kind="mlp-fs").resolved().frame_features == 32
    assert PolicyConfig(kind="mlp").resolved().frame_features == 0
    raw = PolicyConfig(kind="mlp-fs", frames=6, frame_features=0, **TINY)
    run = clone(dataset, tmp_path / "raw", raw, CloneConfig(epochs=1, batch_size=256), progress=False)
    desc = json.loads((run.path / "policy.json").read_text())
    assert desc["policy"]["frame_features"] == 0
    del desc["policy"]["frame_features"]
    (run.path / "policy.json").write_text(json.dumps(desc))
    loaded = load_run(run.path)
    assert loaded.policy_config.frame_features == 0 and loaded.policy.features_extractor.encoder is None
    windows = torch.rand(16, run.frames, OBS_DIM)
    ref = run.policy.logits_and_values(windows)[0]
    torch.testing.assert_close(loaded.policy.logits_and_values(windows)[0], ref)
    # PPO.load rebuilds from the zip's policy_kwargs the same way.
    old_kwargs = {k: v for k, v in raw.to_dict().items() if k != "frame_features"}
    rebuilt = OpforPolicy(run.policy.observation_space, run.policy.action_space, lambda _: 0.0, old_kwargs)
    assert rebuilt.features_extractor.encoder is None


def test_policy_agent_rollout_matches_the_wrapper(runs):
    """PolicyAgent (eval, inspection) and HistoryWrapper (refinement) feed the policy the same windows."""
    run = runs["gpt2"]
    agent = PolicyAgent(run)
    env = KillBoxEnv(config=run.arena)
    wrapped = HistoryWrapper(KillBoxEnv(config=run.arena), run.frames)
    obs, _ = env.reset(seed=3)
    window, _ = wrapped.reset(seed=3)
    agent.reset()
    for _ in range(30):
        action = agent.act(obs)
        np.testing.assert_array_equal(agent.history.window, window)
        logits, _ = run.policy.logits_and_values(torch.from_numpy(window)[None])
        assert action == int(logits.argmax())
        assert agent.last_action_probs.shape == (7,) and abs(agent.last_action_probs.sum() - 1) < 1e-5
        obs, *_ = env.step(action)
        window, *_ = wrapped.step(action)


def test_run_loads_without_unpickling(runs, monkeypatch):
    """load_run reads only safetensors and JSON: with every unpickler disabled it still works."""

    def refuse(*args, **kwargs):
        raise AssertionError("load_run unpickled something")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)
    monkeypatch.setattr(torch, "load", refuse)
    run = load_run(runs["mlp-fs"].path)
    assert run.policy_config.kind == "mlp-fs" and run.metrics["policy"] == "mlp-fs"


def test_run_dir_contents(runs, dataset):
    """metrics.json and run.json say what the run measured and what made it."""
    run = runs["mlp"]
    m = json.loads((run.path / "metrics.json").read_text())
    for key in (
        "policy",
        "test_accuracy",
        "train_accuracy",
        "epochs",
        "samples",
        "seconds",
        "dataset_sha256",
    ):
        assert key in m
    assert m["dataset_sha256"] == dataset.sha256 and 0.0 <= m["test_accuracy"] <= 1.0
    assert m["samples"] == sum(dataset.episodes[k].length for k in dataset.train_episodes)
    info = json.loads((run.path / "run.json").read_text())
    assert info["config"]["dataset_sha256"] == dataset.sha256 and "torch" in info["versions"]
    assert run.arena == dataset.arena
    assert not (run.path / "checkpoint.pt").exists() and any((run.path / "tb").iterdir())


def test_not_a_run_dir(tmp_path):
    """A directory without run.json is refused clearly."""
    with pytest.raises(OpforError, match="not a run directory"):
        load_run(tmp_path)


# -- refusing data and arenas that do not fit --------------------------------------------------
def test_dataset_from_another_arena_is_refused(dataset, tmp_path):
    """Cloning for an arena other than the dataset's names the differences."""
    with pytest.raises(OpforError, match=r"recorded in arena .* size: 40.0 vs 100.0"):
        clone(dataset, tmp_path / "run", "mlp", CloneConfig(epochs=1), arena=ArenaConfig(), progress=False)
    assert not (tmp_path / "run").exists()


def test_dataset_with_mismatched_spaces_is_refused(dataset):
    """Observations that do not fit the dataset's arena are refused before any training."""

    class Tampered:
        path, arena, action_space = dataset.path, dataset.arena, dataset.action_space
        observation_space = spaces.Box(0, 1, (42,), np.float32)

    with pytest.raises(OpforError, match="42 observation values"):
        check_dataset(Tampered())


def test_eval_in_an_arena_with_other_spaces_is_refused(runs, tmp_path, capsys):
    """A policy cannot act where its observation has another size."""
    arena = tmp_path / "five_rays.yaml"
    arena.write_text("kind: arena\nsensor:\n  rays: 5\n")
    assert main(["eval", str(runs["mlp"].path), "--arena", str(arena), "--episodes", "1"]) == 1
    err = capsys.readouterr().err
    assert f"{OBS_DIM} observation values" in err and "27 values (5 rays)" in err


# -- ONNX --------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["mlp-fs", "gpt2"])
def test_onnx_actions_equal_torch_on_recorded_observations(runs, dataset, tmp_path, kind):
    """onnxruntime, fed recorded windows, picks torch's action every time."""
    run = runs[kind]
    path = export_onnx(run, tmp_path / f"{kind}.onnx")
    source = WindowSource(dataset, run.frames, 0.99)
    rows = source.rows(dataset.test_episodes)[:400]
    windows = source.windows(rows)
    with torch.no_grad():
        expected = run.policy.logits_and_values(torch.from_numpy(windows))[0].argmax(-1).numpy()
    np.testing.assert_array_equal(onnx_actions(path, windows), expected)


# -- the commands ------------------------------------------------------------------------------
def test_clone_eval_export_commands(dataset, tmp_path, capsys):
    """clone writes a run, eval scores it (and a behavior file), export writes a checked ONNX file."""
    out = tmp_path / "run"
    args = ["clone", str(dataset.path), "--policy", "mlp-fs", "--frames", "3", "--out", str(out)]
    assert main([*args, "--epochs", "1", "--hidden", "32", "--no-progress"]) == 0
    assert "test accuracy" in capsys.readouterr().out
    assert load_run(out).frames == 3

    assert main(["clone", str(dataset.path), "--out", str(out), "--no-progress"]) == 1
    assert "already holds a finished run" in capsys.readouterr().err

    assert main(["eval", str(out), "--episodes", "2", "--seed", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["episodes"]) == 2 and {"mean", "median", "max", "std"} <= set(report["summary"])
    assert report["episodes"][1]["seed"] == episode_seed(4, 1)

    assert main(["eval", str(FSM), "--episodes", "1"]) == 0
    assert "median" in capsys.readouterr().out

    # mlp-fs codes each frame by default: its export has the per-decision graph; the raw window's has not.
    assert load_run(out).policy_config.frame_features == 32
    assert main(["export", str(out), "--onnx", str(tmp_path / "p.onnx"), "--check-steps", "50"]) == 0
    printed = capsys.readouterr().out
    assert "at 50 of 50 decisions" in printed
    assert f"{tmp_path / 'p.step.onnx'}: the per-decision graph" in printed
    raw = tmp_path / "raw"
    args = ["clone", str(dataset.path), "--policy", "mlp-fs", "--frames", "3", "--frame-features", "0"]
    assert main([*args, "--out", str(raw), "--epochs", "1", "--hidden", "32", "--no-progress"]) == 0
    assert main(["export", str(raw), "--onnx", str(tmp_path / "c.onnx"), "--check-steps", "0"]) == 0
    assert "per-decision graph" not in capsys.readouterr().out

    assert main(["clone", str(tmp_path), "--out", str(tmp_path / "x"), "--no-progress"]) == 1
    assert "not an opfor dataset" in capsys.readouterr().err
