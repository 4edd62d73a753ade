"""``opfor col train``, ``compare``, ``methods``: every method runs, runs resume, bad input gets one line."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from col_helpers import lander_demos, pendulum_demos

from opfor.cli import main
from opfor.col.compare import compare_runs
from opfor.col.methods import METHODS
from opfor.col.train import make_model, read_episode_returns, read_rows, train_run, write_json, write_rows
from opfor.errors import OpforError

# Tiny networks and batches, so that a few hundred steps of every method take seconds.
SMALL = {"net_arch": [16, 16], "batch_size": 32}
PER_METHOD = {
    "dapg": {"n_steps": 128, "batch_size": 64, "pretrain_epochs": 1},
    "rlpd": {"utd_ratio": 2, "learning_starts": 100},
}


def _settings(method: str) -> dict:
    if method == "dapg":
        return {"net_arch": [16, 16], **PER_METHOD["dapg"]}
    if method == "rlpd":
        return {**SMALL, **PER_METHOD["rlpd"]}
    extra = (
        {"pretrain_steps": 20, "train_freq": 50, "gradient_steps": 5}
        if METHODS[method].algorithm == "col"
        else {}
    )
    return {**SMALL, **extra, **PER_METHOD.get(method, {})}


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_runs_a_few_hundred_steps(tmp_path, method):
    demos = pendulum_demos(1)
    run = train_run(
        "Pendulum-v1",
        method,
        tmp_path / method,
        demos=demos,
        steps=200,
        eval_every=100,
        eval_episodes=1,
        overrides=_settings(method),
        progress=False,
        print_lines=False,
    )
    rows = read_rows(run / "evaluations.csv")
    assert [r["steps"] for r in rows][-1] >= 200 and rows[0]["steps"] == 0
    assert all(np.isfinite(r["mean_return"]) for r in rows)
    meta = json.loads((run / "run.json").read_text())
    assert meta["final"]["steps"] == rows[-1]["steps"] and (run / "policy.zip").is_file()
    assert (run / "pretrained.zip").is_file() == (meta["pretrained_updates"] > 0)


def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path):
    demos = pendulum_demos(1)
    kw = {
        "demos": demos,
        "eval_every": 200,
        "eval_episodes": 1,
        "overrides": _settings("col"),
        "progress": False,
    }
    run = train_run("Pendulum-v1", "col", tmp_path / "r", steps=400, **kw)
    first = json.loads((run / "checkpoint" / "state.json").read_text())
    assert first["steps"] == 400 and first["pretrained_updates"] == 20
    train_run("Pendulum-v1", "col", run, steps=800, resume=True, **kw)
    rows = read_rows(run / "evaluations.csv")
    assert [r["steps"] for r in rows] == [0, 200, 400, 600, 800]
    episodes = read_episode_returns(run / "episode_returns.csv")  # each point's episodes, kept on resume
    assert list(episodes) == [0, 200, 400, 600, 800]
    means = [r["mean_return"] for r in rows]
    assert [episodes[r["steps"]].mean() for r in rows] == pytest.approx(means, abs=1e-3)
    state = json.loads((run / "checkpoint" / "state.json").read_text())
    assert state["pretrained_updates"] == 20  # pre-training is not redone
    assert state["updates"] == first["updates"] + 8 * 5  # the resumed part trained, a burst per 50 steps
    with pytest.raises(OpforError, match="exists and is not empty"):
        train_run("Pendulum-v1", "col", run, steps=800, **kw)
    with pytest.raises(OpforError, match="resume it with those"):
        train_run("Pendulum-v1", "col", run, steps=900, seed=5, resume=True, **kw)
    with pytest.raises(OpforError, match="nothing to resume"):
        train_run("Pendulum-v1", "col", tmp_path / "new", steps=900, resume=True, **kw)


def test_compare_draws_curves_and_tables_seeds(tmp_path):
    demos = pendulum_demos(1)
    runs = [
        train_run(
            "Pendulum-v1",
            "col",
            tmp_path / f"col-{seed}",
            demos=demos,
            steps=100,
            seed=seed,
            eval_every=50,
            eval_episodes=1,
            overrides=_settings("col"),
            progress=False,
        )
        for seed in (0, 1)
    ]
    summary = compare_runs(runs, tmp_path / "cmp")
    (group,) = summary["groups"]
    assert group["method"] == "col" and group["seeds"] == [0, 1] and group["final_ci95"] is not None
    assert len(group["handover"]) == 2
    assert (tmp_path / "cmp" / "curves.png").stat().st_size > 1000
    assert "| Pendulum-v1 | col | 2 |" in (tmp_path / "cmp" / "results.md").read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env", "lunar-dense", "--method", "colbc"], "unknown method 'colbc' (did you mean 'col-bc'"),
        (["--env", "CartPole-v1", "--method", "ddpg"], "has a Discrete action space"),
        (["--env", "lunar-moon", "--method", "col"], "unknown task 'lunar-moon'"),
        (["--env", "lunar-dense", "--method", "col"], "learns from demonstrations: give --demos"),
        (["--env", "lunar-dense", "--set", "lambda_bc"], "expected NAME=VALUE"),
        (["--env", "lunar-dense", "--set", "lamda_bc=2"], "no setting 'lamda_bc' (did you mean 'lambda_bc'"),
        (["--env", "lunar-dense", "--set", "tau=fast"], "--set tau=fast: expected float"),
        (["--env", "lunar-dense", "--steps", "0"], "--steps must be at least 1"),
    ],
)
def test_bad_input_gets_one_line_and_exit_1(tmp_path, capsys, argv, message):
    code = main(["col", "train", *argv, "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1


def test_demonstrations_that_do_not_fit_get_one_line(tmp_path, capsys):
    from opfor.col.demos import record_demonstrations

    lander = record_demonstrations("lunar-dense", tmp_path / "lander", episodes=1, progress=False)
    (tmp_path / "empty").mkdir()
    for task, demos, message in (
        ("Pendulum-v1", lander, "observation"),
        ("lunar-dense", tmp_path / "empty", str(tmp_path / "empty")),
        ("lunar-dense", tmp_path / "missing", "missing"),
    ):
        argv = [
            "col",
            "train",
            "--env",
            task,
            "--demos",
            str(demos),
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ]
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) <= 2, err
        assert not (tmp_path / "run").exists()


def _fake_run(folder, method: str, seed: int, returns: list[float], seconds_per_point: float = 10.0):
    """A run directory as ``opfor col train`` leaves it, with the given evaluation curve."""
    folder.mkdir(parents=True)
    meta = {"kind": "opfor-col-run", "task": "lunar-dense", "method": method, "seed": seed}
    write_json(folder / "run.json", {**meta, "pretrained_updates": 10 if method == "col" else 0})
    rows = [
        {
            "steps": k * 1000,
            "updates": 0,
            "seconds": seconds_per_point * (k + 1),
            "mean_return": r,
            "std_return": 0.0,
            "min_return": r,
            "max_return": r,
            "episodes": 5,
        }
        for k, r in enumerate(returns)
    ]
    write_rows(folder / "evaluations.csv", rows)
    return folder


def test_compare_cuts_at_a_budget_or_a_wall_time_and_pairs_each_method_with_col(tmp_path, capsys):
    runs = [
        _fake_run(tmp_path / "col-0", "col", 0, [100, 150, 200, 260]),
        _fake_run(tmp_path / "col-1", "col", 1, [110, 120, 210, 240]),
        _fake_run(tmp_path / "ddpg-0", "ddpg", 0, [-100, 50, 60]),
        _fake_run(tmp_path / "ddpg-1", "ddpg", 1, [-90, 0, 90]),
    ]
    rows = {g["method"]: g for g in compare_runs(runs, tmp_path / "all")["groups"]}
    assert rows["col"]["final_mean"] == 250 and rows["col"]["steps_to_250"] == 3000
    # ddpg ends at 2000 steps: paired with col's point at 2000 on each seed
    assert rows["ddpg"]["paired"]["diffs"] == [60 - 200, 90 - 210]
    assert rows["ddpg"]["paired"]["ci95"] is not None
    cut = {g["method"]: g for g in compare_runs(runs, tmp_path / "at", at_steps=1500)["groups"]}
    assert cut["col"]["final_mean"] == 135 and cut["col"]["final_steps"] == 1000
    assert cut["ddpg"]["paired"]["diffs"] == [50 - 150, 0 - 120]
    wall = {g["method"]: g for g in compare_runs(runs, tmp_path / "w", at_seconds=35)["groups"]}
    assert wall["col"]["final_steps"] == 2000 and wall["col"]["steps_to_250"] is None
    # a slower method: at 35 s it has its 1000-step point, CoL its 2000-step one
    slow = [
        _fake_run(tmp_path / f"rlpd-{s}", "rlpd", s, [-50, 240, 300], seconds_per_point=15.0) for s in (0, 1)
    ]
    both = {g["method"]: g for g in compare_runs(runs[:2] + slow, tmp_path / "w2", at_seconds=35)["groups"]}
    assert both["rlpd"]["final_steps"] == 1000 and both["rlpd"]["paired"]["diffs"] == [240 - 200, 240 - 210]
    assert main(["col", "compare", *map(str, runs), "--out", str(tmp_path / "c"), "--at", "-1"]) == 1
    assert "must not be negative" in capsys.readouterr().err
    assert main(["col", "compare", *map(str, runs), "--out", str(tmp_path / "c"), "--at-seconds", "5"]) == 1
    assert "no evaluation point within the cut" in capsys.readouterr().err
    assert main(["col", "compare", *map(str, runs), "--out", str(tmp_path / "c"), "--at", "2000"]) == 0
    assert "| lunar-dense | ddpg | 2 | 2k |" in capsys.readouterr().out


def test_compare_refuses_what_is_not_a_run(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["col", "compare", str(tmp_path / "empty"), "--out", str(tmp_path / "c")]) == 1
    assert "not a CoL run" in capsys.readouterr().err


def test_methods_lists_every_method_and_its_settings(capsys):
    assert main(["col", "methods"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in METHODS)
    assert main(["col", "methods", "col"]) == 0
    out = capsys.readouterr().out
    for line in ("lambda_bc = 1.0", "lambda_l2 = 1e-05", "expert_fraction = 0.25", "gamma = 0.99"):
        assert line in out
    assert (
        "batch_size = 256  [int]   (--paper: 512)" in out and "tau = 0.005  [float]   (--paper: 0.001)" in out
    )


def test_a_tasks_own_defaults_sit_between_cols_and_the_methods_and_users(monkeypatch, capsys):
    from opfor.col.methods import DEVIATIONS, method_settings
    from opfor.col.tasks import TASKS, Task

    task = Task(
        "pendulum-own", "Pendulum-v1", col_settings={"q_filter": False, "gamma": 0.9, "lambda_bc": 0.5}
    )
    monkeypatch.setitem(TASKS, task.name, task)
    col = method_settings(METHODS["col"], task=task.name)
    assert col["q_filter"] is False and col["gamma"] == 0.9 and DEVIATIONS["q_filter"] is True
    assert method_settings(METHODS["col"])["q_filter"] is True  # no task: CoL's defaults
    # The shipped tasks: the kill-box trains without the Q-filter, the lander tasks with it.
    assert method_settings(METHODS["col"], task="killbox-continuous")["q_filter"] is False
    assert all(method_settings(METHODS["col"], task=t)["q_filter"] for t in ("lunar-dense", "lunar-sparse"))
    sparse, dense = (method_settings(METHODS["col"], task=t) for t in ("lunar-sparse", "lunar-dense"))
    assert sparse["q_filter_margin"] == 0.1 and sparse["q_filter_independent"] is True
    assert sparse["q_filter_margin_decay"] == 60_000 and sparse["n_step"] == 10
    assert sparse["q_filter_warmup"] == 40_000 and dense["q_filter_warmup"] == 20_000
    assert sparse["n_step"] == 10 and "n_step" not in dense  # the sparse critic learns 10-step returns
    assert "q_filter_margin" not in dense  # the dense task keeps Nair et al.'s filter
    assert method_settings(METHODS["col-bc"], task=task.name)["lambda_bc"] == 0.0  # the method wins
    assert method_settings(METHODS["col"], {"gamma": 0.95}, task=task.name)["gamma"] == 0.95  # --set wins
    assert "gamma" not in method_settings(METHODS["td3+bc"], task=task.name)
    assert "gamma" not in method_settings(METHODS["col"], paper=True, task=task.name)
    assert main(["col", "methods", "col", "--env", task.name]) == 0
    out = capsys.readouterr().out
    assert "gamma = 0.9  [float]   (--paper: 0.99)   (pendulum-own's own default)" in out
    assert "tau = 0.005  [float]   (--paper: 0.001)\n" in out
    model = make_model(
        METHODS["col"], gym.make("Pendulum-v1"), pendulum_demos(1), seed=0, overrides=SMALL, task=task.name
    )
    assert model.gamma == 0.9 and model.q_filter is False


def test_eval_and_inspect_accept_a_col_run(tmp_path, capsys):
    demos = lander_demos(1, seed=3)
    run = train_run(
        "lunar-dense",
        "bc",
        tmp_path / "lander",
        demos=demos,
        steps=50,
        eval_every=50,
        eval_episodes=1,
        overrides={"net_arch": [16], "batch_size": 16, "pretrain_steps": 30},
        progress=False,
    )
    assert main(["eval", str(run), "--episodes", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert summary["episodes"] == 2 and np.isfinite(summary["mean"])
    out = tmp_path / "lander.rrd"
    assert main(["inspect", str(run), "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    import rerun as rr

    reader = rr.chunk.RrdReader(out)
    assert reader.blueprints()
    paths = {chunk.entity_path for chunk in reader.stream()}
    for entity in ("lander/trajectory", "lander/terrain", "actions/a0", "actions/a1", "q_pi", "reward"):
        assert f"/episode_0/{entity}" in paths, entity


class RowwisePolicy:
    """A deterministic policy acting on each row alone; records the batch sizes it was asked for."""

    def __init__(self):
        self.batches: list[int] = []

    def predict(self, obs, deterministic=True):
        obs = np.asarray(obs, np.float32)
        self.batches.append(1 if obs.ndim == 1 else len(obs))
        return np.clip(-2.0 * obs[..., 2:3] - obs[..., 0:1], -2, 2), None


def test_lockstep_evaluation_plays_each_seed_as_one_episode_at_a_time_would():
    import gymnasium as gym

    from opfor.col.train import evaluate

    seeds = [11, 12, 13, 14, 15]
    want = []
    for s in seeds:
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(RowwisePolicy().predict(obs)[0])
            total, done = total + float(r), term or trunc
        want.append(total)
    policy = RowwisePolicy()
    got = evaluate(policy, [gym.make("Pendulum-v1") for _ in range(2)], seeds)
    assert np.allclose(got, want, rtol=0, atol=1e-3) and len(set(np.round(want, 3))) == 5
    assert set(policy.batches) == {1, 2} and len(policy.batches) == 3 * 200  # chunks of 2, 2, 1


def test_the_sparse_task_is_recorded_in_the_env_spec():
    import gymnasium as gym

    from opfor.col.tasks import make_task_env

    env = make_task_env("lunar-sparse")
    assert [w.name for w in env.spec.additional_wrappers] == ["SparseEpisodeReward"]
    again = gym.make(env.spec)  # the spec alone rebuilds the sparse task
    again.reset(seed=0)
    rewards = []
    while True:
        _, r, term, trunc, info = again.step(np.zeros(2, np.float32))
        rewards.append(r)
        if term or trunc:
            break
    assert all(r == 0.0 for r in rewards[:-1]) and rewards[-1] != 0.0 and "dense_reward" in info


def test_demos_and_train_take_the_arena_of_killbox_continuous(tmp_path, capsys):
    from pathlib import Path

    arena = tmp_path / "short.yaml"
    text = Path("arenas/killbox.yaml").read_text().replace("episode_steps: 1000", "episode_steps: 60")
    arena.write_text(text)
    demos = tmp_path / "fsm"
    argv = ["col", "demos", "--env", "killbox-continuous", "--behavior", "behaviors/killbox_fsm.yaml"]
    assert main([*argv, "--episodes", "2", "--arena", str(arena), "--out", str(demos), "--no-progress"]) == 0
    meta = json.loads((demos / "meta.json").read_text())
    assert meta["arena"]["source"] == str(arena) and meta["arena"]["config"]["episode_steps"] == 60
    assert f"--arena {arena}" in meta["recording"]["command"]
    train = ["col", "train", "--env", "killbox-continuous", "--demos", str(demos), "--no-progress"]
    train += ["--steps", "60", "--eval-every", "60", "--eval-episodes", "1"]
    train += ["--set", "pretrain_steps=5", "--set", "batch_size=16", "--set", "net_arch=8"]
    capsys.readouterr()
    assert main([*train, "--out", str(tmp_path / "default-arena")]) == 1
    err = capsys.readouterr().err
    assert "recorded in another arena" in err and len(err.strip().splitlines()) == 1, err
    assert main([*train, "--arena", str(arena), "--out", str(tmp_path / "run")]) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["arena"] == str(arena) and run["final"]["steps"] >= 60
    capsys.readouterr()
    lunar = ["col", "train", "--env", "lunar-dense", "--method", "ddpg", "--arena", str(arena)]
    code = main([*lunar, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 1 and "not a kill-box" in err and len(err.strip().splitlines()) == 1, err
