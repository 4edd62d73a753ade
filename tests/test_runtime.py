"""The many-NPC runtime: ring windows are the stacked windows, batched actions are PolicyAgent's,
onnxruntime's actions are torch's on 10,000 recorded states of every policy kind, and the
documented game loop runs as written."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from opfor.arena import ArenaConfig, KillBoxEnv, episode_seed
from opfor.clone import CloneConfig, WindowSource, clone
from opfor.data import load_dataset, record_dataset
from opfor.errors import OpforError
from opfor.export import export_onnx
from opfor.policies import KINDS, History, PolicyAgent, PolicyConfig
from opfor.runtime import HistoryRing, PolicyRuntime

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
TINY = {"hidden": 32, "head_hidden": 32, "embed": 32, "transformer_layers": 2, "heads": 2}
FRAMES = {"mlp": 1, "mlp-fs": 6, "gpt2": 6}
# Beside the three kinds (mlp-fs with its default frame encoder: each frame coded once, the codes
# kept per agent): mlp-fs on the raw window (--frame-features 0), the runtime's factored first layer.
VARIANTS = {kind: {"kind": kind} for kind in KINDS} | {"mlp-fs-raw": {"kind": "mlp-fs", "frame_features": 0}}
# One xdist worker builds the runs and their exports (the slow part) for every test here.
pytestmark = pytest.mark.xdist_group("runtime")


def small_arena() -> ArenaConfig:
    base = ArenaConfig()
    return replace(base, size=40.0, soldiers=replace(base.soldiers, count=20), episode_steps=200)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The reference machine in the small arena: 10,400 steps, 52 episodes (some end early)."""
    path = tmp_path_factory.mktemp("data") / "fsm"
    record_dataset(FSM, path, arena=small_arena(), steps=10_400, progress=False, test_fraction=0.25)
    return load_dataset(path)


@pytest.fixture(scope="module")
def exported(dataset, tmp_path_factory):
    """One briefly trained run per kind and its ONNX export."""
    out = tmp_path_factory.mktemp("runs")
    runs = {}
    for kind, config in VARIANTS.items():
        run = clone(
            dataset,
            out / kind,
            PolicyConfig(frames=FRAMES[config["kind"]], **config, **TINY),
            CloneConfig(epochs=1, batch_size=256, eval_steps=500),
            progress=False,
        )
        runs[kind] = (run, export_onnx(run, out / f"{kind}.onnx"))
    return runs


def test_ring_windows_equal_stacked_windows():
    """Agents that start episodes at different frames and skip frames: the ring's windows are History's."""
    frames, dim, agents = 5, 7, 6
    ring = HistoryRing(agents, frames, dim)
    stacked = [History(frames, dim) for _ in range(agents)]
    started = [False] * agents
    out = np.empty((agents, frames, dim), np.float32)
    rng = np.random.default_rng(0)
    for _ in range(60):
        for a in range(agents):
            if rng.random() < 0.1:  # a new episode
                ring.reset(a)
                started[a] = False
        ids = np.flatnonzero(rng.random(agents) < 0.7)  # the agents that decide this frame
        obs = rng.random((len(ids), dim), dtype=np.float32) + 0.1
        got = ring.push(ids, obs, out)
        for j, a in enumerate(ids):
            want = stacked[a].push(obs[j]) if started[a] else stacked[a].reset(obs[j])
            started[a] = True
            np.testing.assert_array_equal(got[j], want)


@pytest.mark.parametrize(
    "kind,options",
    [(kind, {}) for kind in VARIANTS]
    + [
        ("mlp-fs-raw", {"factored": False}),
        ("mlp-fs-raw", {"int8": True}),
        ("gpt2", {"cached": False}),
        ("mlp-fs", {"cached": False}),
    ],
)
def test_onnx_actions_equal_torch_on_10000_recorded_states(exported, dataset, kind, options):
    """Every episode of the dataset is one agent of the runtime, fed its recorded observations step
    by step; at each of 10,000 states onnxruntime picks the action torch picks on the window
    gathered from the recorded rows: gpt2 from its KV cache (the step graph) and from its window,
    mlp-fs (its frame encoder) from its kept codes and from its window, mlp-fs on the raw window
    from its factored first layer (its runtime's default), from the whole window graph, and in
    int8 after the float graph's second look at the close calls."""
    run, path = exported[kind]
    source = WindowSource(dataset, run.frames, 0.99)
    refs = dataset.episodes
    runtime = PolicyRuntime(path, max_agents=len(refs), **options)
    assert runtime.cached == (kind in ("gpt2", "mlp-fs") and not options)
    assert runtime.factored == (kind == "mlp-fs-raw" and not options)
    ids = np.array([runtime.add() for _ in refs])
    got, want, rows = [], [], []
    for t in range(max(r.length for r in refs)):
        live = [k for k, r in enumerate(refs) if t < r.length]
        step_rows = np.array([dataset.offsets[refs[k].shard] + refs[k].start + t for k in live])
        got.append(runtime.act(ids[live], dataset.take("obs", step_rows)))
        rows.append(step_rows)
    rows = np.concatenate(rows)[:10_000]
    got = np.concatenate(got)[:10_000]
    assert len(rows) == 10_000
    with torch.inference_mode():
        for i in range(0, len(rows), 2000):
            windows = torch.from_numpy(source.windows(rows[i : i + 2000]))
            want.append(run.policy.logits_and_values(windows)[0].argmax(-1).numpy())
    np.testing.assert_array_equal(got, np.concatenate(want))
    assert runtime.full_frames == 0


