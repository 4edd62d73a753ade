"""DAgger: a round labels exactly the steps the policy visited with the behavior's actions, as new
dataset shards marked with their round, and a round raises the clone's closed-loop agreement.

The arena is small and sparse (30 m, 12 enemies, 200-decision episodes) so the agent walks, turns
away and backs off: the one-observation ``mlp`` clone leaves the recorded states quickly there.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from refine_helpers import enemies_arena

from opfor.cli import main
from opfor.dagger import DaggerConfig
from opfor.data import dataset_info, load_dataset
from opfor.policies import load_run

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
ARENA = enemies_arena("sparse", 12)


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    """A 20k-step recording and a small mlp clone of it."""
    from opfor.clone import CloneConfig, clone
    from opfor.data import record_dataset
    from opfor.policies import PolicyConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("dagger")
    ds = record_dataset(FSM, root / "ds", arena=ARENA, steps=20_000, seed=0, progress=False)
    small = PolicyConfig(kind="mlp", hidden=64, layers=2, head_hidden=64)
    run = clone(ds, root / "clone", small, CloneConfig(epochs=3, batch_size=256), progress=False)
    return SimpleNamespace(root=root, dataset=Path(ds), clone=run.path, policy=small)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _argmax_round(run, behavior, episodes: int = 2, first_episode: int = 0, **settings):
    """A round of the policy's argmax play from seed 77 (beta 0) with these DaggerConfig settings."""
    from opfor.dagger import collect_round

    config = DaggerConfig(episodes=episodes, actions="argmax", **settings)
    return collect_round(run, behavior, ARENA, config, 77, 0.0, first_episode)


def test_a_round_holds_exactly_the_visited_steps_with_the_behaviors_labels(sparse, tmp_path):
    from opfor.arena import PerceptReader
    from opfor.dagger import add_round, recorded_behavior
    from opfor.evaluate import rollout
    from opfor.policies import PolicyAgent
    from opfor.retention.check import shadow_of

    path = _copy(sparse.dataset, tmp_path / "ds")
    before = load_dataset(path)
    behavior = recorded_behavior(before)
    run = load_run(sparse.clone)
    data = _argmax_round(run, behavior, 3, before.num_episodes)

    # The same policy on the same seeds, driven by the evaluation loop: the very same steps (a round
    # plays the policy's own choices, a second reload included, so the agent does too).
    visited, executed = [], []
    rollout(
        PolicyAgent(dataclasses.replace(run, void_repeated_reload=False), deterministic=True),
        ARENA,
        3,
        77,
        on_step=lambda env, obs, action, reward: (visited.append(obs.copy()), executed.append(action)),
    )
    np.testing.assert_array_equal(data.columns["obs"], np.array(visited))
    # Each step's label is the behavior's action there, its state following the trajectory.
    shadow, reader = shadow_of(behavior), PerceptReader(ARENA)
    labels, states = [], []
    for start, stop in ((e[1], e[2]) for e in data.episodes):
        shadow.reset()
        for obs in data.columns["obs"][start:stop]:
            labels.append(shadow.act(reader.read(obs)))
            states.append(shadow.label_index)
    np.testing.assert_array_equal(data.columns["actions"], labels)
    np.testing.assert_array_equal(data.columns["label"], states)
    assert data.agreement == pytest.approx(np.mean(np.array(executed) == np.array(labels)))
    assert data.agreement < 1.0  # the clone does leave the behavior's choices

    add_round(path, data, {"round": 1, "run": "r", "policy": "mlp", "beta": 0.0, "returns": {"mean": 0}}, 2)
    after = load_dataset(path)  # checksums verified
    assert after.sha256 != before.sha256
    assert after.num_steps == before.num_steps + len(visited)
    new = np.arange(before.num_episodes, after.num_episodes)
    assert len(new) == 3 and set(new) <= set(after.train_episodes.tolist())
    np.testing.assert_array_equal(after.test_episodes, before.test_episodes)
    rows = after.episode_rows(new)
    np.testing.assert_array_equal(after.take("obs", rows), data.columns["obs"])
    np.testing.assert_array_equal(after.take("actions", rows), labels)
    names = [s["name"] for s in after.meta["shards"][len(before.shards) :]]
    assert names == ["dagger-001-00000", "dagger-001-00001"]  # 3 episodes, 2 per shard
    (info,) = dataset_info(after)["dagger_rounds"]
    assert info["round"] == 1 and info["steps"] == len(visited) and info["episodes"] == 3


