"""Demonstrations for Cycle-of-Learning: the human-like demonstrator, recording and loading, resume,
``opfor dataset info``, interventions, and each bad input as one clear line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from opfor.arena import episode_seed
from opfor.cli import main
from opfor.col.demonstrators import HumanLikeLander, LanderRecipe, lander_heuristic
from opfor.col.demos import (
    Demonstrations,
    add_demos_arguments,
    demos_command,
    load_demonstrations,
    record_demonstrations,
)
from opfor.col.intervention import Intervener, ScriptedIntervener
from opfor.col.tasks import make_task_env
from opfor.data import dataset_info, load_dataset
from opfor.errors import OpforError


@pytest.fixture(scope="module")
def dense(tmp_path_factory) -> Path:
    """Four scripted episodes of lunar-dense."""
    return record_demonstrations(
        "lunar-dense", tmp_path_factory.mktemp("dense") / "demos", episodes=4, seed=3, progress=False
    )


def one_line(exc: pytest.ExceptionInfo) -> str:
    """The error's message, asserted to be one line (the hint, if any, is a second)."""
    text = str(exc.value)
    assert len([ln for ln in text.splitlines() if not ln.startswith("hint:")]) == 1, text
    return text


# -- the demonstrator ------------------------------------------------------------------------------
def test_demonstrator_is_deterministic_per_seed_and_inside_the_action_space():
    env = gym.make("LunarLanderContinuous-v3")
    runs = []
    for _ in range(2):
        d = HumanLikeLander()
        obs, _ = env.reset(seed=11)
        d.reset(obs, 11)
        actions = [d.act(obs := env.step(d.act(obs))[0]) for _ in range(60)]
        runs.append(np.array(actions))
    assert np.array_equal(runs[0], runs[1])
    assert runs[0].dtype == np.float32 and np.all(np.abs(runs[0]) <= 1)


def test_demonstrator_without_degradation_is_the_heuristic():
    d = HumanLikeLander(LanderRecipe(reaction_delay=0, action_noise=0.0, lapse_rate=0.0))
    env = gym.make("LunarLanderContinuous-v3")
    obs, _ = env.reset(seed=5)
    d.reset(obs, 5)
    for _ in range(30):
        assert np.array_equal(d.act(obs), lander_heuristic(obs))
        obs = env.step(d.act(obs))[0]


def test_reaction_delay_acts_on_what_was_seen_earlier():
    d = HumanLikeLander(LanderRecipe(reaction_delay=3, action_noise=0.0, lapse_rate=0.0))
    env = gym.make("LunarLanderContinuous-v3")
    obs, _ = env.reset(seed=2)
    d.reset(obs, 2)
    seen = []
    for _ in range(10):
        seen.append(obs)
        a = d.act(obs)
        assert np.array_equal(a, lander_heuristic(seen[max(0, len(seen) - 4)]))
        obs = env.step(a)[0]


def test_lapses_hold_the_controls():
    d = HumanLikeLander(LanderRecipe(reaction_delay=0, action_noise=0.5, lapse_rate=1.0, lapse_steps=5))
    obs = np.zeros(8, np.float32)
    d.reset(obs, 0)
    first = d.act(obs)
    assert all(np.array_equal(d.act(obs + i), first) for i in range(20))


def test_bad_recipe_is_refused():
    with pytest.raises(OpforError, match="lapse_rate"):
        LanderRecipe(lapse_rate=2.0)


# -- recording and loading -------------------------------------------------------------------------
def test_recorded_demonstrations_load_as_transitions(dense):
    d = load_demonstrations(dense, make_task_env("lunar-dense"))
    assert isinstance(d, Demonstrations) and d.source == str(dense)
    n = len(d)
    assert d.observations.shape == (n, 8) and d.observations.dtype == np.float32
    assert d.actions.shape == (n, 2) and d.actions.dtype == np.float32
    assert d.next_observations.shape == (n, 8) and d.rewards.shape == (n,)
    assert d.episode.dtype == np.int64 and d.terminated.dtype == bool
    assert d.num_episodes == 4 and list(np.unique(d.episode)) == [0, 1, 2, 3]
    assert d.action_space.contains(d.actions[0])
    # next_observations chain within an episode; each episode ends exactly once.
    same = d.episode[1:] == d.episode[:-1]
    assert np.array_equal(d.next_observations[:-1][same], d.observations[1:][same])
    ends = d.terminated | d.truncated
    assert ends.sum() == 4 and ends[-1]
    meta = json.loads((dense / "meta.json").read_text())
    assert np.allclose(d.episode_returns(), [e for e in _episode_returns(dense)])
    assert meta["kind"] == "demonstrations" and meta["demonstrator"]["kind"] == "scripted"