def test_factored_first_layer_is_the_product(exported):
    """The factored first layer (non-type values through onnxruntime, the types' share from the
    change table) equals W1 @ window + b1 on windows of random types that change at random
    slots, with padding before episodes that started inside the window."""
    import onnx

    from opfor.runtime.factored import TypeSums, find_first_layer

    _, path = exported["mlp-fs-raw"]
    layer = find_first_layer(onnx.load(str(path)))
    frames, rays, agents = FRAMES["mlp-fs"], 41, 40
    obs_dim = 5 * rays + 2
    sums = TypeSums(layer, agents, frames, obs_dim)
    ring = HistoryRing(agents, frames, obs_dim)
    rng = np.random.default_rng(0)
    types = rng.integers(0, 4, (agents, rays))
    ids = np.arange(agents)
    for _ in range(3 * frames):
        for a in np.flatnonzero(rng.random(agents) < 0.05):
            ring.reset(a)
            sums.reset(a)
        change = rng.random((agents, rays)) < 0.3
        types = np.where(change, rng.integers(0, 4, (agents, rays)), types)
        obs = np.zeros((agents, rays, 5), np.float32)
        obs[..., 0] = rng.random((agents, rays))
        np.put_along_axis(obs[..., 1:], types[..., None], 1.0, axis=-1)
        obs = np.concatenate([obs.reshape(agents, -1), rng.random((agents, 2), dtype=np.float32)], 1)
        assert sums.write(ring, ids, obs)
        dense, partial = sums.first_layer(ring.head, ids)
        windows = ring.gather(ids, np.zeros((agents, frames, obs_dim), np.float32)).reshape(agents, -1)
        want = windows.astype(np.float64) @ layer.weight.T.astype(np.float64) + layer.bias
        cols = (np.arange(frames)[:, None] * obs_dim + sums.columns[None, :]).reshape(-1)
        got = dense.astype(np.float64) @ layer.weight[:, cols].T.astype(np.float64) + partial
        np.testing.assert_allclose(got, want, atol=1e-4)


def test_factored_runtime_takes_the_whole_graph_while_a_window_holds_an_odd_row(exported, dataset):
    """A row whose type values are not one-hot (here: halved) sends the frames whose windows hold
    it through the whole graph, with the unfactored runtime's actions, and only those frames."""
    _, path = exported["mlp-fs-raw"]
    factored = PolicyRuntime(path, max_agents=2)
    whole = PolicyRuntime(path, max_agents=2, factored=False)
    ids = np.array([factored.add(), factored.add()])
    whole.add(), whole.add()
    obs = dataset.take("obs", np.arange(40)).reshape(20, 2, -1)
    for t in range(20):
        frame = obs[t] * (0.5 if t == 5 else 1.0)
        np.testing.assert_array_equal(factored.act(ids, frame), whole.act(ids, frame))
        np.testing.assert_allclose(factored.probs, whole.probs, atol=1e-5)
    assert factored.full_frames == FRAMES["mlp-fs"]


@pytest.mark.parametrize("kind", ["mlp-fs", "mlp-fs-raw", "gpt2"])
def test_batched_actions_equal_policy_agent_actions(exported, kind):
    """Eight NPCs in their own arenas, episodes ending at different times, two of them sitting
    out some frames: one batched call a frame gives each the action its own PolicyAgent gives."""
    run, path = exported[kind]
    arena = replace(small_arena(), episode_steps=40)
    envs = [KillBoxEnv(config=arena) for _ in range(8)]
    agents = [PolicyAgent(run) for _ in envs]
    runtime = PolicyRuntime(path, max_agents=8)
    ids = [runtime.add() for _ in envs]
    obs = [env.reset(seed=episode_seed(1, k))[0] for k, env in enumerate(envs)]
    episodes = [0] * len(envs)
    decisions = 0
    for frame in range(150):
        deciding = [k for k in range(len(envs)) if k >= 2 or frame % (k + 2)]
        actions = runtime.act([ids[k] for k in deciding], np.stack([obs[k] for k in deciding]))
        for k, action in zip(deciding, actions, strict=True):
            assert action == agents[k].act(obs[k]), (frame, k)
            decisions += 1
            obs[k], _, terminated, truncated, _ = envs[k].step(int(action))
            if terminated or truncated:
                episodes[k] += 1
                obs[k], _ = envs[k].reset(seed=episode_seed(1, 100 * k + episodes[k]))
                runtime.reset(ids[k])
                agents[k].reset()
    assert decisions > 1000 and sum(episodes) >= 16
    assert runtime.probs.shape == (len(deciding), 7) and runtime.values.shape == (0,)


