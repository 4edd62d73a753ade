"""Demonstrations for Cycle-of-Learning: the human-like demonstrator, recording and loading, resume,
``opfor dataset info``, interventions, and each bad input as one clear line."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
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


def test_demos_command_records_and_reports(tmp_path, capsys, minari_root):
    import minari

    out = tmp_path / "cmd"
    assert (
        demos_command(
            demos_args("--env", "lunar-sparse", "--episodes", "2", "--out", str(out), "--no-progress")
        )
        == 0
    )
    assert f"{out}: 2 episodes" in capsys.readouterr().out
    assert load_demonstrations(out, make_task_env("lunar-sparse")).num_episodes == 2
    again = demos_args(
        "--env", "lunar-sparse", "--episodes", "3", "--out", str(out), "--resume", "--no-progress"
    )
    assert demos_command(again) == 0
    assert f"{out}: 3 episodes" in capsys.readouterr().out
    exported = demos_args("--env", "lunar-sparse", "--episodes", "3", "--out", str(out), "--resume",
                          "--no-progress", "--minari", "me/sparse-v0")  # fmt: skip
    assert demos_command(exported) == 0
    assert minari.load_dataset("me/sparse-v0").total_episodes == 3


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


def test_demonstrations_are_not_for_cloning_or_replay(dense, tmp_path, capsys):
    assert main(["clone", str(dense), "--policy", "mlp", "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert f"{dense}: holds demonstrations with continuous actions" in err and "Traceback" not in err
    assert main(["inspect", str(dense), "--episode", "0", "--out", str(tmp_path / "x.rrd")]) == 1
    assert "the dataset's actions ('main engine', 'lateral engines') are not" in capsys.readouterr().err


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


# -- a behavior on the continuous kill-box ---------------------------------------------------------
@pytest.fixture(scope="module")
def killbox_demos(tmp_path_factory) -> Path:
    """Two episodes of the reference state machine on killbox-continuous."""
    from tests.conftest import FSM_PATH

    out = tmp_path_factory.mktemp("kb") / "demos"
    return record_demonstrations(
        "killbox-continuous", out, episodes=2, demonstrator=str(FSM_PATH), seed=1, progress=False
    )


def test_behavior_demonstrations_are_the_discrete_episodes(killbox_demos, fsm):
    """The recorded continuous episode is the state machine's discrete one, through the mapping."""
    from opfor.arena import KillBoxEnv
    from opfor.arena.continuous import continuous_actions

    d = load_demonstrations(killbox_demos, make_task_env("killbox-continuous"))
    env = KillBoxEnv()
    obs, _ = env.reset(seed=episode_seed(1, 0))
    fsm.reset()
    rows = np.flatnonzero(d.episode == 0)
    for i in rows:
        assert np.array_equal(obs, d.observations[i])
        a = fsm.act(env.percept_reader.read(obs))
        assert np.array_equal(d.actions[i], continuous_actions(a))
        obs, r, *_ = env.step(a)
        assert np.float32(r) == d.rewards[i]
    meta = json.loads((killbox_demos / "meta.json").read_text())
    assert meta["behavior"]["name"] == "killbox" and meta["arena"]["config"]["name"] == "killbox"
    assert meta["demonstrator"]["mapping"]["discrete_to_continuous"][1] == [0.0, 1.0, -1.0, -1.0]


def test_a_kill_box_recording_loads_as_continuous_demonstrations(tmp_path, small_arena, fsm_path):
    """`opfor record`'s datasets of an authored behavior are demonstrations of killbox-continuous."""
    from opfor.arena.continuous import KillBoxContinuousEnv, continuous_actions
    from opfor.data import record_dataset

    ds = record_dataset(fsm_path, tmp_path / "rec", arena=small_arena, steps=400, progress=False)
    d = load_demonstrations(ds, KillBoxContinuousEnv(config=small_arena))
    rec = load_dataset(ds)
    assert np.array_equal(d.actions, continuous_actions(rec.column("actions")))
    assert np.array_equal(d.observations, rec.column("obs")) and len(d) == rec.num_steps
    fewer_rays = replace(small_arena, sensor=replace(small_arena.sensor, rays=11))
    with pytest.raises(OpforError) as exc:
        load_demonstrations(ds, KillBoxContinuousEnv(config=fewer_rays))
    assert "observation space" in one_line(exc) and "(57,)" in str(exc.value)


