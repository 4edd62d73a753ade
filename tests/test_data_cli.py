"""The dataset commands as a user types them, and recordings interrupted by kills and Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from opfor.cli import main
from opfor.data import load_dataset

ROOT = Path(__file__).resolve().parents[1]
FSM = str(ROOT / "behaviors" / "killbox_fsm.yaml")
STEPS = "8000"
# 6 soldiers in 40 m, 150-step episodes; 4 episodes per shard gives ~14 small shards.
ARENA_YAML = "kind: arena\nsize: 40\nsoldiers:\n  count: 6\nepisode_steps: 150\n"


@pytest.fixture(scope="module")
def arena(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("arena") / "tiny.yaml"
    path.write_text(ARENA_YAML)
    return str(path)


def record_args(out: Path, arena: str, workers: int, *extra: str) -> list[str]:
    return [
        "record", FSM, "--out", str(out), "--arena", arena, "--steps", STEPS, "--seed", "3",
        "--shard-episodes", "4", "--workers", str(workers), "--no-progress", *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def reference(tmp_path_factory, arena) -> Path:
    """The uninterrupted recording every interrupted one must end up equal to."""
    out = tmp_path_factory.mktemp("ref") / "ds"
    assert main(record_args(out, arena, 1)) == 0
    return out


def start(args: list[str]) -> subprocess.Popen:
    # A shell that runs the tests in the background (`make test &`, nohup) leaves SIGINT ignored,
    # and a child would inherit that: give the recorder the Ctrl-C a user's terminal gives it.
    return subprocess.Popen(
        [sys.executable, "-m", "opfor.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def shards(out: Path) -> list[Path]:
    d = out / "shards"
    return sorted(d.glob("shard-*")) if d.is_dir() else []


def wait_for_first_shard(proc: subprocess.Popen, out: Path) -> None:
    deadline = time.monotonic() + 60
    while not shards(out):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no shard was written within 60 s"
        time.sleep(0.002)


def worker_pids(pid: int) -> list[int]:
    """The multiprocessing workers among a process's children (not its resource tracker)."""
    kids = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        kids += [int(c) for c in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
    return [k for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def resume_and_compare(out: Path, arena: str, reference: Path, workers: int) -> None:
    assert main(record_args(out, arena, workers, "--resume")) == 0
    assert load_dataset(out).sha256 == load_dataset(reference).sha256


def test_resume_after_a_worker_is_killed(tmp_path, arena, reference):
    out = tmp_path / "ds"
    proc = start(record_args(out, arena, 2))
    wait_for_first_shard(proc, out)
    workers = worker_pids(proc.pid)
    assert len(workers) == 2
    for w in workers:
        os.kill(w, signal.SIGSTOP)
    written = len(shards(out))
    assert written < len(shards(reference)), "the recording finished before it could be interrupted"
    os.kill(workers[0], signal.SIGKILL)
    os.kill(workers[1], signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "a recording worker died" in err and "--resume" in err and "Traceback" not in err
    with pytest.raises(Exception, match="unfinished"):
        load_dataset(out)
    resume_and_compare(out, arena, reference, workers=1)


def test_resume_after_the_recorder_is_killed(tmp_path, arena, reference):
    out = tmp_path / "ds"
    proc = start(record_args(out, arena, 2))
    wait_for_first_shard(proc, out)
    workers = worker_pids(proc.pid)
    proc.kill()
    proc.communicate(timeout=60)
    # Orphaned workers notice within one episode and stop without writing.
    deadline = time.monotonic() + 30
    while any(Path(f"/proc/{w}").exists() and "Z" not in _state(w) for w in workers):
        assert time.monotonic() < deadline, "orphaned workers kept running"
        time.sleep(0.05)
    resume_and_compare(out, arena, reference, workers=1)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_resume_after_ctrl_c(tmp_path, arena, reference):
    out = tmp_path / "ds"
    proc = start(record_args(out, arena, 1))
    wait_for_first_shard(proc, out)
    os.kill(proc.pid, signal.SIGSTOP)
    assert len(shards(out)) < len(shards(reference))
    os.kill(proc.pid, signal.SIGINT)
    os.kill(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "--resume" in err and "Traceback" not in err
    resume_and_compare(out, arena, reference, workers=1)


def test_info_split_and_export_commands(reference, tmp_path, capsys, monkeypatch):
    assert main(["dataset", "info", str(reference)]) == 0
    out = capsys.readouterr().out
    assert "state-machine transitions" in out and "coverage:" in out and "of 13 declared" in out
    assert "engage" in out and "fire 100.0%" in out

    assert main(["dataset", "info", str(reference), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["steps"] == load_dataset(reference).num_steps >= int(STEPS)
    assert set(info["actions"]) == {
        "noop",
        "forward",
        "backward",
        "turn_left",
        "turn_right",
        "fire",
        "reload",
    }

    copy = tmp_path / "copy"
    import shutil

    shutil.copytree(reference, copy)
    assert main(["dataset", "split", str(copy), "--test-fraction", "0.3", "--seed", "1"]) == 0
    assert "test episodes (test fraction 0.3, seed 1)" in capsys.readouterr().out
    ds = load_dataset(copy)
    assert len(ds.test_episodes) == round(0.3 * ds.num_episodes)

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["dataset", "export", str(copy), "--minari", "opfor/tiny-v0"]) == 0
    assert "minari.load_dataset('opfor/tiny-v0')" in capsys.readouterr().out
    import minari

    assert minari.load_dataset("opfor/tiny-v0").total_steps == ds.num_steps


def test_user_errors_exit_1_with_one_clear_line(reference, tmp_path, capsys, arena):
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert main(["record", str(empty), "--out", str(tmp_path / "a"), "--no-progress"]) == 1
    assert "must be a YAML mapping" in capsys.readouterr().err

    assert main(["record", FSM, "--out", str(tmp_path / "b"), "--steps", "0"]) == 1
    assert "--steps must be at least 1, got 0" in capsys.readouterr().err

    assert main(record_args(reference, arena, 1)) == 1
    assert "already holds a dataset" in capsys.readouterr().err

    assert main(record_args(reference, arena, 1, "--resume", "--seed", "9")) == 1
    assert "cannot resume" in capsys.readouterr().err

    assert main(["dataset", "info", str(tmp_path)]) == 1
    assert "not an opfor dataset" in capsys.readouterr().err

    bad = tmp_path / "bad"
    import shutil

    shutil.copytree(reference, bad)
    label = bad / "shards" / "shard-00007" / "label.npy"
    label.write_bytes(label.read_bytes()[:-1] + b"\x7f")
    assert main(["dataset", "info", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "shard-00007/label.npy" in err and "corrupt" in err and "Traceback" not in err


def test_record_prints_progress_and_summary(tmp_path, arena, capsys):
    assert main(["record", FSM, "--out", str(tmp_path / "ds"), "--arena", arena, "--steps", "1500"]) == 0
    out, err = capsys.readouterr()
    assert "recording killbox" in err and "steps/s" in err and "ETA" in err
    assert "1500 steps, 10 episodes in 1 shard;" in out and "9 train / 1 test episodes" in out