def _episode_returns(path: Path) -> list[float]:
    return load_dataset(path).episode_returns.tolist()


def test_demonstrations_replay_in_the_env(dense):
    """The stored actions, replayed from the episode's seed, give the stored observations and rewards."""
    d = load_demonstrations(dense)
    env = make_task_env("lunar-dense")
    rows = np.flatnonzero(d.episode == 1)
    obs, _ = env.reset(seed=episode_seed(3, 1))
    for i in rows:
        assert np.array_equal(obs, d.observations[i])
        obs, r, *_ = env.step(d.actions[i])
        assert np.float32(r) == d.rewards[i]
        assert np.array_equal(obs, d.next_observations[i])


def test_same_seed_same_demonstrations(dense, tmp_path):
    again = record_demonstrations("lunar-dense", tmp_path / "again", episodes=4, seed=3, progress=False)
    assert load_dataset(again).sha256 == load_dataset(dense).sha256
    other = record_demonstrations("lunar-dense", tmp_path / "other", episodes=4, seed=4, progress=False)
    assert load_dataset(other).sha256 != load_dataset(dense).sha256


def test_sparse_task_rewards_only_the_last_step(dense, tmp_path):
    sparse = load_demonstrations(
        record_demonstrations("lunar-sparse", tmp_path / "s", episodes=4, seed=3, progress=False)
    )
    ends = sparse.terminated | sparse.truncated
    assert np.all(sparse.rewards[~ends] == 0)
    # The same episodes as the dense task: the sum arrives at the end.
    assert np.allclose(sparse.episode_returns(), load_demonstrations(dense).episode_returns(), atol=1e-3)


class _StopAfter(HumanLikeLander):
    """Stops the session (as Ctrl-C would) during episode ``stop_at``."""

    def __init__(self, stop_at: int):
        super().__init__()
        self.stop_at, self.episodes = stop_at, 0

    def reset(self, obs, seed):
        if self.episodes == self.stop_at:
            raise KeyboardInterrupt
        self.episodes += 1
        super().reset(obs, seed)


def test_interrupted_recording_resumes_to_the_same_dataset(dense, tmp_path, monkeypatch):
    import opfor.col.demos as demos_mod

    out = tmp_path / "cut"
    monkeypatch.setattr(demos_mod, "HumanLikeLander", lambda: _StopAfter(3))
    monkeypatch.setattr(demos_mod, "SHARD_EPISODES", 2)
    with pytest.raises(KeyboardInterrupt):
        record_demonstrations("lunar-dense", out, episodes=4, seed=3, progress=False)
    assert len(list((out / "shards").glob("shard-*"))) == 1  # episodes 0-1 kept, 2 was lost
    with pytest.raises(OpforError, match="unfinished"):
        load_demonstrations(out)
    monkeypatch.setattr(demos_mod, "HumanLikeLander", HumanLikeLander)
    record_demonstrations("lunar-dense", out, episodes=4, seed=3, progress=False, resume=True)
    a, b = load_demonstrations(out), load_demonstrations(dense)
    assert np.array_equal(a.observations, b.observations) and np.array_equal(a.actions, b.actions)


def test_extend_and_refuse_a_different_resume(dense, tmp_path):
    out = record_demonstrations("lunar-dense", tmp_path / "x", episodes=2, seed=3, progress=False)
    record_demonstrations("lunar-dense", out, episodes=4, seed=3, progress=False, resume=True)
    assert np.array_equal(load_demonstrations(out).actions, load_demonstrations(dense).actions)
    with pytest.raises(OpforError, match="seed"):
        record_demonstrations("lunar-dense", out, episodes=4, seed=9, progress=False, resume=True)
    with pytest.raises(OpforError, match="already holds a dataset"):
        record_demonstrations("lunar-dense", out, episodes=4, seed=3, progress=False)
    with pytest.raises(OpforError, match="shrink"):
        record_demonstrations("lunar-dense", out, episodes=3, seed=3, progress=False, resume=True)


