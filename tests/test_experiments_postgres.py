"""opfor sweep scaled out: two workers share one study on a real PostgreSQL server, every trial counted once.

The server is a throwaway cluster of the machine's Debian PostgreSQL 15 (``initdb`` in a temp
dir, a free localhost port, stopped at the end). As root (CI), the server runs as the
``postgres`` user: PostgreSQL refuses to run as root.
"""

from __future__ import annotations

import json
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
PG_BIN = Path("/usr/lib/postgresql/15/bin")

pytestmark = pytest.mark.skipif(
    not (PG_BIN / "initdb").exists(), reason="Debian's PostgreSQL 15 server is not installed here"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def postgres():
    """A PostgreSQL server on a free localhost port; yields its URL, stops and removes it after."""
    # Its own temp dir: pytest's are private to root, and the server may run as another user.
    root = Path(tempfile.mkdtemp(prefix="opfor-pg-"))
    user = None
    if os.geteuid() == 0:
        user = "postgres"
        entry = pwd.getpwnam(user)
        os.chown(root, entry.pw_uid, entry.pw_gid)

    def pg(*cmd: str, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(PG_BIN / cmd[0]), *cmd[1:]], user=user, check=True, capture_output=True, **kw
        )

    data, port = root / "data", _free_port()
    pg("initdb", "-D", str(data), "-U", "opfor", "--auth=trust", "-E", "UTF8", "--no-sync")
    pg(
        "pg_ctl", "-D", str(data), "-l", str(root / "server.log"), "-w", "-t", "30",
        "-o", f"-p {port} -k {root} -c listen_addresses=127.0.0.1 -c fsync=off", "start",
    )  # fmt: skip
    try:
        pg("createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "opfor", "opfor_test")
        yield f"postgresql://opfor@127.0.0.1:{port}/opfor_test"
    finally:
        pg("pg_ctl", "-D", str(data), "-m", "immediate", "-w", "stop")
        shutil.rmtree(root, ignore_errors=True)


def test_two_workers_share_one_study_and_count_each_trial_once(tmp_path, postgres):
    from opfor.experiments import load_study

    arena = tmp_path / "arena.yaml"
    arena.write_text(
        yaml.safe_dump({"kind": "arena", "size": 30.0, "soldiers": {"count": 24}, "episode_steps": 100})
    )
    config = tmp_path / "sweep.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "kind": "sweep",
                "behavior": str(FSM),
                "arena": str(arena),
                "method": {"name": "MLP", "kind": "ppo"},
                "settings": {
                    "policy": {"kind": "mlp", "hidden": 16, "layers": 1, "head_hidden": 16},
                    "refine": {
                        "steps": 512,
                        "envs": 2,
                        "ppo": {"n_steps": 128, "batch_size": 128},
                        "eval": {"every": 512, "episodes": 2, "final_episodes": 1},
                    },
                },
                "space": {"refine.ppo.learning_rate": {"low": 1e-5, "high": 1e-3, "log": True}},
                "validation": {"episodes": 2},
                "trials": 5,
                "sampler": {"startup_trials": 2},
            }
        )
    )
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "opfor.cli", "sweep", str(config)]
    command += ["--storage", postgres, "--study", "shared"]
    workers = [
        subprocess.Popen(
            [*command, "--out", str(tmp_path / f"machine-{i}"), "--json"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(2)
    ]
    outputs = [w.communicate(timeout=300) for w in workers]
    for w, (_, err) in zip(workers, outputs, strict=True):
        assert w.returncode == 0, err[-2000:]
    ran = [set(json.loads(out)["ran"]) for out, _ in outputs]
    assert not ran[0] & ran[1], "a trial was run by both workers"

    study = load_study("shared", storage=postgres)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(complete) == 5 and len({t.number for t in complete}) == 5
    # Every counted trial was run by exactly one of the two, in its own output dir.
    assert {t.number for t in complete} == ran[0] | ran[1]
    for t in complete:
        owner = 0 if t.number in ran[0] else 1
        assert Path(t.user_attrs["dir"]).parent.parent == tmp_path / f"machine-{owner}"
        assert (Path(t.user_attrs["dir"]) / "trial.json").is_file()
    # Nothing else was counted: a trial asked for after the budget was full is marked surplus.
    extra = [t for t in study.trials if t not in complete]
    assert all(t.user_attrs.get("surplus") for t in extra)
