"""Datasets: round trip against a direct rollout, worker-count determinism, trimming and extending,
checksums that catch damage, the whole-episode split, coverage, and the Minari export read back."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from opfor.arena import VOCABULARY, ArenaConfig, KillBoxEnv, episode_seed
from opfor.behavior import load_behavior
from opfor.data import (
    STEP_COLUMNS,
    dataset_info,
    export_minari,
    load_dataset,
    record_dataset,
    reloads_after_reload,
    split_dataset,
)
from opfor.errors import OpforError

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
STEPS = 6000
SHARD_EPISODES = 4


def tiny_arena() -> ArenaConfig:
    """Six soldiers in 40 m and 150-step episodes: some episodes end early (every enemy dead)."""
    base = ArenaConfig()
    return replace(base, size=40.0, soldiers=replace(base.soldiers, count=6), episode_steps=150)


def record(out: Path, **kw) -> Path:
    args = dict(arena=tiny_arena(), steps=STEPS, seed=3, shard_episodes=SHARD_EPISODES, progress=False)
    return record_dataset(FSM, out, **{**args, **kw})


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """A dataset recorded in-process (one worker)."""
    return record(tmp_path_factory.mktemp("ref") / "ds")


def direct_rollout(arena: ArenaConfig, seed: int, episodes: int) -> dict[str, list]:
    """The same episodes rolled out by hand, without the recorder."""
    env = KillBoxEnv(config=arena)
    fsm = load_behavior(FSM, VOCABULARY)
    cols: dict[str, list] = {k: [] for k in ("obs", "actions", "rewards", "label", "episode", "step")}
    finals, ends = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, k))
        fsm.reset()
        t = 0
        while True:
            a = fsm.act(env.percept_reader.read(obs))
            for name, v in zip(cols, (obs, a, None, fsm.label_index, k, t), strict=True):
                if v is not None:
                    cols[name].append(v)
            obs, r, term, trunc, _ = env.step(a)
            cols["rewards"].append(r)
            t += 1
            if term or trunc:
                break
        finals.append(obs)
        ends.append((term, trunc))
    return {**cols, "final_obs": finals, "ends": ends}


def test_round_trip_matches_a_direct_rollout(reference):
    ds = load_dataset(reference)
    lengths = ds.episode_lengths
    # The shortest run of whole episodes that reaches the requested size.
    assert ds.num_steps >= STEPS > ds.num_steps - lengths[-1]
    assert len(set(lengths.tolist())) > 1, "the tiny arena should end some episodes early"
    want = direct_rollout(tiny_arena(), 3, ds.num_episodes)
    for name in ("obs", "actions", "rewards", "label", "episode", "step"):
        np.testing.assert_array_equal(ds.column(name), np.asarray(want[name]).astype(ds.column(name).dtype))
    np.testing.assert_array_equal(
        np.concatenate([s.final_obs for s in ds.shards]), np.asarray(want["final_obs"])
    )
    term, trunc = ds.column("terminated"), ds.column("truncated")
    last = np.cumsum(lengths) - 1
    assert term.sum() + trunc.sum() == ds.num_episodes
    assert [(bool(term[i]), bool(trunc[i])) for i in last] == [tuple(map(bool, e)) for e in want["ends"]]
    np.testing.assert_allclose(
        ds.episode_returns, [sum(ds.episode(k)["rewards"].astype(float)) for k in range(ds.num_episodes)]
    )
    assert ds.meta["returns"]["mean"] == pytest.approx(ds.episode_returns.mean())

    # Metadata a later stage relies on.
    assert ds.arena == tiny_arena()
    assert ds.observation_space == KillBoxEnv(config=tiny_arena()).observation_space
    assert ds.action_space.n == 7 and ds.action_names[5] == "fire"
    assert ds.label_names == load_behavior(FSM, VOCABULARY).labels
    assert ds.meta["behavior"]["text"] == FSM.read_text()
    assert ds.meta["recording"]["seed"] == 3 and ds.meta["versions"]["opfor"]
    # Whole episodes, never split across shards; shard i holds episodes [4i, 4i + 4).
    for ref in ds.episodes:
        shard = ds.shards[ref.shard]
        assert ref.shard == ref.episode // SHARD_EPISODES
        assert set(shard.episode[ref.start : ref.stop].tolist()) == {ref.episode}
        assert shard.step[ref.start] == 0 and shard.step[ref.stop - 1] == ref.length - 1
    assert isinstance(ds.shards[0].obs, np.memmap)
    # Train/test: disjoint whole episodes covering the dataset, stored with it.
    assert len(ds.test_episodes) == round(0.1 * ds.num_episodes)
    assert np.union1d(ds.train_episodes, ds.test_episodes).tolist() == list(range(ds.num_episodes))
    assert not np.intersect1d(ds.train_episodes, ds.test_episodes).size


def test_take_gathers_rows_across_shards(reference):
    ds = load_dataset(reference)
    rows = ds.episode_rows(ds.test_episodes)
    assert len(rows) == ds.episode_lengths[ds.test_episodes].sum()
    for name in STEP_COLUMNS:
        full = ds.column(name)
        np.testing.assert_array_equal(ds.take(name, rows), full[rows])
        shuffled = np.random.default_rng(0).permutation(ds.num_steps)[:500]
        np.testing.assert_array_equal(ds.take(name, shuffled), full[shuffled])


def test_worker_count_does_not_change_the_data(reference, tmp_path):
    two = load_dataset(record(tmp_path / "two", workers=2))
    one = load_dataset(reference)
    assert two.sha256 == one.sha256
    for a, b in zip(one.shards, two.shards, strict=True):
        for name, col in a.columns().items():
            np.testing.assert_array_equal(col, getattr(b, name), err_msg=f"{a.name}/{name}")


def test_extending_with_resume_equals_recording_the_larger_size(reference, tmp_path):
    out = tmp_path / "grown"
    shutil.copytree(reference, out)
    record(out, steps=STEPS + 1000, resume=True)
    fresh = record(tmp_path / "fresh", steps=STEPS + 1000)
    assert load_dataset(out).sha256 == load_dataset(fresh).sha256
    with pytest.raises(OpforError, match="would shrink it"):
        record(out, steps=STEPS, resume=True)


def test_a_corrupt_shard_is_named(reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    obs = out / "shards" / "shard-00002" / "obs.npy"
    data = bytearray(obs.read_bytes())
    data[-5] ^= 0xFF
    obs.write_bytes(bytes(data))
    with pytest.raises(OpforError) as err:
        load_dataset(out)
    msg = str(err.value)
    assert "shard-00002/obs.npy" in msg and "corrupt" in msg and "--resume" in msg
    load_dataset(out, verify=False)  # sizes still match: only the checksum can tell

    actions = out / "shards" / "shard-00005" / "actions.npy"
    actions.write_bytes(actions.read_bytes()[:-16])
    with pytest.raises(OpforError, match=r"shard-00005/actions.npy: error: shard 'shard-00005' is truncated"):
        load_dataset(out, verify=False)

    # Resuming re-records exactly the damaged shards.
    record(out, resume=True)
    assert load_dataset(out).sha256 == load_dataset(reference).sha256


def test_refusals(reference, tmp_path):
    with pytest.raises(OpforError, match="--steps must be at least 1"):
        record(tmp_path / "a", steps=0)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(OpforError, match="must be a YAML mapping"):
        record_dataset(empty, tmp_path / "b", steps=10, progress=False)
    with pytest.raises(OpforError, match="already holds a dataset"):
        record(reference)
    with pytest.raises(OpforError, match="seed: recorded with --seed 3, this command gives --seed 4"):
        record(reference, seed=4, resume=True)
    with pytest.raises(OpforError, match=r"arena: .*differs in: episode_steps"):
        record(reference, episode_steps=100, resume=True)
    other = tmp_path / "other.yaml"
    other.write_text(FSM.read_text().replace("time_in_state >= 3", "time_in_state >= 4"))
    with pytest.raises(OpforError, match="behavior: the dataset was recorded from"):
        record_dataset(other, reference, arena=tiny_arena(), steps=STEPS, seed=3, resume=True, progress=False)
    with pytest.raises(OpforError, match="not an opfor dataset"):
        load_dataset(tmp_path)


def test_info_counts_and_coverage(reference):
    ds = load_dataset(reference)
    info = dataset_info(ds)
    assert info["steps"] == ds.num_steps == sum(info["actions"].values())
    assert sum(v["steps"] for v in info["labels"].values()) == ds.num_steps
    assert info["actions"]["fire"] == int((ds.column("actions") == 5).sum())
    label, episode = ds.column("label"), ds.column("episode")
    inner = episode[1:] == episode[:-1]
    changes = int((label[1:] != label[:-1])[inner].sum())
    cov = info["transitions"]
    assert sum(r["count"] for r in cov["seen"]) == changes and not cov["undeclared"]
    # killbox_fsm.yaml: 8 own edges plus from_any -> engage from each of the 5 other states.
    assert cov["declared"] == 13 and cov["seen_count"] + len(cov["never"]) == 13
    assert ("engage", "advance") in {(r["from"], r["to"]) for r in cov["seen"]}
    # killbox_fsm.yaml reloads once, on entering advance, never right after a reload.
    actions = ds.column("actions")
    again = (actions[1:] == 6) & (actions[:-1] == 6) & inner
    assert info["reloads_after_reload"] == reloads_after_reload(ds) == int(again.sum()) == 0
    assert info["actions"]["reload"] > 0
    assert all(r["count"] > 0 for r in cov["seen"]) and all(r["count"] == 0 for r in cov["never"])
    assert json.loads(json.dumps(info)) == info


def test_reloads_after_reload_counts_the_behaviors_own_episodes_only():
    """Two reloads in a row within an episode count; across an episode's start they do not, nor in a
    DAgger round's shards (the behavior's labels on a policy's trajectory)."""
    from types import SimpleNamespace

    names = ("noop", "forward", "backward", "turn_left", "turn_right", "fire", "reload")

    def shard(actions, steps):
        return SimpleNamespace(actions=np.array(actions), step=np.array(steps))

    ds = SimpleNamespace(
        action_names=names,
        shards=[shard([6, 6, 1, 6, 6, 6], [0, 1, 2, 3, 0, 1]), shard([6, 6, 6], [0, 1, 2])],
        meta={"shards": [{}, {"dagger_round": 1}]},
    )
    assert reloads_after_reload(ds) == 2  # steps 1 and 5 of the first shard; step 4 starts an episode