def test_a_behavior_file_that_does_not_fit_the_kill_box(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "kind: state_machine\nname: bad\ninitial: a\nstates:\n  a:\n    action: jump\n"
        "    transitions:\n      - to: a\n        when: enemy_ahaed\n"
    )
    with pytest.raises(OpforError) as exc:
        record_demonstrations(
            "killbox-continuous", tmp_path / "o", episodes=1, demonstrator=str(bad), progress=False
        )
    text = str(exc.value)
    assert f"{bad}:6:" in text and "jump" in text and "enemy_ahaed" in text
    assert not (tmp_path / "o").exists()


def test_a_behavior_demonstrates_only_the_kill_box(tmp_path, fsm_path):
    with pytest.raises(OpforError) as exc:
        record_demonstrations(
            "lunar-dense", tmp_path / "o", episodes=1, demonstrator=str(fsm_path), progress=False
        )
    assert "demonstrates the kill-box" in one_line(exc)


def test_a_missing_behavior_file(tmp_path):
    with pytest.raises(OpforError) as exc:
        record_demonstrations(
            "killbox-continuous",
            tmp_path / "o",
            episodes=1,
            demonstrator=str(tmp_path / "nope.yaml"),
            progress=False,
        )
    assert "nope.yaml" in one_line(exc)


# -- Minari ----------------------------------------------------------------------------------------
@pytest.fixture
def minari_root(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.mark.parametrize("task", ["lunar-sparse", "killbox-continuous"])
def test_minari_out_and_back_in(task, dense, killbox_demos, tmp_path, minari_root):
    import minari

    from opfor.data import export_minari

    src = (
        killbox_demos
        if task == "killbox-continuous"
        else record_demonstrations("lunar-sparse", tmp_path / "sparse", episodes=2, seed=3, progress=False)
    )
    path = export_minari(src, f"opfor/{task}-v0")
    md = minari.load_dataset(f"opfor/{task}-v0")
    env = md.recover_environment()  # the task's env, the sparse wrapper included
    ours = load_demonstrations(src)
    for source in (f"opfor/{task}-v0", path, path / "data"):
        back = load_demonstrations(source, env)
        assert back.source == str(source)
        for field in ("observations", "actions", "rewards", "next_observations", "terminated", "truncated"):
            assert np.array_equal(getattr(back, field), getattr(ours, field)), field
    if task == "lunar-sparse":
        assert type(env).__name__ == "SparseEpisodeReward"


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_users_own_minari_dataset_loads(minari_root):
    """A dataset made with Minari's own API (no opfor), e.g. someone's LunarLander episodes."""
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make("LunarLanderContinuous-v3")
    rng = np.random.default_rng(0)
    buffers = []
    for k in range(3):
        obs, _ = env.reset(seed=k)
        o, a, r, te, tr = [obs], [], [], [], []
        while True:
            act = rng.uniform(-1, 1, 2).astype(np.float32)
            obs, rew, terminated, truncated, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew), te.append(terminated), tr.append(truncated)
            if terminated or truncated:
                break
        buffers.append(EpisodeBuffer(id=k, seed=k, observations=np.array(o), actions=np.array(a),
                                     rewards=r, terminations=te, truncations=tr))  # fmt: skip
    minari.create_dataset_from_buffers("someone/lunar-random-v0", buffers, env=env, data_format="arrow")
    d = load_demonstrations("someone/lunar-random-v0", make_task_env("lunar-dense"))
    assert d.num_episodes == 3 and len(d) == sum(len(b.actions) for b in buffers)
    assert np.array_equal(d.actions[: len(buffers[0].actions)], buffers[0].actions)
    with pytest.raises(OpforError) as exc:
        load_demonstrations("someone/lunar-random-v0", make_task_env("killbox-continuous"))
    assert "someone/lunar-random-v0" in one_line(exc) and "does not match" in str(exc.value)


def test_no_such_minari_dataset(minari_root):
    with pytest.raises(OpforError) as exc:
        load_demonstrations("someone/nothing-v0")
    assert "no local Minari dataset" in one_line(exc)


# -- a person at the keyboard, headless ------------------------------------------------------------
@pytest.fixture
def headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    import pygame

    yield pygame
    pygame.display.quit()


def _key(pygame, down: bool, name: str):
    return pygame.event.Event(pygame.KEYDOWN if down else pygame.KEYUP, key=pygame.key.key_code(name))