@pytest.mark.parametrize("kind", VARIANTS)
def test_values_on_request_without_changing_the_actions(exported, dataset, kind):
    """With values=True every graph keeps its value head: the same actions and distributions as
    without it, and torch's value estimates; without, the value head is not in the graphs."""
    import onnx

    run, path = exported[kind]
    source = WindowSource(dataset, run.frames, 0.99)
    refs = [r for r in dataset.episodes if r.length >= 30][:8]
    plain = PolicyRuntime(path, max_agents=len(refs))
    valued = PolicyRuntime(path, max_agents=len(refs), values=True)
    ids = np.array([plain.add() for _ in refs])
    assert [valued.add() for _ in refs] == list(ids)
    for t in range(30):
        rows = np.array([dataset.offsets[r.shard] + r.start + t for r in refs])
        obs = dataset.take("obs", rows)
        np.testing.assert_array_equal(plain.act(ids, obs), valued.act(ids, obs))
        np.testing.assert_allclose(plain.probs, valued.probs, atol=1e-6)
        assert plain.values.shape == (0,)
    with torch.inference_mode():
        want = run.policy.logits_and_values(torch.from_numpy(source.windows(rows)))[1].numpy()
    np.testing.assert_allclose(valued.values, want.reshape(-1), atol=1e-4)
    graph = plain._tail if plain.factored else plain.session
    assert "value" not in [o.name for o in graph.get_outputs()]
    assert "value" in [o.name for o in onnx.load(str(path)).graph.output]


def test_sampled_actions_follow_the_distribution(exported):
    _, path = exported["mlp"]
    runtime = PolicyRuntime(path, max_agents=1)
    agent = runtime.add()
    obs = KillBoxEnv(config=small_arena()).reset(seed=0)[0][None]
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(4000):  # each a first decision: the one after a reload would not draw a reload
        runtime.reset(agent)
        draws.append(runtime.act([agent], obs, rng=rng)[0])
    draws = np.array(draws)
    freq = np.bincount(draws, minlength=7) / len(draws)
    np.testing.assert_allclose(freq, runtime.probs[0], atol=0.03)