def test_split_is_stored_and_deterministic(reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference, out)
    before = load_dataset(out)
    split = split_dataset(out, 0.25, seed=7)
    after = load_dataset(out)
    assert after.sha256 == before.sha256  # the split is not the data
    assert after.test_episodes.tolist() == split["test_episodes"]
    assert len(after.test_episodes) == round(0.25 * after.num_episodes)
    assert split_dataset(out, 0.25, seed=7) == split
    assert split_dataset(out, 0.25, seed=8) != split
    with pytest.raises(OpforError, match=r"--test-fraction must be in \[0, 1\)"):
        split_dataset(out, 1.0)


def test_minari_export_reads_back(reference, tmp_path, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = load_dataset(reference)
    export_minari(ds, "opfor/tiny-fsm-v0")
    md = minari.load_dataset("opfor/tiny-fsm-v0")
    assert md.total_episodes == ds.num_episodes and md.total_steps == ds.num_steps
    assert md.observation_space == ds.observation_space and md.action_space == ds.action_space
    for ep in md.iterate_episodes():
        src = ds.episode(ep.id)
        np.testing.assert_array_equal(ep.observations[:-1], src["obs"])
        np.testing.assert_array_equal(ep.observations[-1], src["final_obs"])
        np.testing.assert_array_equal(ep.actions, src["actions"])
        np.testing.assert_array_equal(ep.rewards, src["rewards"])
        np.testing.assert_array_equal(ep.terminations, src["terminated"])
        np.testing.assert_array_equal(ep.truncations, src["truncated"])
        np.testing.assert_array_equal(ep.infos["label"][:-1], src["label"])
    with pytest.raises(OpforError, match="already exists"):
        export_minari(ds, "opfor/tiny-fsm-v0")
    with pytest.raises(OpforError, match="not a Minari dataset id"):
        export_minari(ds, "no version")


def test_a_behavior_tree_records_its_paths(tmp_path):
    bt = ROOT / "behaviors" / "killbox_bt.yaml"
    ds = load_dataset(
        record_dataset(bt, tmp_path / "bt", arena=tiny_arena(), steps=600, seed=3, progress=False)
    )
    tree = load_behavior(bt, VOCABULARY)
    assert ds.label_names == tree.labels and ds.meta["behavior"]["kind"] == tree.kind
    assert ds.column("label").max() < len(tree.labels)
    info = dataset_info(ds)
    assert info["transitions"] is None and sum(v["steps"] for v in info["labels"].values()) == ds.num_steps