def test_keyboard_demonstrator_reads_posted_keys(headless):
    from opfor.col.demonstrators import KeyboardDemonstrator, SessionClosed

    pg = headless
    env = make_task_env("lunar-dense", render_mode="rgb_array")
    demo = KeyboardDemonstrator(env, fps=0)
    obs, _ = env.reset(seed=0)
    pg.event.post(_key(pg, True, "up"))  # the first key starts the episode (and is held)
    demo.reset(obs, 0)
    assert np.array_equal(demo.act(obs), [1.0, 0.0])
    pg.event.post(_key(pg, True, "left"))
    assert np.array_equal(demo.act(obs), [1.0, -1.0])
    pg.event.post(_key(pg, False, "up"))
    pg.event.post(_key(pg, False, "left"))
    pg.event.post(_key(pg, True, "right"))
    assert np.array_equal(demo.act(obs), [-1.0, 1.0])
    assert pg.display.get_surface().get_size() == (600, 400)
    pg.event.post(_key(pg, True, "escape"))
    with pytest.raises(SessionClosed):
        demo.act(obs)
    demo.close()


def test_keyboard_on_the_kill_box(headless):
    from opfor.col.demonstrators import KeyboardDemonstrator

    pg = headless
    env = make_task_env("killbox-continuous", render_mode="rgb_array")
    demo = KeyboardDemonstrator(env, fps=0)
    obs, _ = env.reset(seed=0)
    pg.event.post(_key(pg, True, "space"))
    demo.reset(obs, 0)
    pg.event.post(_key(pg, True, "up"))
    pg.event.post(_key(pg, True, "left"))
    assert np.array_equal(demo.act(obs), [1.0, 1.0, 1.0, -1.0])
    pg.event.post(_key(pg, False, "space"))
    pg.event.post(_key(pg, True, "r"))
    assert np.array_equal(demo.act(obs), [1.0, 1.0, -1.0, 1.0])
    demo.close()


def _pressing_a_key_at_every_poll(monkeypatch, pygame):
    """The person presses (and releases) a key that flies nothing, over and over: episodes start."""
    from opfor.col.demonstrators import KeyboardWindow

    real = KeyboardWindow.poll

    def poll(self):
        pygame.event.post(_key(pygame, True, "a"))
        pygame.event.post(_key(pygame, False, "a"))
        return real(self)

    monkeypatch.setattr(KeyboardWindow, "poll", poll)


def test_human_demonstrations_record_headless(headless, monkeypatch, tmp_path, capsys):
    _pressing_a_key_at_every_poll(monkeypatch, headless)
    out = tmp_path / "human"
    args = demos_args(
        "--env", "lunar-dense", "--episodes", "2", "--out", str(out), "--human", "--fps", "0", "--no-progress"
    )
    assert demos_command(args) == 0
    d = load_demonstrations(out, make_task_env("lunar-dense"))
    assert d.num_episodes == 2 and np.all(d.actions == [-1.0, 0.0])  # nobody touched the engines
    meta = json.loads((out / "meta.json").read_text())
    assert meta["demonstrator"]["kind"] == "human" and meta["recording"]["shard_episodes"] == 1
    assert len(list((out / "shards").glob("shard-*"))) == 2


def test_closing_the_window_keeps_the_finished_episodes(headless, monkeypatch, tmp_path):
    from opfor.col.demonstrators import KeyboardDemonstrator, SessionClosed

    _pressing_a_key_at_every_poll(monkeypatch, headless)
    real = KeyboardDemonstrator.reset

    def reset(self, obs, seed):
        if self.episode == 1:  # the person closes the window before the third episode
            raise SessionClosed
        real(self, obs, seed)

    monkeypatch.setattr(KeyboardDemonstrator, "reset", reset)
    out = tmp_path / "closed"
    with pytest.raises(KeyboardInterrupt):
        record_demonstrations("lunar-dense", out, episodes=3, demonstrator="human", fps=0, progress=False)
    assert len(list((out / "shards").glob("shard-*"))) == 2
    monkeypatch.setattr(KeyboardDemonstrator, "reset", real)
    record_demonstrations(
        "lunar-dense", out, episodes=3, demonstrator="human", fps=0, progress=False, resume=True
    )
    assert load_demonstrations(out).num_episodes == 3


def test_keyboard_intervener_takes_over_while_shift_is_held(headless):
    from opfor.col.intervention import KeyboardIntervener

    pg = headless
    env = make_task_env("lunar-dense", render_mode="rgb_array")
    iv = KeyboardIntervener(env, fps=0)
    assert isinstance(iv, Intervener)
    obs, _ = env.reset(seed=0)
    iv.reset(obs)
    agent = np.array([0.3, 0.3], np.float32)
    pg.event.post(_key(pg, True, "up"))
    assert iv.act(obs, agent) is None  # flying keys alone do not take over
    pg.event.post(_key(pg, True, "left shift"))
    assert np.array_equal(iv.act(obs, agent), [1.0, 0.0])
    pg.event.post(_key(pg, False, "left shift"))
    assert iv.act(obs, agent) is None
    assert iv.steps_taken_over == 1
    iv.close()


