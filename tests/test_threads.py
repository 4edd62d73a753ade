"""Thread defaults: torch and onnxruntime run on one thread unless told otherwise, in every command."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
import torch

from opfor.arena import ArenaConfig
from opfor.cli import main
from opfor.clone import CloneConfig, clone
from opfor.data import record_dataset
from opfor.errors import OpforError
from opfor.threads import resolve_threads, use_torch_threads


@pytest.fixture
def restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_default_is_one_thread_unless_omp_num_threads_says_otherwise(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert resolve_threads() == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert resolve_threads() == 3
    assert resolve_threads(2) == 2  # an explicit choice wins
    assert resolve_threads(0) == len(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match="at least 0"):
        resolve_threads(-1)


def test_use_torch_threads_sets_torch(monkeypatch, restore_threads):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    torch.set_num_threads(2)
    assert use_torch_threads() == 1
    assert torch.get_num_threads() == 1


def test_clone_trains_on_one_thread_by_default(tmp_path, monkeypatch, fsm_path, restore_threads):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    base = ArenaConfig()
    arena = replace(base, size=40.0, soldiers=replace(base.soldiers, count=6), episode_steps=50)
    # No test episodes: clone refuses the dataset, after choosing its threads (its first act).
    record_dataset(fsm_path, tmp_path / "ds", arena=arena, steps=100, progress=False, test_fraction=0.0)
    torch.set_num_threads(2)
    with pytest.raises(OpforError, match="cloning needs train and test episodes"):
        clone(tmp_path / "ds", tmp_path / "run", "mlp", CloneConfig(epochs=1), progress=False)
    assert torch.get_num_threads() == 1


def test_clone_refuses_negative_threads(tmp_path, capsys):
    assert main(["clone", str(tmp_path), "--out", str(tmp_path / "run"), "--threads", "-1"]) == 1
    assert "--threads must be at least 0" in capsys.readouterr().err


def test_onnx_session_uses_one_thread(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    import onnx
    from onnx import TensorProto, helper

    from opfor.threads import onnx_session

    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    onnx.save(helper.make_model(graph), str(tmp_path / "m.onnx"))
    session = onnx_session(str(tmp_path / "m.onnx"))
    options = session.get_session_options()
    assert options.intra_op_num_threads == 1
    assert options.inter_op_num_threads == 1


def test_record_workers_default_to_the_cores_the_process_may_use():
    import subprocess
    import sys

    # Under taskset (or a container's CPU set) the machine's core count would overcommit the cores.
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))});"
        "from opfor.cli import build_parser;"
        "print(build_parser().parse_args(['record', 'b.yaml', '--out', 'd']).workers)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1"