# -- dataset info ----------------------------------------------------------------------------------
def test_dataset_info_shows_returns_and_action_histograms(dense, capsys):
    info = dataset_info(load_dataset(dense))
    assert info["kind"] == "demonstrations" and info["episodes"] == 4
    assert [a["name"] for a in info["actions"]] == ["main engine", "lateral engines"]
    assert sum(info["actions"][0]["histogram"]["counts"]) == info["steps"]
    assert info["returns"]["ci95"] > 0
    assert main(["dataset", "info", str(dense)]) == 0
    out = capsys.readouterr().out
    assert "human-like LunarLander heuristic" in out and "main engine" in out and "95% interval" in out
    assert main(["dataset", "info", str(dense), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["returns"]["mean"] == pytest.approx(info["returns"]["mean"])


# -- the command -----------------------------------------------------------------------------------
def demos_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_demos_arguments(parser)
    return parser.parse_args(list(argv))


def test_demos_command_records_and_reports(tmp_path, capsys):
    out = tmp_path / "cmd"
    assert (
        demos_command(
            demos_args("--env", "lunar-sparse", "--episodes", "2", "--out", str(out), "--no-progress")
        )
        == 0
    )
    assert f"{out}: 2 episodes" in capsys.readouterr().out
    assert load_demonstrations(out, make_task_env("lunar-sparse")).num_episodes == 2


# -- bad input -------------------------------------------------------------------------------------
def test_spaces_that_do_not_match_the_task(dense):
    with pytest.raises(OpforError) as exc:
        load_demonstrations(dense, gym.make("Pendulum-v1"))
    assert str(dense) in one_line(exc) and "does not match the task's" in str(exc.value)


def test_empty_demo_dir(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(OpforError) as exc:
        load_demonstrations(tmp_path / "empty")
    assert "empty" in one_line(exc) and str(tmp_path / "empty") in str(exc.value)


def test_missing_path(tmp_path):
    with pytest.raises(OpforError) as exc:
        load_demonstrations(tmp_path / "nowhere")
    assert "no such directory" in one_line(exc)


def test_a_directory_that_is_not_demonstrations(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hi")
    with pytest.raises(OpforError) as exc:
        load_demonstrations(tmp_path / "junk")
    assert "neither an opfor dataset" in one_line(exc)


def test_corrupt_shard(dense, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dense, bad)
    f = bad / "shards" / "shard-00000" / "actions.npy"
    data = bytearray(f.read_bytes())
    data[-3] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(OpforError) as exc:
        load_demonstrations(bad)
    assert "actions.npy" in one_line(exc) and "corrupt" in str(exc.value)


def test_scripted_demonstrator_only_flies_the_lander(tmp_path):
    with pytest.raises(OpforError, match="flies LunarLander"):
        record_demonstrations("Pendulum-v1", tmp_path / "p", episodes=1, progress=False)
    assert not (tmp_path / "p").exists()


# -- interventions ---------------------------------------------------------------------------------
def test_scripted_intervener_takes_over_past_the_tilt():
    iv = ScriptedIntervener.lander_tilt(threshold=0.3, hold=2)
    assert isinstance(iv, Intervener)
    upright = np.zeros(8, np.float32)
    tilted = upright.copy()
    tilted[4] = 0.5
    agent = np.array([0.5, 0.5], np.float32)
    iv.reset(upright)
    assert iv.act(upright, agent) is None
    taken = iv.act(tilted, agent)
    assert np.array_equal(taken, lander_heuristic(tilted))
    # It keeps the controls for `hold` more steps after the lander is upright again.
    assert iv.act(upright, agent) is not None and iv.act(upright, agent) is not None
    assert iv.act(upright, agent) is None
    assert iv.steps_taken_over == 3
