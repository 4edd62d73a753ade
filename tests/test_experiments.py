"""opfor sweep, sweep report and compare: located errors, trials, failures, resuming, tables and plots.

Every trial is tiny (a 30 m arena of 24 enemies, 100-decision episodes, 3,000 recorded steps,
one epoch of a 16-unit MLP, 512 PPO decisions), so the suite pays seconds, not minutes; what is
checked is the machinery: that trials are counted once, failures are recorded, a second run
continues instead of repeating, the report has its rows and the plots are real pictures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from opfor.cli import main
from opfor.errors import OpforError

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"

ARENA = {"kind": "arena", "name": "tiny", "size": 30.0, "soldiers": {"count": 24, "enemy_fraction": 1.0}}
ARENA["episode_steps"] = 100
TINY = {
    "record": {"steps": 3000, "seed": 0},
    "policy": {"kind": "mlp", "hidden": 16, "layers": 1, "head_hidden": 16},
    "clone": {"epochs": 1, "batch_size": 256, "eval_steps": 500},
    "refine": {
        "steps": 512,
        "envs": 2,
        "ppo": {"n_steps": 128, "batch_size": 128},
        "critic_warmup": {"steps": 0},
        "eval": {"every": 512, "episodes": 2, "final_episodes": 1},
    },
}


def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture
def arena_file(tmp_path) -> Path:
    return write_yaml(tmp_path / "arena.yaml", ARENA)


def sweep_file(tmp_path: Path, arena_file: Path, **over) -> Path:
    data = {
        "kind": "sweep",
        "behavior": str(FSM),
        "arena": str(arena_file),
        "method": {"name": "MLP+BC", "kind": "bc+ppo"},
        "settings": TINY,
        "space": {
            "clone.lr": {"low": 1e-4, "high": 3e-3, "log": True},
            "refine.ppo.learning_rate": {"low": 1e-5, "high": 1e-3, "log": True},
            "policy.head_hidden": {"choices": [8, 16]},
        },
        "validation": {"episodes": 2, "seed": 2000},
        "trials": 3,
        "sampler": {"seed": 0, "startup_trials": 2},
    } | over
    return write_yaml(tmp_path / "sweep.yaml", data)


def read_png(path: Path) -> np.ndarray:
    """The picture's pixels, as a person would see them."""
    import matplotlib.image

    return matplotlib.image.imread(str(path))


def assert_real_picture(path: Path, min_width: int = 300, min_height: int = 100) -> None:
    img = read_png(path)
    assert img.shape[1] >= min_width and img.shape[0] >= min_height, img.shape
    # Not blank: the picture has many distinct colours and is not one flat field.
    assert img[..., :3].std() > 0.05
    assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 20


# -- located errors ------------------------------------------------------------------------------


def test_bad_space_is_reported_at_its_lines(tmp_path, arena_file):
    path = sweep_file(
        tmp_path,
        arena_file,
        space={
            "policy.head": {"low": 1, "high": 4},
            "clone.lr": {"low": 1e-2, "high": 1e-4, "log": True},
            "policy.layers": {"low": 1.5, "high": 3},
            "refine.ppo.n_epochs": {"choices": [3, "many"]},
            "record.workers": {"low": 0, "high": 2},
        },
    )
    with pytest.raises(OpforError) as err:
        main_load(path)
    text = str(err.value)
    lines = path.read_text().splitlines()

    def line_of(key: str) -> int:
        return next(i for i, line in enumerate(lines, 1) if line.strip().startswith(key))

    assert (
        f"{path}:{line_of('policy.head:')}:3: error: unknown setting 'policy.head': policy has no 'head'"
        in text
    )
    assert "(did you mean 'heads'?)" in text
    assert f"{path}:{line_of('low: 0.01')}:" in text
    assert "'clone.lr': low (0.01) is above high (0.0001)" in text
    assert "'policy.layers.low' must be an integer like the setting, got 1.5" in text
    assert "'refine.ppo.n_epochs' choice 'many' is not an integer" in text
    assert "'record.workers.low' (0) is below the setting's minimum 1" in text


def main_load(path: Path):
    from opfor.experiments import load_experiment

    return load_experiment(path)


