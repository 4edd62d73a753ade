"""opfor average: the weights are the runs' mean, the result is a complete run, mismatches are refused."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from refine_helpers import TINY_ENEMIES
from safetensors.torch import load_file

from opfor.cli import main
from opfor.errors import OpforError
from opfor.policies import load_run
from opfor.refinement import average_runs

FSM = Path(__file__).resolve().parents[1] / "behaviors" / "killbox_fsm.yaml"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two small mlp clones of one recording (seeds 0 and 1) and an mlp-fs one.

    Clones from fresh weights are what the docs say not to average; the tests here check the
    arithmetic and the guards, which do not depend on where the weights came from.
    """
    from opfor.clone import CloneConfig, clone
    from opfor.data import load_dataset, record_dataset
    from opfor.policies import PolicyConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("average")
    ds = load_dataset(
        record_dataset(FSM, root / "ds", arena=TINY_ENEMIES, steps=4_000, seed=0, progress=False)
    )
    small = PolicyConfig(kind="mlp", hidden=32, layers=1, head_hidden=32)
    made = {
        name: clone(
            ds, root / name, config, CloneConfig(epochs=1, batch_size=256, seed=seed), progress=False
        ).path
        for name, config, seed in (
            ("a", small, 0),
            ("b", small, 1),
            ("fs", PolicyConfig(kind="mlp-fs", frames=4, hidden=32, layers=1, head_hidden=32), 0),
        )
    }
    return SimpleNamespace(root=root, dataset=ds, **made)


def test_the_weights_are_the_runs_mean(runs, tmp_path):
    avg = average_runs([runs.a, runs.b], tmp_path / "avg")
    a, b, m = (load_file(str(p / "policy.safetensors")) for p in (runs.a, runs.b, avg.path))
    assert a.keys() == m.keys()
    assert all(torch.allclose(m[k], (a[k] + b[k]) / 2, atol=1e-7) for k in a)
    assert not all(torch.equal(m[k], a[k]) for k in a)


def test_the_average_of_one_run_with_itself_is_that_run(runs, tmp_path):
    avg = average_runs([runs.a, runs.a, runs.a], tmp_path / "same")
    obs = torch.randn(64, *avg.policy.observation_space.shape)
    with torch.no_grad():
        assert torch.equal(avg.policy._predict(obs, True), load_run(runs.a).policy._predict(obs, True))


def test_the_average_is_a_complete_run(runs, tmp_path):
    from stable_baselines3 import PPO

    avg = average_runs([runs.a, runs.b], tmp_path / "avg")
    m = json.loads((avg.path / "metrics.json").read_text())
    assert m["made_by"] == "opfor average" and m["sources"] == [str(runs.a), str(runs.b)]
    info = json.loads((avg.path / "run.json").read_text())
    assert info["dataset"]["sha256"] == runs.dataset.sha256
    assert avg.void_repeated_reload == load_run(runs.a).void_repeated_reload
    model = PPO.load(avg.path / "policy.zip", device="cpu")
    state = load_file(str(avg.path / "policy.safetensors"))
    assert all(torch.equal(model.policy.state_dict()[k], v) for k, v in state.items())


def test_cli_averages_and_the_result_plays(runs, tmp_path, capsys):
    out = tmp_path / "avg"
    assert main(["average", str(runs.a), str(runs.b), "--out", str(out)]) == 0
    assert "the average of 2 mlp runs" in capsys.readouterr().out
    assert main(["eval", str(out), "--episodes", "1"]) == 0
    assert load_run(out).arena.name == TINY_ENEMIES.name


def _edited_copy(run: Path, to: Path, file: str, edit) -> Path:
    """A copy of ``run`` (through average_runs, so a complete run) with one JSON file edited."""
    average_runs([run, run], to)
    data = json.loads((to / file).read_text())
    edit(data)
    (to / file).write_text(json.dumps(data))
    return to


def test_an_interrupted_average_is_written_again(runs, tmp_path):
    out = tmp_path / "avg"
    average_runs([runs.a, runs.b], out)
    (out / "run.json").unlink()  # what a Ctrl-C before the last file leaves
    (out / "policy.json.tmp").write_text("half a file")
    avg = average_runs([runs.a, runs.b], out)
    assert avg.metrics["sources"] == [str(runs.a), str(runs.b)]


def test_one_recording_named_by_other_paths_is_kept(runs, tmp_path):
    def rename(info):
        info["dataset"]["path"] = "elsewhere/ds"

    renamed = _edited_copy(runs.b, tmp_path / "renamed", "run.json", rename)
    avg = average_runs([runs.a, renamed], tmp_path / "avg")
    assert avg.info["dataset"]["sha256"] == runs.dataset.sha256


@pytest.mark.parametrize(
    "case, message",
    [
        ("one", "give at least two runs"),
        ("kinds", "a different network"),
        ("arena", "a different arena"),
        ("void", "void_repeated_reload is"),
        ("recording", "cloned from another recording"),
        ("exists", "already a run directory"),
        ("into-a-source", "already a run directory"),
        ("a-file", "exists and is not a directory"),
        ("not-empty", "exists and holds other files"),
    ],
)
def test_mismatches_are_refused(runs, tmp_path, capsys, case, message):
    sources, out = [runs.a, runs.b], tmp_path / "avg"
    edits = {
        "arena": ("policy.json", lambda d: d["arena"].update(size=d["arena"]["size"] + 1.0)),
        "void": ("policy.json", lambda d: d.update(void_repeated_reload=not d["void_repeated_reload"])),
        "recording": ("run.json", lambda d: d["dataset"].update(sha256="0" * 64)),
    }
    if case == "one":
        sources = [runs.a]
    elif case == "kinds":
        sources = [runs.a, runs.fs]
    elif case in edits:
        sources = [runs.a, _edited_copy(runs.b, tmp_path / "edited", *edits[case])]
    elif case == "exists":
        average_runs([runs.a, runs.b], out)
    elif case == "into-a-source":
        out = runs.b
    elif case == "a-file":
        out.write_text("not a directory")
    elif case == "not-empty":
        out.mkdir()
        (out / "notes.txt").write_text("someone's files")
    with pytest.raises(OpforError, match=message):
        average_runs(sources, out)
    assert main(["average", *map(str, sources), "--out", str(out)]) == 1
    assert message in capsys.readouterr().err
