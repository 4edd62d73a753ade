"""Behavior cloning: it learns, history matters in a timed state, runs are reproducible and resumable."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from opfor.arena import ArenaConfig
from opfor.clone import CloneConfig, clone
from opfor.data import load_dataset, record_dataset
from opfor.errors import OpforError
from opfor.policies import PolicyConfig

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"

# A timed state no single observation can see: the agent stands still, waits three decisions,
# fires, reloads, waits again. After the reload the observation stays the same for four
# decisions, the last of which fires; only the decisions since the shot tell which one it is.
# A policy that sees one observation is right at best 4 decisions in 5; one that sees the last
# few can be right always.
METRONOME = """\
kind: state_machine
name: metronome
initial: wait
states:
  wait:
    action: noop
    transitions:
      - to: shoot
        when: time_in_state >= 3
  shoot:
    action: fire
    transitions:
      - to: reload
        when: time_in_state >= 1
  reload:
    action: reload
    transitions:
      - to: wait
        when: time_in_state >= 1
"""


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
def metronome(tmp_path_factory):
    """The metronome recorded for 4000 steps."""
    root = tmp_path_factory.mktemp("metronome")
    (root / "metronome.yaml").write_text(METRONOME)
    arena = small_arena()
    record_dataset(
        root / "metronome.yaml",
        root / "data",
        # The metronome never looks: 11 rays instead of 41 keep its small networks small.
        arena=replace(arena, sensor=replace(arena.sensor, rays=11)),
        steps=4000,
        progress=False,
        test_fraction=0.2,
    )
    return load_dataset(root / "data")


@pytest.fixture(scope="module")
def fsm_data(tmp_path_factory):
    """The reference state machine recorded for 20k steps in the small arena."""
    path = tmp_path_factory.mktemp("fsm") / "data"
    record_dataset(FSM, path, arena=small_arena(), steps=20_000, progress=False, test_fraction=0.2)
    return load_dataset(path)


SIZES = {"hidden": 64, "head_hidden": 64, "embed": 32, "transformer_layers": 2, "heads": 2}


def _clone(dataset, out, kind, frames=0, epochs=6, **training):
    # The transformer needs more, gentler steps: 32-label batches at 1e-3.
    fast = {"batch_size": 32, "lr": 1e-3} if kind == "gpt2" else {"batch_size": 128, "lr": 3e-3}
    config = CloneConfig(epochs=epochs, **{**fast, **training})
    return clone(dataset, out, PolicyConfig(kind=kind, frames=frames, **SIZES), config, progress=False)


@pytest.mark.slow
def test_history_beats_a_single_observation_on_a_timed_state(metronome, tmp_path):
    """mlp cannot count the waiting decisions; mlp-fs and gpt2 can."""
    acc = {}
    for kind, frames, epochs in (("mlp", 0, 4), ("mlp-fs", 6, 6), ("gpt2", 6, 8)):
        acc[kind] = _clone(metronome, tmp_path / kind, kind, frames, epochs).metrics["test_accuracy"]
    assert acc["mlp"] <= 0.81, acc
    assert acc["mlp-fs"] >= 0.98, acc
    assert acc["gpt2"] >= 0.98, acc


@pytest.mark.slow
def test_cloning_the_reference_fsm_reaches_high_test_accuracy(fsm_data, tmp_path):
    """A frame-stacked MLP clones the reference state machine well from a small recording."""
    run = _clone(fsm_data, tmp_path / "run", "mlp-fs", epochs=8)
    m = run.metrics
    assert m["test_accuracy"] >= 0.88, m["test_accuracy"]
    # Whole held-out episodes, scored as the policy acts: every step of each.
    assert m["test_steps"] == sum(fsm_data.episodes[k].length for k in fsm_data.test_episodes)
    assert m["history"][-1]["test_accuracy"] > m["history"][0]["test_accuracy"]


def _weights(run) -> dict[str, torch.Tensor]:
    return dict(run.policy.state_dict())


def test_same_seed_same_weights(metronome, tmp_path):
    """Cloning is deterministic for a seed, and the seed matters."""
    a = _clone(metronome, tmp_path / "a", "gpt2", frames=4, epochs=1)
    b = _clone(metronome, tmp_path / "b", "gpt2", frames=4, epochs=1)
    c = _clone(metronome, tmp_path / "c", "gpt2", frames=4, epochs=1, seed=1)
    wa, wb, wc = _weights(a), _weights(b), _weights(c)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)
    assert (a.path / "policy.safetensors").read_bytes() == (b.path / "policy.safetensors").read_bytes()


def test_interrupted_clone_resumes_to_the_same_weights(metronome, tmp_path):
    """Ctrl-C after an epoch keeps a checkpoint; --resume finishes with the uninterrupted result."""
    whole = _clone(metronome, tmp_path / "whole", "mlp-fs", frames=4, epochs=2)

    def interrupt(row):
        raise KeyboardInterrupt

    out = tmp_path / "cut"
    config = CloneConfig(epochs=2, batch_size=128, lr=3e-3)
    policy = PolicyConfig(kind="mlp-fs", frames=4, **SIZES)
    with pytest.raises(KeyboardInterrupt):
        clone(metronome, out, policy, config, progress=False, on_epoch=interrupt)
    assert (out / "checkpoint.pt").exists() and not (out / "run.json").exists()

    with pytest.raises(OpforError, match="unfinished clone"):
        clone(metronome, out, policy, config, progress=False)
    with pytest.raises(OpforError, match="other settings"):
        clone(metronome, out, policy, replace(config, lr=1e-3), resume=True, progress=False)

    resumed = clone(metronome, out, policy, config, resume=True, progress=False)
    w1, w2 = _weights(whole), _weights(resumed)
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    assert [h["epoch"] for h in resumed.metrics["history"]] == [1, 2]
    assert resumed.metrics["test_accuracy"] == whole.metrics["test_accuracy"]