def test_bad_experiment_files_are_located(tmp_path, arena_file):
    path = sweep_file(tmp_path, arena_file, method={"name": "x", "kind": "bc+ppx"}, trails=3)
    with pytest.raises(OpforError) as err:
        main_load(path)
    text = str(err.value)
    assert "unknown key 'trails' (did you mean 'trials'?)" in text
    assert "method kind 'bc+ppx' (did you mean 'bc+ppo'?)" in text
    space = {"clone.lr": {"low": 1e-4, "high": 1e-3}}
    path = sweep_file(tmp_path, arena_file, method={"kind": "ppo"}, space=space)
    with pytest.raises(OpforError, match=r"method 'ppo' has no clone stage, so 'clone\.lr' would change"):
        main_load(path)
    bad = dict(TINY, refine={"steps": 512, "ppo": {"learnin_rate": 1e-3}})
    path = sweep_file(tmp_path, arena_file, settings=bad)
    with pytest.raises(
        OpforError, match=r"sweep\.yaml:\d+:\d+: error: unknown key 'refine\.ppo\.learnin_rate'"
    ):
        main_load(path)
    path = sweep_file(tmp_path, arena_file, behavior="behaviors/nope.yaml")
    with pytest.raises(OpforError, match=r"behavior file 'behaviors/nope\.yaml' not found"):
        main_load(path)
    path = sweep_file(tmp_path, arena_file, objective=["reload-on-forwrd>=0.9"])
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 1  # unknown rule: a message, exit 1


# -- sweeps ----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sweep_report_resume_and_best_settings(tmp_path, arena_file, capsys):
    from opfor.experiments import load_study, sweep, sweep_report
    from opfor.experiments.settings import load_clone_settings
    from opfor.refinement import load_refine_config

    path = sweep_file(tmp_path, arena_file)
    out = tmp_path / "sw"
    first = sweep(path, out)
    assert first["ran"] == [0, 1, 2] and first["counted"] == 3 and first["states"]["complete"] == 3
    study = load_study(out)
    t0 = study.trials[0]
    assert {"retention:reload-on-forward", "test_accuracy", "seconds", "seconds_clone"} <= set(t0.user_attrs)
    assert 0.0 < t0.user_attrs["test_accuracy"] <= 1.0
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("trials/*/trial.json")}
    assert len(stamps) == 3

    # The same command continues the study: one more trial, none of the finished ones again.
    assert main(["sweep", str(path), "--out", str(out), "--trials", "4"]) == 0
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    study = load_study(out)
    assert [t.number for t in study.trials] == [0, 1, 2, 3]
    assert "this run ran 1" in capsys.readouterr().out

    report = sweep_report(out, tmp_path / "report")
    assert [r["parameter"] for r in report["correlations"]] == [
        "clone.lr",
        "refine.ppo.learning_rate",
        "policy.head_hidden",
    ]
    table = (tmp_path / "report" / "correlations.md").read_text()
    assert sum(line.startswith("| `") for line in table.splitlines()) == 3
    assert "| Pearson | p | Spearman | p |" in table
    assert_real_picture(tmp_path / "report" / "importances.png")
    assert set(report["importances"]) == {"clone.lr", "refine.ppo.learning_rate", "policy.head_hidden"}

    best = tmp_path / "report" / "best.yaml"
    best_trial = study.best_trial
    policy, training = load_clone_settings(best)
    assert training["lr"] == pytest.approx(best_trial.params["clone.lr"])
    assert policy["head_hidden"] == best_trial.params["policy.head_hidden"]
    refine_cfg = load_refine_config(best)
    assert refine_cfg.ppo.learning_rate == pytest.approx(best_trial.params["refine.ppo.learning_rate"])
    # opfor clone takes the file as it is, options on top of it.
    dataset = next((out / "datasets").iterdir())
    run = tmp_path / "clone"
    args = ["clone", str(dataset), "--config", str(best), "--out", str(run), "--no-progress", "--epochs", "1"]
    assert main(args) == 0
    made = json.loads((run / "run.json").read_text())["config"]
    assert made["policy"]["head_hidden"] == best_trial.params["policy.head_hidden"]
    assert made["training"]["lr"] == pytest.approx(best_trial.params["clone.lr"])