def test_human_needs_a_task_with_keys(headless, tmp_path):
    with pytest.raises(OpforError) as exc:
        record_demonstrations(
            "Pendulum-v1", tmp_path / "p", episodes=1, demonstrator="human", fps=0, progress=False
        )
    assert "no keyboard controls" in one_line(exc)


@pytest.mark.parametrize("driver", [None, "no-such-driver"])
def test_human_needs_a_display(driver, monkeypatch, tmp_path):
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    if driver:
        monkeypatch.setenv("SDL_VIDEODRIVER", driver)
    with pytest.raises(OpforError) as exc:
        record_demonstrations("lunar-dense", tmp_path / "h", episodes=1, demonstrator="human", progress=False)
    assert "needs a window" in one_line(exc)
    assert not (tmp_path / "h").exists()


def test_interveners_by_name(headless):
    from opfor.col.intervention import KeyboardIntervener, make_intervener

    lander = make_task_env("lunar-dense", render_mode="rgb_array")
    tilt = make_intervener("lander-tilt:0.2", lander)
    assert (
        isinstance(tilt, ScriptedIntervener)
        and tilt.act(np.full(8, 0.3, np.float32), np.zeros(2)) is not None
    )
    assert isinstance(make_intervener("keyboard", lander, fps=0), KeyboardIntervener)
    for bad, message in (("keybord", "did you mean 'keyboard'"), ("lander-tilt:x", "radians above 0")):
        with pytest.raises(OpforError, match=message):
            make_intervener(bad, lander)
    with pytest.raises(OpforError, match="flies LunarLander"):
        make_intervener("lander-tilt", make_task_env("killbox-continuous"))


# -- `opfor col demos` and `opfor col train --demos` as a user types them --------------------------
def test_opfor_col_demos_as_typed(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "typed"
    done = subprocess.run(
        [sys.executable, "-m", "opfor.cli", "col", "demos", "--env", "lunar-dense", "--episodes", "2",
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"{out}: 2 episodes" in done.stdout
    assert load_demonstrations(out, make_task_env("lunar-dense")).num_episodes == 2


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "lunar-dense", "--behavior", "{fsm}"], "demonstrates the kill-box"),
        (["--env", "lunar-dense", "--episodes", "0"], "--episodes must be at least 1"),
        (["--env", "lunar-dense", "--fps", "5"], "--fps paces a person at the keyboard"),
        (["--env", "CartPole-v1"], "Discrete action space"),
        (["--env", "lunar-dens"], "did you mean 'lunar-dense'"),
        (["--env", "killbox-continuous"], "flies LunarLander"),
        (["--env", "killbox-continuous", "--behavior", "{bad}"], "bad.yaml:6:"),
        (["--env", "killbox-continuous", "--behavior", "{missing}"], "missing.yaml"),
    ],
)
def test_opfor_col_demos_bad_input(argv, message, tmp_path, capsys, fsm_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: state_machine\nname: bad\ninitial: a\nstates:\n  a:\n    action: jump\n")
    subs = {"{fsm}": str(fsm_path), "{bad}": str(bad), "{missing}": str(tmp_path / "missing.yaml")}
    out = tmp_path / "out"
    code = main(["col", "demos", *[subs.get(a, a) for a in argv], "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err, err
    assert "internal error" not in err and not out.exists()


def test_opfor_col_demos_human_headless(headless, monkeypatch, tmp_path, capsys):
    _pressing_a_key_at_every_poll(monkeypatch, headless)
    out = tmp_path / "h"
    argv = [
        "col",
        "demos",
        "--env",
        "lunar-sparse",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--human",
        "--fps",
        "0",
    ]
    assert main([*argv, "--no-progress"]) == 0
    assert load_demonstrations(out).num_episodes == 1


def test_opfor_col_train_refuses_bad_demonstrations(dense, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    cases = [
        (dense, "does not match the task's"),
        (tmp_path / "empty", "the directory is empty"),
        (tmp_path / "nowhere", "no such directory"),
    ]
    for demos, message in cases:
        argv = ["col", "train", "--env", "killbox-continuous", "--demos", str(demos), "--steps", "200",
                "--out", str(tmp_path / "run"), "--no-progress"]  # fmt: skip
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert message in err and str(demos) in err and "Traceback" not in err, err