def test_a_round_raises_closed_loop_agreement(sparse, tmp_path, capsys):
    path = _copy(sparse.dataset, tmp_path / "ds")
    out = tmp_path / "run"
    args = ["clone", str(path), "--policy", "mlp", "--hidden", "64", "--head-hidden", "64", "--epochs", "3"]
    args += ["--out", str(out), "--no-progress", "--dagger", "1", "--dagger-episodes", "10"]
    args += ["--dagger-eval-episodes", "5"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "dagger fit 0: closed-loop agreement" in printed and "dagger fit 1:" in printed
    dagger = load_run(out).metrics["dagger"]
    fits = dagger["fits"]
    assert fits[1]["agreement"] > fits[0]["agreement"] + 0.1, fits
    # The run is the fit of the highest closed-loop agreement, copied whole.
    assert dagger["kept_fit"] == 1
    kept = Path(fits[1]["run"])
    assert (out / "policy.safetensors").read_bytes() == (kept / "policy.safetensors").read_bytes()
    assert main(["dataset", "info", str(path)]) == 0
    assert "DAgger round 1: " in capsys.readouterr().out
    # The run is finished; a resumed command refuses to overwrite it, and extending the recording
    # (which would drop the rounds) is refused.
    assert main([*args, "--resume"]) == 1
    assert "already holds a finished run" in capsys.readouterr().err
    assert main(["record", str(FSM), "--out", str(path), "--steps", "30000", "--resume"]) == 1
    assert "holds DAgger rounds" in capsys.readouterr().err


def test_dagger_options_are_checked(sparse, tmp_path, capsys):
    args = ["clone", str(sparse.dataset), "--out", str(tmp_path / "o"), "--dagger", "1"]
    assert main([*args, "--dagger-beta", "1.5"]) == 1
    assert "--dagger-beta must be at most 1.0, got 1.5" in capsys.readouterr().err
    assert main([*args, "--dagger-episodes", "0"]) == 1
    assert "--dagger-episodes must be at least 1, got 0" in capsys.readouterr().err


def test_an_earlier_fit_with_higher_agreement_is_the_run_and_refinement_can_read_it(
    sparse, tmp_path, monkeypatch
):
    import opfor.dagger as dagger
    from opfor.clone import CloneConfig
    from opfor.refinement import RefineConfig, with_overrides
    from opfor.refinement.plan import make_plan

    measured = dagger.closed_loop

    def falling(run, *args, **kwargs):
        check = measured(run, *args, **kwargs)
        fit = int(Path(run.path).name.split("-")[1])
        return {**check, "agreement": 0.9 - 0.1 * fit}  # each refit scores lower

    monkeypatch.setattr(dagger, "closed_loop", falling)
    path = _copy(sparse.dataset, tmp_path / "ds")
    out = tmp_path / "run"
    cfg = dagger.DaggerConfig(rounds=1, episodes=2, eval_episodes=1)
    run = dagger.dagger_clone(
        path, out, sparse.policy, CloneConfig(epochs=1), cfg, progress=False, log=lambda _: None
    )
    assert run.metrics["dagger"]["kept_fit"] == 0
    fit0 = out / "dagger" / "fit-0"
    assert (out / "policy.safetensors").read_bytes() == (fit0 / "policy.safetensors").read_bytes()
    record = json.loads((out / "run.json").read_text())["dataset"]
    assert record["sha256"] == load_dataset(path).sha256  # the aggregate, with the round
    assert record["trained_on_sha256"] == json.loads((fit0 / "run.json").read_text())["dataset"]["sha256"]
    assert record["trained_on_sha256"] != record["sha256"]
    # refinement's BC finds the aggregate the run names
    plan = make_plan(load_run(out), tmp_path / "r", with_overrides(RefineConfig(), {"bc.strength": 0.5}))
    assert plan.dataset.sha256 == record["sha256"]


def test_a_copied_fit_0_is_checked_on_one_thread(sparse, tmp_path, monkeypatch):
    """The checks and rounds of a fit 0 copied in run before any refit sets torch's threads."""
    import opfor.dagger as dagger

    seen = []

    def check(run, *args, **kwargs):
        seen.append(torch.get_num_threads())
        return {"agreement": 1.0, "rules": {}, "returns": {"mean": 0.0, "min": 0.0}}

    monkeypatch.setattr(dagger, "closed_loop", check)
    out = tmp_path / "run"
    shutil.copytree(sparse.clone, out / "dagger" / "fit-0")
    torch.set_num_threads(2)
    try:
        dagger.dagger_clone(
            sparse.dataset, out, sparse.policy, dagger=dagger.DaggerConfig(), resume=True, log=lambda _: None
        )
    finally:
        torch.set_num_threads(1)
    assert seen == [1]


def test_a_weighted_round_is_trained_on_weight_times_an_epoch(sparse, tmp_path):
    from opfor.clone import WindowSource, epoch_batches
    from opfor.dagger import add_round, collect_round, recorded_behavior, round_repeats

    path = _copy(sparse.dataset, tmp_path / "ds")
    before = load_dataset(path)
    data = collect_round(
        load_run(sparse.clone),
        recorded_behavior(before),
        ARENA,
        DaggerConfig(episodes=2),
        5,
        0.0,
        before.num_episodes,
    )
    add_round(path, data, {"round": 1, "run": "r", "policy": "mlp", "beta": 0.0, "returns": {}}, 50)
    ds = load_dataset(path)
    repeats = round_repeats(ds, 3)
    in_round = ds.train_episodes >= before.num_episodes
    assert in_round.sum() == 2 and (repeats[in_round] == 3).all() and (repeats[~in_round] == 1).all()
    # --dagger-recording-weight 0: the refit's epoch holds the round's episodes and nothing else.
    alone = round_repeats(ds, 3, 0)
    assert (alone[in_round] == 3).all() and (alone[~in_round] == 0).all()
    source = WindowSource(ds, 4, 0.99)
    rows = source.rows(np.repeat(ds.train_episodes, repeats))
    expected = np.bincount(rows, minlength=ds.num_steps)
    assert expected.max() == 3
    # Both ways of batching (windows; gpt2's runs of consecutive steps) label each copy once.
    for sequence in (False, True):
        batches = epoch_batches(source, rows, sequence, 256, np.random.default_rng(0), sequence_steps=16)
        seen = np.concatenate([b.rows[b.mask.numpy()] for b in batches])
        np.testing.assert_array_equal(np.bincount(seen, minlength=ds.num_steps), expected)


def _labelled_rounds(sparse, episodes: int, *labels: str):
    """The behavior, one argmax round per kind of labels (episodes of seed 77), the actions taken."""
    from opfor.dagger import recorded_behavior
    from opfor.evaluate import rollout
    from opfor.policies import PolicyAgent

    behavior, run = recorded_behavior(load_dataset(sparse.dataset)), load_run(sparse.clone)
    rounds = {kind: _argmax_round(run, behavior, episodes, labels=kind) for kind in labels}
    executed: list[int] = []
    agent = PolicyAgent(dataclasses.replace(run, void_repeated_reload=False), deterministic=True)
    rollout(agent, ARENA, episodes, 77, on_step=lambda e, o, a, r: executed.append(a))
    first, *others = rounds.values()
    for other in others:  # the labels do not steer the policy
        np.testing.assert_array_equal(first.columns["obs"], other.columns["obs"])
    return behavior, rounds, np.array(executed)


def _tool(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


def test_owed_labels_ask_for_the_reload_again_after_the_policy_left_advance(sparse):
    from opfor.arena.killbox import RELOAD

    behavior, rounds, executed = _labelled_rounds(sparse, 3, "shadow", "owed")
    shadow, owed = rounds["shadow"].columns, rounds["owed"].columns
    differ = np.flatnonzero(shadow["actions"] != owed["actions"])
    assert len(differ) > 0  # the clone skips reloads the machine makes on entering advance
    first = np.array([e[1] for e in rounds["owed"].episodes])
    states = behavior.states
    for t in differ:
        # Owed: the step before, in the same state (advance), the policy did neither reload nor
        # that state's forward; the plain shadow says forward.
        state = states[owed["label"][t]]
        assert t not in first and owed["label"][t] == owed["label"][t - 1]
        assert owed["actions"][t] == state.on_enter == RELOAD and shadow["actions"][t] == state.action
        assert executed[t - 1] not in (state.on_enter, state.action)


def test_focus_weights_exactly_the_owed_steps_of_the_rounds(sparse, tmp_path, capsys):
    from opfor.clone import WindowSource, epoch_batches
    from opfor.dagger import add_round, owed_rows

    behavior, rounds, _ = _labelled_rounds(sparse, 3, "shadow", "owed")
    path = _copy(sparse.dataset, tmp_path / "ds")
    before = load_dataset(path)
    assert len(owed_rows(before, behavior)) == 0  # the recording owes nothing
    add_round(path, rounds["owed"], {"round": 1, "run": "r", "policy": "mlp", "beta": 0.0, "returns": {}}, 50)
    ds = load_dataset(path)
    rows = owed_rows(ds, behavior)
    # The owed steps are where owed labels part from the plain shadow's (a reload asked for again).
    differ = np.flatnonzero(rounds["shadow"].columns["actions"] != rounds["owed"].columns["actions"])
    assert len(differ) > 0
    np.testing.assert_array_equal(rows, before.num_steps + differ)
    # Focus k trains each owed step k times an epoch, every other step once.
    source = WindowSource(ds, 4, 0.99)
    train = source.rows(ds.train_episodes)
    batches = epoch_batches(source, np.r_[train, np.repeat(rows, 2)], False, 256, np.random.default_rng(0))
    seen = np.bincount(np.concatenate([b.rows[b.mask.numpy()] for b in batches]), minlength=ds.num_steps)
    expected = np.bincount(train, minlength=ds.num_steps)
    expected[rows] += 2
    np.testing.assert_array_equal(seen, expected)
    args = ["clone", str(path), "--out", str(tmp_path / "o"), "--dagger", "1", "--dagger-focus", "3"]
    assert main(args) == 1
    assert "shadow labels owe nothing" in capsys.readouterr().err


def test_loop_weight_repeats_exactly_the_round_steps_that_revisit_an_observation(sparse, tmp_path):
    from opfor.dagger import (
        DaggerConfig,
        add_round,
        collect_round,
        recorded_behavior,
        refit_extra_rows,
        revisit_rows,
    )

    path = _copy(sparse.dataset, tmp_path / "ds")
    before = load_dataset(path)
    behavior = recorded_behavior(before)
    data = collect_round(
        load_run(sparse.clone),
        behavior,
        ARENA,
        DaggerConfig(episodes=4, actions="argmax"),
        5,
        0.0,
        before.num_episodes,
    )
    add_round(path, data, {"round": 1, "run": "r", "policy": "mlp", "beta": 0.0, "returns": {}}, 50)
    ds = load_dataset(path)
    assert len(revisit_rows(before)) == 0  # the recording's steps are never weighted
    # The slow way: per episode, the observations seen so far.
    expected = []
    for _, start, stop, *_ in data.episodes:
        seen = set()
        for t in range(start, stop):
            key = data.columns["obs"][t].tobytes()
            if key in seen:
                expected.append(before.num_steps + t)
            seen.add(key)
    rows = revisit_rows(ds)
    assert len(expected) > 0  # the clone does come back to where it was
    np.testing.assert_array_equal(rows, expected)
    extra = refit_extra_rows(ds, behavior, DaggerConfig(loop_weight=3))
    np.testing.assert_array_equal(np.bincount(extra, minlength=ds.num_steps)[rows], 2)
    assert len(extra) == 2 * len(rows)
    assert len(refit_extra_rows(ds, behavior, DaggerConfig())) == 0


def test_agreement_losses_count_every_lost_decision_once(sparse):
    import dataclasses

    from opfor.retention import evaluate_retention
    from opfor.retention.check import load_source

    tool = _tool("agreement_losses")
    source = load_source(sparse.clone)
    observing = tool._Observing(source.agent)
    result = evaluate_retention(dataclasses.replace(source, agent=observing), FSM, ARENA, 3, 5)
    obs = np.array(observing.observations)
    c = tool.loss_counts(result.trace, obs, stuck=5)
    same = result.trace.actions == result.trace.shadow
    assert c["agreement"] == pytest.approx(result.agreement.overall)
    assert c["lost"] == int((~same).sum()) == sum(n for _, n in c["lost_by_state"].values())
    assert c["lost"] == sum(c["lost_by_pair"].values())
    assert [e["agreement"] for e in c["episodes"]] == pytest.approx(result.agreement.per_episode)
    revisits = 0
    for lo, hi in zip(result.trace.starts[:-1], result.trace.starts[1:], strict=True):
        seen = set()
        for t in range(lo, hi):
            revisits += obs[t].tobytes() in seen
            seen.add(obs[t].tobytes())
    assert c["revisits"] == revisits
    assert c["lost_at_revisits"] <= min(revisits, c["lost"])
    actions, names = result.trace.actions, result.trace.action_names
    forward, reload = names.index("forward"), names.index("reload")
    starts = kept = unchanged = 0
    for lo, hi in zip(result.trace.starts[:-1], result.trace.starts[1:], strict=True):
        for t in range(lo + 1, hi):
            if actions[t] == forward != actions[t - 1]:
                starts += 1
                after_reload = actions[t - 1] == reload
                unchanged += obs[t - 1 if after_reload else t][-1] == 0
                kept += after_reload
    assert (c["starts"], c["starts_unchanged"]) == (starts, unchanged) and starts > 0
    assert c["kept_unchanged"] + c["kept_changed"] == kept


def test_memoryless_aliases_are_exactly_the_repeated_observations_with_other_actions(sparse):
    m = _tool("memoryless_aliases").alias_counts(str(sparse.dataset))
    ds = load_dataset(sparse.dataset)
    forward, reload = ds.action_names.index("forward"), ds.action_names.index("reload")
    # The same counts the slow way: per episode, a table from the observation's bytes to actions.
    best = starts = reload_aliases = 0
    for k in range(ds.num_episodes):
        episode = ds.episode(k)
        obs, act = episode["obs"], episode["actions"]
        table: dict[bytes, list[int]] = {}
        for o, a in zip(obs, act, strict=True):
            table.setdefault(o.tobytes(), []).append(int(a))
        best += sum(max(np.bincount(v)) for v in table.values())
        for t in range(1, len(act)):
            if act[t] == forward and act[t - 1] != forward:
                starts += 1
                reload_aliases += act[t - 1] == reload and obs[t].tobytes() == obs[t - 1].tobytes()
    assert m["steps"] == ds.num_steps and m["starts"] == starts and m["reload_aliases"] == reload_aliases
    assert m["accuracy_bound"] == pytest.approx(best / ds.num_steps)
    # The machine's turn-away exits reload with nothing fired: the recording holds such aliases,
    # and a policy fitted to it keeps the habit at no more than half of them.
    assert reload_aliases > 0 and m["accuracy_bound"] < 1.0
    assert m["fitted_rule_bound"] == pytest.approx(1 - reload_aliases / starts / 2)


def test_resync_labels_part_from_owed_ones_only_after_the_policy_was_late(sparse):
    behavior, rounds, executed = _labelled_rounds(sparse, 4, "owed", "resync")
    owed, resync = rounds["owed"].columns, rounds["resync"].columns
    action_of = np.array([s.action for s in behavior.states])
    parted = 0
    for _, lo, hi, _, _ in rounds["resync"].episodes:
        state, label = resync["label"][lo:hi], resync["actions"][lo:hi]
        # Late: the machine moved to a new state while the policy kept the old state's action.
        late = [
            u
            for u in range(1, hi - lo)
            if state[u] != state[u - 1] and label[u] != executed[lo + u] == action_of[state[u - 1]]
        ]
        differ = np.flatnonzero(owed["actions"][lo:hi] != label)
        if len(differ):
            parted += 1
            assert late and late[0] < differ[0]
    assert parted > 0


def test_forward_mass_scores_the_windows_the_policy_acted_on(sparse):
    tool = _tool("forward_mass")
    states = tool.collect(str(sparse.clone), str(FSM), 6, 5, sampled=True)
    metrics, top = tool.score(str(sparse.clone), states, 6)
    # Each step's action was sampled from the probabilities the tool scores, so the breaks the
    # policy made are a sum of Bernoulli draws whose mean is the expected count.
    taken, first = states["taken"], states["first"]
    t = np.arange(len(taken))
    prev = np.where(t > first, np.r_[-1, taken[:-1]], -1)
    risky = (prev >= 0) & (prev != 1) & (prev != 6)
    breaks = int((risky & (taken == 1)).sum())
    expected = metrics["expected_breaks"] * 6
    assert expected > 0 and top
    assert abs(breaks - expected) <= 4 * np.sqrt(expected) + 1


def test_a_round_marks_exactly_the_actions_that_would_break_a_rule(sparse):
    from opfor.arena import PerceptReader

    _, rounds, executed = _labelled_rounds(sparse, 3, "owed")
    cols = rounds["owed"].columns
    np.testing.assert_array_equal(cols["taken"], executed)
    names = load_dataset(sparse.dataset).action_names
    forward, reload, fire = (names.index(a) for a in ("forward", "reload", "fire"))
    reader = PerceptReader(ARENA)
    enemy_ahead = np.array([reader.read(o)[reader.names.index("enemy_ahead")] for o in cols["obs"]]) > 0
    first = np.zeros(len(executed), bool)
    first[[e[1] for e in rounds["owed"].episodes]] = True
    prev = np.r_[-1, executed[:-1]]
    # reload-on-forward: forward breaks it after anything but forward or reload;
    # fire-only-at-enemies: fire breaks it with no enemy ahead; nothing else breaks a rule.
    expected = np.zeros_like(cols["breaking"])
    expected[:, forward] = ~first & (prev != forward) & (prev != reload)
    expected[:, fire] = ~enemy_ahead
    later = ~first
    np.testing.assert_array_equal(cols["breaking"][later], expected[later])
    assert expected[later, forward].any() and expected[:, fire].any()


def test_the_rule_loss_moves_probability_off_the_actions_that_break_a_rule(sparse, tmp_path):
    import dataclasses

    from opfor.clone import CloneConfig, WindowSource, clone
    from opfor.dagger import add_round, collect_round, recorded_behavior, rule_breaking

    path = _copy(sparse.dataset, tmp_path / "ds")
    before = load_dataset(path)
    run = load_run(sparse.clone)
    data = collect_round(
        run,
        recorded_behavior(before),
        ARENA,
        DaggerConfig(episodes=4, actions="sampled", labels="owed"),
        5,
        0.0,
        before.num_episodes,
    )
    add_round(path, data, {"round": 1, "run": "r", "policy": "mlp", "beta": 0.0, "returns": {}}, 50)
    ds = load_dataset(path)
    breaking = rule_breaking(ds)
    rows = np.arange(before.num_steps, ds.num_steps)
    assert not breaking[: before.num_steps].any() and breaking[rows].any()
    cfg = CloneConfig(epochs=2, batch_size=256, lr=1e-3)
    source = WindowSource(ds, run.frames, 0.99)
    mass = {}
    for weight in (0.0, 20.0):
        fit = clone(
            ds,
            tmp_path / f"fit-{weight}",
            sparse.policy,
            dataclasses.replace(cfg),
            init=run.policy,
            rule_mass=(breaking, weight) if weight else None,
            progress=False,
        )
        with torch.inference_mode():
            logits, _ = fit.policy.logits_and_values(torch.from_numpy(source.windows(rows)))
        p = torch.softmax(logits.double(), -1).numpy()
        mass[weight] = float((p * breaking[rows]).sum())
    # The one-observation clone cannot tell a start after a turn from one after a reload (the
    # aliases of tools/memoryless_aliases.py), so part of the mass stays; without the loss the same
    # seeded refit keeps all of it.
    assert mass[20.0] < 0.85 * mass[0.0], mass


def test_the_rule_loss_is_the_weighted_log_mass_off_the_breaking_actions(sparse):
    """batch_loss's rule term against a hand computation on a tiny batch."""
    import torch.nn.functional as F

    from opfor.clone import Batch, batch_loss

    policy = load_run(sparse.clone).policy
    torch.manual_seed(0)
    windows = torch.randn(5, 1, policy.observation_space.shape[-1])
    actions, returns = torch.tensor([[0], [1], [2], [3], [1]]), torch.randn(5, 1)
    mask = torch.tensor([[True], [True], [True], [True], [False]])
    n = policy.action_space.n
    breaking = np.zeros((9, n), bool)
    breaking[3, 1] = True  # row 3: one action breaks a rule
    breaking[4, [0, 2]] = True  # row 4: two do
    breaking[5] = True  # row 5: every action breaks one, so no choice is asked for
    breaking[7, 1] = True  # row 7: risky, but its position is masked out
    rows = np.array([[2], [3], [4], [5], [7]])
    batch = Batch(windows, actions, returns, mask, rows)
    with torch.no_grad():
        plain, ce, vf, _ = batch_loss(policy, batch, 0.5)
        with_rules, *_ = batch_loss(policy, batch, 0.5, (breaking, 3.0))
        logits, values = policy.sequence_outputs(windows, value_through_base=False, last=1)
    p = torch.softmax(logits[:, 0].double(), -1).numpy()
    kept = [np.log(p[1][~breaking[3]].sum()), np.log(p[2][~breaking[4]].sum())]
    assert float(ce) == pytest.approx(float(F.cross_entropy(logits[:4, 0], actions[:4, 0])), rel=1e-5)
    assert float(vf) == pytest.approx(float(F.mse_loss(values[:4, 0], returns[:4, 0])), rel=1e-5)
    assert float(plain) == pytest.approx(float(ce) + 0.5 * float(vf), rel=1e-5)
    # Summed over the two risky labelled rows, divided by the batch's 4 labelled steps.
    assert float(with_rules - plain) == pytest.approx(-3.0 * sum(kept) / 4, rel=1e-4)
    assert float(with_rules - plain) > 0


def test_keep_rules_ships_the_fit_whose_sampled_play_keeps_the_rules_best(sparse, tmp_path, monkeypatch):
    import opfor.dagger as dagger
    from opfor.clone import CloneConfig

    def fit(agreement, *rates):
        return {"agreement": agreement, "sampled": {"rules": dict(zip("abc", rates, strict=False))}}

    # A rule that never triggered (None) does not rank; ties on the lowest rate go to agreement.
    fits = [fit(0.99, 0.97, None), fit(0.98, 0.99, 1.0), fit(0.995, 0.99, 0.98), fit(0.97, 0.99, 1.0)]
    assert [dagger.kept_fit(fits, k) for k in ("best", "last", "rules")] == [2, 3, 1]
    measured = dagger.closed_loop

    def refit_breaks_more(run, *args, **kwargs):
        check = measured(run, *args, **kwargs)
        # The clone's sampled play keeps every rule 90% of the time, the refit's half of the time.
        rate = 0.9 if Path(run.path).name == "fit-0" else 0.5
        check["sampled"]["rules"] = {name: rate for name in check["sampled"]["rules"]}
        return check

    monkeypatch.setattr(dagger, "closed_loop", refit_breaks_more)
    lines: list[str] = []
    cfg = dagger.DaggerConfig(rounds=1, episodes=2, eval_episodes=2, keep="rules")
    run = dagger.dagger_clone(
        _copy(sparse.dataset, tmp_path / "ds"),
        tmp_path / "run",
        sparse.policy,
        CloneConfig(epochs=1),
        cfg,
        progress=False,
        log=lines.append,
    )
    checks = run.metrics["dagger"]["fits"]
    assert all(0 <= c["sampled"]["agreement"] <= 1 for c in checks) and "| sampled: closed-loop" in lines[0]
    assert run.metrics["dagger"]["kept_fit"] == 0
    kept = (tmp_path / "run" / "dagger" / "fit-0" / "policy.safetensors").read_bytes()
    assert (tmp_path / "run" / "policy.safetensors").read_bytes() == kept
    assert lines[-1] == "dagger: kept fit 0, the highest lowest sampled retention rate (90.0%)"


class _Cycler:
    """A scripted policy of one observation: step back while blocked, else forward.

    At a wall it cycles (forward into the block, back out of it) for ever, as the argmax ``mlp``
    clone does at the 3 m line.
    """

    def __init__(self, arena):
        from gymnasium import spaces

        from opfor.arena import VOCABULARY, PerceptReader

        self.action_space = spaces.Discrete(len(VOCABULARY.actions))
        self.read = PerceptReader(arena).read
        self.blocked = list(VOCABULARY.percepts).index("blocked_ahead")

    def act(self, obs: np.ndarray) -> int:
        from opfor.arena.killbox import BACKWARD, FORWARD

        return BACKWARD if self.read(obs)[self.blocked] else FORWARD

    def logits_and_values(self, windows: torch.Tensor):
        logits = torch.full((len(windows), self.action_space.n), -10.0)
        for i, obs in enumerate(windows[:, -1].numpy()):
            logits[i, self.act(obs)] = 10.0
        return logits, torch.zeros(len(windows))


def test_the_cost_to_go_label_turns_where_the_machines_back_off_starts_a_cycle():
    from dataclasses import replace

    from opfor.arena import VOCABULARY, ArenaConfig, KillBoxEnv
    from opfor.arena.killbox import BACKWARD, TURN_LEFT, TURN_RIGHT
    from opfor.behavior import load_behavior
    from opfor.dagger import CostToGo, cheapest

    base = ArenaConfig()
    # 90 degrees a decision: one turn faces along the wall, so a turn leaves the cycle at once.
    arena = replace(base, agent=replace(base.agent, turn_rate=900.0))
    cycler = _Cycler(arena)
    shadow = load_behavior(FSM, VOCABULARY)
    labeller = CostToGo(SimpleNamespace(policy=cycler, void_repeated_reload=False), shadow, arena, horizon=12)
    env = KillBoxEnv(config=arena)
    obs, _ = env.reset(
        options={"soldiers": [(50.0, 10.0, "enemy")], "agent_position": (50.0, 95.0), "agent_heading": 90.0}
    )
    seen, steps = set(), []
    for _ in range(30):
        snap, memory = env.snapshot(), shadow.memory()
        machine = shadow.act(cycler.read(obs))
        own = cycler.act(obs)
        steps.append((obs.tobytes() in seen, machine, own, labeller.costs(snap, memory, obs)))
        seen.add(obs.tobytes())
        obs, *_ = env.step(own)
    assert sum(again for again, *_ in steps) > 15  # the scripted policy cycles
    # Where the machine starts its back-off (the cycle's first blocked step), its label is the
    # step back; stepping back there costs the cycle, a turn only the back-off it skips.
    first_back = next(i for i, (_, machine, own, _) in enumerate(steps) if machine == BACKWARD == own)
    _, machine, own, costs = steps[first_back]
    assert cheapest(costs, machine, own) in (TURN_LEFT, TURN_RIGHT)
    assert costs[BACKWARD] >= min(costs[TURN_LEFT], costs[TURN_RIGHT]) + 3, costs
    # In the cycle, with the machine turning away, the turn is the label and the cheapest action.
    again, machine, own, costs = steps[-1]
    assert again and machine == TURN_RIGHT != own and cheapest(costs, machine, own) == TURN_RIGHT


def test_cost_to_go_labels_of_horizon_1_are_the_behaviors_and_only_repeats_are_branched(sparse):
    from opfor.dagger import branch_steps, recorded_behavior

    behavior, run = recorded_behavior(load_dataset(sparse.dataset)), load_run(sparse.clone)
    plain = _argmax_round(run, behavior)
    one = _argmax_round(run, behavior, labels="cost-to-go", horizon=1)
    # One decision a branch: the cost is the immediate disagreement, the machine's action costs 0.
    np.testing.assert_array_equal(one.columns["obs"], plain.columns["obs"])
    np.testing.assert_array_equal(one.columns["actions"], plain.columns["actions"])
    deep = _argmax_round(run, behavior, labels="cost-to-go", horizon=8)
    branched = np.concatenate(
        [
            start + branch_steps(deep.columns["obs"][start:stop], "repeats")
            for _, start, stop, *_ in deep.episodes
        ]
    )
    assert one.branching["branched"] == deep.branching["branched"] == len(branched) > 0
    others = np.setdiff1d(np.arange(len(plain.columns["actions"])), branched)
    np.testing.assert_array_equal(deep.columns["actions"][others], plain.columns["actions"][others])
    relabelled = np.flatnonzero(deep.columns["actions"] != plain.columns["actions"])
    assert len(relabelled) == deep.branching["relabelled"] and np.isin(relabelled, branched).all()


def test_cost_to_go_needs_a_policy_of_one_observation(sparse, tmp_path, capsys):
    args = ["clone", str(sparse.dataset), "--out", str(tmp_path / "o"), "--dagger", "1"]
    assert main([*args, "--policy", "mlp-fs", "--dagger-labels", "cost-to-go"]) == 1
    assert "--dagger-labels cost-to-go branches a policy of one observation" in capsys.readouterr().err
    assert main([*args, "--policy", "mlp", "--dagger-labels", "cost-to-go", "--dagger-branch", "some"]) == 1
    assert "--dagger-branch must be one of repeats, disagreements, all, got 'some'" in capsys.readouterr().err
    assert (
        main([*args, "--policy", "mlp", "--dagger-labels", "cost-to-go", "--dagger-cost-rules", "fire-only"])
        == 1
    )
    err = capsys.readouterr().err
    assert "has no per-decision rule 'fire-only'" in err and "fire-only-at-enemies" in err
    assert main([*args, "--policy", "mlp", "--dagger-rule-cost-ahead", "2"]) == 1
    assert "--dagger-rule-cost-ahead prices the branches of cost-to-go labels" in capsys.readouterr().err


def test_a_rule_cost_keeps_the_labels_off_the_actions_that_break_a_rule(sparse, monkeypatch):
    from opfor.arena.killbox import FIRE
    from opfor.dagger import CostToGo, branch_steps, recorded_behavior

    # Branches where firing is cheapest by one disagreement: fire-only-at-enemies breaks wherever
    # no enemy is ahead, and a rule cost above that one decides.
    def fire_is_cheapest(self, snapshot, memory, obs, skip=None, decided=None):
        costs = np.ones(int(self.policy.action_space.n))
        costs[FIRE] = 0.0
        return costs

    monkeypatch.setattr(CostToGo, "costs", fire_is_cheapest)
    behavior, run = recorded_behavior(load_dataset(sparse.dataset)), load_run(sparse.clone)
    free, ruled = (_argmax_round(run, behavior, labels="cost-to-go", rule_cost=cost) for cost in (0.0, 1.5))
    cols = ruled.columns
    branched = np.concatenate(
        [start + branch_steps(cols["obs"][start:stop], "repeats") for _, start, stop, *_ in ruled.episodes]
    )
    np.testing.assert_array_equal(free.columns["actions"][branched], FIRE)
    breaks = cols["breaking"][branched]
    assert breaks[:, FIRE].sum() > 50
    assert (cols["actions"][branched] == np.where(breaks[:, FIRE], cols["actions"][branched], FIRE)).all()
    assert not breaks[np.arange(len(branched)), cols["actions"][branched]].any()
    # Charged for another rule only, the labels fire again wherever firing is cheapest.
    other = _argmax_round(run, behavior, labels="cost-to-go", rule_cost=1.5, cost_rules="reload-on-forward")
    np.testing.assert_array_equal(other.columns["actions"][branched], FIRE)


def test_branch_steps_are_the_repeats_then_the_disagreements_or_all():
    from opfor.dagger import branch_steps

    obs = np.array([[0, 1], [1, 0], [0, 1], [2, 2], [1, 1]], np.float32)
    disagree = np.array([False, False, False, True, False])
    np.testing.assert_array_equal(branch_steps(obs, "repeats"), [0, 2])
    np.testing.assert_array_equal(branch_steps(obs, "disagreements", disagree), [0, 2, 3])
    np.testing.assert_array_equal(branch_steps(obs, "all"), np.arange(5))


def _reloading(run):
    """``run`` with its policy's action head biased so that ``reload`` is every decision's argmax."""
    from opfor.arena.killbox import FORWARD, RELOAD

    policy = load_run(run.path).policy
    with torch.no_grad():
        policy.action_net.bias[RELOAD] += 100.0
        policy.action_net.bias[FORWARD] += 50.0
    return dataclasses.replace(run, policy=policy)


def test_as_shipped_rounds_and_branches_draw_a_repeated_reload_again(sparse):
    from opfor.arena import KillBoxEnv
    from opfor.arena.killbox import FORWARD, RELOAD
    from opfor.dagger import CostToGo, recorded_behavior
    from opfor.retention.check import shadow_of

    behavior = recorded_behavior(load_dataset(sparse.dataset))
    run = _reloading(load_run(sparse.clone))
    assert run.void_repeated_reload
    own, shipped = (_argmax_round(run, behavior, 1, as_shipped=flag) for flag in (False, True))
    # Its own choices reload for ever; as it ships, every second reload is drawn again: forward.
    assert (own.columns["taken"] == RELOAD).all()
    np.testing.assert_array_equal(shipped.columns["taken"][::2], RELOAD)
    np.testing.assert_array_equal(shipped.columns["taken"][1::2], FORWARD)

    labeller = CostToGo(run, behavior, ARENA, horizon=6)
    env, shadow = KillBoxEnv(config=ARENA), shadow_of(behavior)
    obs, _ = env.reset(seed=5)
    shadow.reset()
    taken = []
    step = labeller.envs[RELOAD].step
    labeller.envs[RELOAD].step = lambda action: (taken.append(action), step(action))[1]
    costs = labeller.costs(env.snapshot(), shadow.memory(), obs)
    assert np.isfinite(costs[RELOAD]) and taken == [RELOAD, FORWARD] * 3
    # Right after a reload, a second one is void: it is not tried.
    reloaded = [(RELOAD, RELOAD, 0, env.percept_reader.read(obs), 0, 0.0)]
    assert labeller.costs(env.snapshot(), shadow.memory(), obs, decided=reloaded)[RELOAD] == np.inf
    taken.clear()
    labeller.skip_repeated_reload = False
    labeller.costs(env.snapshot(), shadow.memory(), obs)
    assert taken == [RELOAD] * 6  # a reload at a full magazine leaves the observation, tried again


def test_as_shipped_refits_score_the_step_after_an_executed_reload_without_it(sparse, tmp_path, monkeypatch):
    import opfor.clone
    from opfor.arena.killbox import RELOAD
    from opfor.dagger import add_round, recorded_behavior, reload_voided

    path = _copy(sparse.dataset, tmp_path / "ds")
    behavior = recorded_behavior(load_dataset(path))
    run = _reloading(load_run(sparse.clone))
    data = _argmax_round(run, behavior, 1, 100, as_shipped=True)
    add_round(path, data, {"round": 1}, 1)
    ds = load_dataset(path)
    rows, _ = reload_voided(ds, run)
    recorded = np.concatenate([np.asarray(s.actions) for s in ds.shards[:-1]])
    steps = np.concatenate([np.asarray(s.step) for s in ds.shards[:-1]])
    expected = np.r_[False, (recorded[:-1] == RELOAD) & (steps[1:] > 0)]
    np.testing.assert_array_equal(rows[: len(recorded)], expected)
    # In the round the executed action, not the label, decides: every step after the policy's reload.
    taken = data.columns["taken"]
    np.testing.assert_array_equal(rows[len(recorded) :], np.r_[False, taken[:-1] == RELOAD])

    seen = {}
    real = opfor.clone.clone

    def refit(*args, **kwargs):
        seen[Path(args[1]).name] = kwargs.get("void")
        return real(*args, **kwargs)

    monkeypatch.setattr(opfor.clone, "clone", refit)
    out = tmp_path / "run"
    args = ["clone", str(_copy(sparse.dataset, tmp_path / "ds2")), "--policy", "mlp", "--out", str(out)]
    args += ["--hidden", "64", "--head-hidden", "64", "--epochs", "1", "--dagger", "1"]
    args += ["--dagger-episodes", "2", "--dagger-epochs", "1", "--dagger-eval-episodes", "1"]
    args += ["--dagger-as-shipped", "--no-progress"]
    assert main(args) == 0
    assert seen["fit-0"] is None
    voided, index = seen["fit-1"]
    assert index == RELOAD and voided.any()
    assert json.loads((out / "metrics.json").read_text())["dagger"]["config"]["as_shipped"] is True


def test_charged_branches_pay_for_the_breaks_the_tried_action_leads_into(sparse):
    from opfor.arena import KillBoxEnv
    from opfor.arena.killbox import FORWARD, NOOP, RELOAD, TURN_LEFT
    from opfor.dagger import CostToGo, decision_rules, recorded_behavior
    from opfor.refinement.online import DecisionChecker
    from opfor.retention.check import shadow_of

    behavior = recorded_behavior(load_dataset(sparse.dataset))
    run = load_run(sparse.clone)
    policy = run.policy
    with torch.no_grad():
        policy.action_net.bias[FORWARD] += 100.0  # after the tried action: forward, every decision
    run = dataclasses.replace(run, policy=policy)
    rules = [r for r in decision_rules(behavior) if r.name == "reload-on-forward"]
    env, shadow = KillBoxEnv(config=ARENA), shadow_of(behavior)
    obs, _ = env.reset(seed=5)
    shadow.reset()
    percepts = env.percept_reader.read(obs)
    turned = [(TURN_LEFT, TURN_LEFT, 0, percepts, 0, 0.0)]  # the decision before was a turn
    plain = CostToGo(run, behavior, ARENA, 6).costs(env.snapshot(), shadow.memory(), obs, decided=turned)
    charged = CostToGo(run, behavior, ARENA, 6, DecisionChecker(rules, behavior), 11.0).costs(
        env.snapshot(), shadow.memory(), obs, decided=turned
    )
    extra = charged - plain
    # Forward next, after anything but a reload, starts moving without the reload: one break, 11.
    # Forward's own break is the caller's; a wait leaves the observation, so the branch waits on.
    finite = np.isfinite(plain)
    free = np.isin(np.arange(len(extra)), [NOOP, FORWARD, RELOAD])
    np.testing.assert_array_equal(extra[finite], np.where(free, 0, 11)[finite])


def test_continuation_breaks_read_the_decisions_before_the_branch():
    from opfor.arena import VOCABULARY
    from opfor.arena.killbox import FORWARD, RELOAD, TURN_LEFT
    from opfor.behavior import load_behavior
    from opfor.dagger import decision_rules
    from opfor.refinement.online import DecisionChecker

    behavior = load_behavior(FSM, VOCABULARY)
    checker = DecisionChecker(decision_rules(behavior), behavior)
    names = [r.name for r in checker.rules]
    percepts = [0.0] * len(VOCABULARY.percepts)
    row = lambda action: (action, action, 0, percepts, 0, 0.0)  # noqa: E731
    checker.record(*row(TURN_LEFT))
    moving, reloading, going = checker.continuation_breaks(
        [[row(FORWARD), row(FORWARD)], [row(RELOAD), row(FORWARD)], [row(TURN_LEFT), row(FORWARD)]]
    )
    rule = names.index("reload-on-forward")
    assert moving[:, rule].tolist() == [True, False]
    assert reloading[:, rule].tolist() == [False, False]
    assert going[:, rule].tolist() == [False, True]


def test_a_void_row_is_scored_on_the_other_actions_only(sparse):
    """batch_loss's ``void``: at a row right after a reload the cross-entropy leaves the reload out."""
    import torch.nn.functional as F

    from opfor.arena.killbox import FORWARD, RELOAD
    from opfor.clone import Batch, batch_loss

    policy = load_run(sparse.clone).policy
    torch.manual_seed(0)
    windows = torch.randn(3, 1, policy.observation_space.shape[-1])
    actions, returns = torch.tensor([[FORWARD], [FORWARD], [RELOAD]]), torch.zeros(3, 1)
    batch = Batch(windows, actions, returns, torch.ones(3, 1, dtype=torch.bool), np.array([[0], [1], [2]]))
    voided = np.array([False, True, True])  # rows 1 and 2 follow a reload
    with torch.no_grad():
        _, ce, _, _ = batch_loss(policy, batch, 0.5, void=(voided, RELOAD))
        logits, _ = policy.sequence_outputs(windows, value_through_base=False, last=1)
    logits = logits[:, 0]
    others = torch.cat([logits[1, :RELOAD], logits[1, RELOAD + 1 :]])
    expected = [
        F.cross_entropy(logits[0], actions[0, 0]),
        F.cross_entropy(others, torch.tensor(FORWARD)),  # FORWARD < RELOAD keeps its index
        F.cross_entropy(logits[2], actions[2, 0]),  # a reload label stays scored on every action
    ]
    assert float(ce) == pytest.approx(float(sum(expected) / 3), rel=1e-5)