def test_failing_trial_is_recorded_and_the_sweep_goes_on(tmp_path, arena_file):
    from opfor.experiments import load_study, sweep, sweep_report

    path = sweep_file(
        tmp_path,
        arena_file,
        method={"name": "MLP", "kind": "ppo"},
        space={
            "refine.ppo.batch_size": {"choices": [128, 100000]},
            "refine.ppo.n_epochs": {"low": 1, "high": 2},
        },
        start_from=[
            {"refine.ppo.batch_size": 100000, "refine.ppo.n_epochs": 1},
            {"refine.ppo.batch_size": 128, "refine.ppo.n_epochs": 1},
        ],
        trials=2,
    )
    result = sweep(path, tmp_path / "sw")
    assert result["ran"] == [0, 1]
    assert result["failed"] == [0] and result["states"]["complete"] == 1
    failed = load_study(tmp_path / "sw").trials[0]
    assert "'ppo.batch_size' (100000) is larger than a rollout" in failed.user_attrs["error"]
    report = sweep_report(tmp_path / "sw", tmp_path / "report")
    assert report["failed"] == [0]
    assert "larger than a rollout" in (tmp_path / "report" / "trials.md").read_text()


# -- compare ---------------------------------------------------------------------------------------


@pytest.mark.slow
def test_compare_writes_every_table_and_the_plot_and_resumes(tmp_path, arena_file):
    from opfor.experiments import compare

    path = write_yaml(
        tmp_path / "compare.yaml",
        {
            "kind": "compare",
            "behavior": str(FSM),
            "arena": str(arena_file),
            "runs": 2,
            "settings": TINY,
            "test": {"episodes": 3, "seed": 0, "modes": ["argmax", "sampled"]},
            "methods": [
                {"name": "FSM", "kind": "behavior"},
                {"name": "MLP", "kind": "ppo"},
                {"name": "MLP+BC", "kind": "bc+ppo"},
                {
                    "name": "MLP+BC gated",
                    "kind": "bc+ppo",
                    "settings": {"refine": {"retain": {"rules": ["reload-on-forward>=0.9"], "penalty": 1.0}}},
                },
            ],
        },
    )
    out = tmp_path / "cmp"
    results = compare(path, out, reps=200)
    names = ["FSM", "MLP", "MLP+BC", "MLP+BC gated"]
    for mode in ("argmax", "sampled"):
        table = results["table2"][mode]
        assert list(table) == names
        for s in table.values():
            assert s["runs"] == 2
            assert s["mean_ci"][0] <= s["mean"] <= s["mean_ci"][1]
            assert s["iqm_ci"][0] <= s["iqm"] <= s["iqm_ci"][1]
            assert {"median", "max", "std"} <= set(s)
        assert set(results["improvement"][mode]) == set(names[1:])
        rules = {"reload-on-forward", "fire-only-at-enemies", "no-friendly-fire"}
        assert set(results["retention"][mode]["MLP"]) == rules
    # The two bc+ppo methods refine one clone per seed, cloned once.
    assert set(results["table4"]) == {"MLP+BC", "MLP+BC gated"}
    assert len([p for p in (out / "clones").iterdir() if p.is_dir()]) == 2
    # The behavior is deterministic given its episodes; run k is tested on seed 0+k.
    fsm_runs = results["methods"]["FSM"]["runs"]
    assert [r["episodes"]["seed"] for r in fsm_runs] == [0, 1]
    text = (out / "results.md").read_text()
    for heading in ("## Table 2", "## Table 4", "## Retention", "IQM 95% CI", "P(> behavior)"):
        assert heading in text
    assert json.loads((out / "results.json").read_text())["runs"] == {"finished": 8, "planned": 8}
    assert_real_picture(out / "boxplot.png", min_width=600)

    # Resumable: the finished runs are kept and skipped, and a lost one is redone alone.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/seed-*/result.json")}
    assert len(stamps) == 8
    (out / "runs" / "mlp" / "seed-1" / "result.json").unlink()
    lines: list[str] = []
    compare(path, out, reps=200, log=lines.append)
    assert lines[0].startswith("1 runs to do, 7 kept from earlier")
    kept = {p: s for p, s in stamps.items() if "mlp/seed-1" not in str(p)}
    assert {p: p.stat().st_mtime_ns for p in kept} == kept