def test_runtime_refuses_bad_input(exported, tmp_path):
    _, path = exported["mlp-fs"]
    with pytest.raises(OpforError, match="no such ONNX file"):
        PolicyRuntime(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(OpforError, match="onnxruntime cannot load it"):
        PolicyRuntime(tmp_path / "junk.onnx")
    runtime = PolicyRuntime(path, max_agents=2)
    a, b = runtime.add(), runtime.add()
    with pytest.raises(ValueError, match="all 2 agents are in use"):
        runtime.add()
    obs = np.zeros((2, runtime.obs_dim), np.float32)
    with pytest.raises(ValueError, match="listed twice"):
        runtime.act([a, a], obs)
    with pytest.raises(ValueError, match=r"must be \(1, "):
        runtime.act([a], obs)
    runtime.remove(b)
    with pytest.raises(ValueError, match=r"agents \[1\] are not active"):
        runtime.act([a, b], obs)
    assert runtime.add() == b  # a freed id is handed out again, with an empty window


def test_docs_game_loop_runs_as_written(exported, tmp_path, monkeypatch):
    """The game-loop example of docs/runtime.md, run as written next to the file it loads."""
    _, path = exported["mlp-fs"]
    text = (ROOT / "docs" / "runtime.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    name = re.search(r'PolicyRuntime\("([^"]+)"', code).group(1)
    (tmp_path / name).write_bytes(Path(path).read_bytes())
    step = Path(path).with_suffix(".step.onnx")  # beside it for mlp-fs, under the name its metadata gives
    (tmp_path / step.name).write_bytes(step.read_bytes())
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/runtime.md", "exec"), {"__name__": "__main__"})


def test_no_agent_fires_an_empty_magazine(exported, dataset, tmp_path):
    """A policy made to prefer firing everywhere, on recorded states with the magazine emptied: the
    runtime and PolicyAgent both take the likeliest other action (fire's share spread over the
    rest), sampled draws never fire; with dry_fire=True both fire; full magazines are unchanged."""
    import copy

    from opfor.arena import void_actions
    from opfor.arena.killbox import FIRE

    run = copy.deepcopy(exported["mlp"][0])
    with torch.no_grad():
        run.policy.action_net.bias[FIRE] += 8.0
    path = export_onnx(run, tmp_path / "trigger-happy.onnx")
    rows = np.arange(0, 3200, 100)
    full = dataset.take("obs", rows)
    full = full[full[:, -2] > 0]
    empty = full.copy()
    empty[:, -2] = 0.0
    assert void_actions(empty)[:, FIRE].all() and not void_actions(full).any()
    n = len(full)
    guarded, plain = PolicyRuntime(path, max_agents=n), PolicyRuntime(path, max_agents=n, dry_fire=True)
    ids = np.array([guarded.add() for _ in range(n)])
    assert [plain.add() for _ in range(n)] == list(ids)
    wanted = plain.act(ids, empty)
    assert (wanted == FIRE).all()
    got = guarded.act(ids, empty)
    np.testing.assert_array_equal(got, np.where(void_actions(empty), -1.0, plain.probs).argmax(axis=1))
    assert (guarded.probs[:, FIRE] == 0).all()
    np.testing.assert_allclose(guarded.probs.sum(axis=1), 1.0, atol=1e-5)
    for k, obs in enumerate(empty):
        assert PolicyAgent(run).act(obs) == got[k]
        assert PolicyAgent(run, dry_fire=True).act(obs) == FIRE
    draws = np.stack([guarded.act(ids, empty, rng=np.random.default_rng(s)) for s in range(20)])
    assert not (draws == FIRE).any()
    sampler = PolicyAgent(run, deterministic=False)
    assert FIRE not in {sampler.act(empty[0]) for _ in range(200)}
    np.testing.assert_array_equal(guarded.act(ids, full), plain.act(ids, full))
    np.testing.assert_array_equal(guarded.probs, plain.probs)
    assert (plain.probs[:, FIRE] > 0.5).all()


def test_no_agent_reloads_twice_in_a_row(exported, tmp_path):
    """A policy made to prefer reloading everywhere, cloned from a behavior that never reloads twice,
    played through an episode: argmax and sampled, the runtime and PolicyAgent never reload right
    after a reload (and take the same actions); with dry_fire=True, or from a behavior that does
    reload twice, the argmax reloads at every decision, as the loop did."""
    import copy

    from opfor.arena import repeated_reloads
    from opfor.arena.killbox import RELOAD

    run = copy.deepcopy(exported["mlp"][0])
    assert run.void_repeated_reload  # cloned from killbox_fsm.yaml, which never reloads twice in a row
    with torch.no_grad():
        run.policy.action_net.bias[RELOAD] += 8.0
    authored = copy.deepcopy(run)
    authored.void_repeated_reload = False  # as a clone of a behavior that does
    path = export_onnx(run, tmp_path / "reloader.onnx")
    pairs = repeated_reloads(np.array([RELOAD, RELOAD, 1]), np.array([RELOAD, 1, RELOAD]))
    assert pairs.tolist() == [True, False, False]
    runtime, plain = PolicyRuntime(path, max_agents=1), PolicyRuntime(path, max_agents=1, dry_fire=True)
    agent, other = runtime.add(), plain.add()
    for deterministic in (True, False):
        env = KillBoxEnv(config=replace(small_arena(), episode_steps=200))
        obs, _ = env.reset(seed=3)
        policy_agent, rng = PolicyAgent(run, deterministic=deterministic, seed=5), np.random.default_rng(5)
        runtime.reset(agent)
        taken, batched = [], []
        for _ in range(200):
            action = policy_agent.act(obs)
            batched.append(runtime.act([agent], obs[None], rng=None if deterministic else rng)[0])
            taken.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        for actions in (np.array(taken), np.array(batched)):
            assert not repeated_reloads(actions[1:], actions[:-1]).any()
            assert (actions == RELOAD).mean() > 0.3  # it still reloads wherever the one before was not one
        if deterministic:
            assert taken == batched
    obs = env.reset(seed=3)[0][None]
    assert [plain.act([other], obs)[0] for _ in range(5)] == [RELOAD] * 5
    unguarded = PolicyAgent(run, dry_fire=True)
    assert [unguarded.act(obs[0]) for _ in range(5)] == [RELOAD] * 5
    as_authored = PolicyRuntime(export_onnx(authored, tmp_path / "authored.onnx"), max_agents=1)
    one = as_authored.add()
    assert [as_authored.act([one], obs)[0] for _ in range(5)] == [RELOAD] * 5
    assert [PolicyAgent(authored).act(obs[0]) for _ in range(5)] == [RELOAD] * 5