def test_compare_refuses_kept_runs_of_other_settings(tmp_path, arena_file):
    from opfor.experiments import compare

    data = {
        "kind": "compare",
        "behavior": str(FSM),
        "arena": str(arena_file),
        "runs": 1,
        "test": {"episodes": 1, "modes": ["argmax"]},
        "methods": [{"name": "FSM", "kind": "behavior"}],
    }
    path = write_yaml(tmp_path / "compare.yaml", data)
    compare(path, tmp_path / "cmp", reps=50)
    result = tmp_path / "cmp" / "runs" / "fsm" / "seed-0" / "result.json"
    kept = json.loads(result.read_text())
    # A run kept by an older opfor, before the arena gained a setting: still the same run.
    del kept["settings"]["arena"]["rewards"]["wall_hit"]
    result.write_text(json.dumps(kept))
    lines: list[str] = []
    compare(path, tmp_path / "cmp", reps=50, log=lines.append)
    assert lines[0].startswith("0 runs to do, 1 kept")
    # ... unless that setting is now set to something else than its default.
    data["settings"] = {"arena": {"rewards": {"wall_hit": -3.0}}}
    write_yaml(path, data)
    with pytest.raises(OpforError, match=r"arena.rewards.wall_hit: not set -> -3.0"):
        compare(path, tmp_path / "cmp", reps=50)
    del data["settings"]
    data["test"]["episodes"] = 2
    write_yaml(path, data)
    with pytest.raises(OpforError, match=r"made with other settings.*test:"):
        compare(path, tmp_path / "cmp", reps=50)


def test_shipped_experiment_files_load(monkeypatch):
    """Every config in tools/experiments is valid as shipped (from the repository root, as documented)."""
    from opfor.experiments import load_experiment

    monkeypatch.chdir(ROOT)
    files = sorted((ROOT / "tools" / "experiments").glob("*.yaml"))
    assert {f.name for f in files} >= {"gpt2.yaml", "mlp.yaml", "mlp-fs.yaml", "paper.yaml", "cpu.yaml"}
    for f in files:
        config = load_experiment(f.relative_to(ROOT))
        assert config.path.name == f.name


@pytest.mark.slow
def test_interrupted_trial_is_lost_alone_and_its_point_tried_again(tmp_path, arena_file):
    import signal
    import subprocess
    import sys
    import time

    from opfor.experiments import load_study

    settings = dict(TINY, refine=dict(TINY["refine"], steps=4096, eval={"every": 4096, "episodes": 2}))
    path = sweep_file(
        tmp_path,
        arena_file,
        method={"name": "MLP", "kind": "ppo"},
        settings=settings,
        space={"refine.ppo.n_epochs": {"low": 1, "high": 3}},
        trials=1,
    )
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "opfor.cli", "sweep", str(path), "--out", str(out)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "trials" / "00000" / "refine" / "tb").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # a plain kill ends the trial as Ctrl-C does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    first = load_study(out).trials[0]
    assert first.state.name == "FAIL" and first.user_attrs["interrupted"] and "error" not in first.user_attrs
    # The next run takes the interrupted point first and fills the budget of one trial.
    assert main(["sweep", str(path), "--out", str(out)]) == 0
    trials = load_study(out).trials
    assert [t.state.name for t in trials] == ["FAIL", "COMPLETE"]
    assert trials[1].params == first.params and trials[1].user_attrs["retry_of"] == 0


def test_a_worker_that_lost_the_race_to_create_the_tables_opens_the_storage_again(tmp_path, monkeypatch):
    """PostgreSQL reports a concurrent CREATE TABLE as duplicate_table (42P07); the loser retries."""
    import importlib

    import optuna.storages

    sweep = importlib.import_module("opfor.experiments.sweep")  # the package's `sweep` is the function

    class DuplicateTable(Exception):
        sqlstate = "42P07"

    class ProgrammingError(Exception):
        orig = DuplicateTable()

    real, calls = optuna.storages.RDBStorage, []

    def racing(url, **kwargs):
        calls.append(url)
        if len(calls) == 1:
            raise ProgrammingError('relation "studies" already exists')
        return real(url, **kwargs)

    monkeypatch.setattr(optuna.storages, "RDBStorage", racing)
    monkeypatch.setattr(sweep.time, "sleep", lambda s: None)
    assert sweep.open_storage(f"sqlite:///{tmp_path / 'study.db'}") is not None
    assert len(calls) == 2
