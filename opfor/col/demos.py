"""Demonstrations for Cycle-of-Learning: record them, load them (opfor datasets or Minari), check them.

:func:`record_demonstrations` plays whole episodes of a task with a demonstrator (the scripted
human-like pilot, a person at the keyboard, or an authored kill-box behavior) into an opfor dataset
directory (checksummed shards, ``meta.json``, ``--resume``; ``opfor dataset info`` reads it).
:func:`load_demonstrations` turns such a directory, a Minari dataset (by id or path), or a kill-box
recording of ``opfor record`` into :class:`Demonstrations`: flat transition arrays, checked
against the task's spaces. ``opfor col demos`` is :func:`add_demos_arguments` and
:func:`demos_command`.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from opfor.col.demonstrators import Demonstrator, HumanLikeLander, is_continuous_lander
from opfor.col.tasks import make_task_env, resolve_task
from opfor.errors import OpforError

SCRIPTED, HUMAN = "scripted", "human"
SHARD_EPISODES = 50
"""Episodes per shard of a scripted demonstrator (a person's are kept one episode per shard)."""


@dataclass(frozen=True)
class Demonstrations:
    """Demonstrated transitions, flat over episodes in order; row ``i`` is ``(s, a, r, s', done)``."""

    observations: np.ndarray
    """``(N, *obs_shape)`` float32"""
    actions: np.ndarray
    """``(N, act_dim)`` float32, inside ``action_space``"""
    rewards: np.ndarray
    """``(N,)`` float32, the task's reward (sparse for lunar-sparse)"""
    next_observations: np.ndarray
    """``(N, *obs_shape)`` float32"""
    terminated: np.ndarray
    """``(N,)`` bool"""
    truncated: np.ndarray
    """``(N,)`` bool"""
    episode: np.ndarray
    """``(N,)`` int64, the episode each row belongs to"""
    observation_space: gym.spaces.Box
    action_space: gym.spaces.Box
    source: str
    """The path or Minari id they came from, for messages."""

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        """How many episodes the rows come from."""
        return len(np.unique(self.episode))

    def episode_returns(self) -> np.ndarray:
        """Each episode's summed reward, in the order the episodes appear (float64)."""
        starts = np.flatnonzero(np.r_[True, self.episode[1:] != self.episode[:-1]])
        return np.add.reduceat(self.rewards.astype(np.float64), starts) if len(starts) else np.zeros(0)


# -- loading ---------------------------------------------------------------------------------------
def _fail(source: str, message: str, hint: str | None = None) -> OpforError:
    return OpforError(f"{source}: {message}", hint=hint)


def _space_text(space: spaces.Space) -> str:
    if isinstance(space, spaces.Box):
        lo, hi = np.unique(space.low), np.unique(space.high)
        low = f"{lo[0]:g}" if len(lo) == 1 else "[...]"
        high = f"{hi[0]:g}" if len(hi) == 1 else "[...]"
        return f"Box({low}, {high}, {space.shape}, {space.dtype})"
    return str(space)


def _same_box(a: spaces.Space, b: spaces.Space) -> bool:
    return (
        isinstance(a, spaces.Box)
        and isinstance(b, spaces.Box)
        and a.shape == b.shape
        and np.allclose(a.low, b.low, equal_nan=True)
        and np.allclose(a.high, b.high, equal_nan=True)
    )


def check_spaces(demos: Demonstrations, env: gym.Env) -> None:
    """OpforError (one line naming the source) when the demonstrations' spaces are not ``env``'s."""
    for what, ours, theirs in (
        ("observation", demos.observation_space, env.observation_space),
        ("action", demos.action_space, env.action_space),
    ):
        if not _same_box(ours, theirs):
            spec = getattr(env, "spec", None)
            name = spec.id if spec is not None else type(env.unwrapped).__name__
            raise _fail(
                demos.source,
                f"the demonstrations' {what} space {_space_text(ours)} does not match the task's "
                f"{_space_text(theirs)} ({name})",
                hint="record demonstrations on this task with `opfor col demos --env TASK --out DIR`",
            )


def _as_box(space: spaces.Space, what: str, source: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise _fail(
            source,
            f"its {what} space is {type(space).__name__}; Cycle-of-Learning needs Box {what}s",
        )
    return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), space.shape, np.float32)


def _finish(
    source: str,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    episode: np.ndarray,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    env: gym.Env | None,
) -> Demonstrations:
    if len(actions) == 0:
        raise _fail(source, "holds no transitions", hint="record demonstrations with `opfor col demos`")
    obs_space = _as_box(observation_space, "observation", source)
    act_space = _as_box(action_space, "action", source)
    actions = np.asarray(actions, np.float32).reshape(len(actions), -1)
    if actions.shape[1:] != act_space.shape:
        raise _fail(source, f"its actions have shape {actions.shape[1:]}, its action space {act_space.shape}")
    for name, arr in (("observations", obs), ("actions", actions), ("rewards", rewards)):
        if not np.all(np.isfinite(arr)):
            raise _fail(source, f"its {name} hold NaN or infinite values")
    # Demonstrators whose env clips (LunarLander does) may have stored actions a hair outside.
    outside = (actions < act_space.low - 1e-5) | (actions > act_space.high + 1e-5)
    if outside.any():
        raise _fail(
            source,
            f"{int(outside.any(axis=1).sum())} of its {len(actions)} actions lie outside the action space "
            f"{_space_text(act_space)}",
        )
    demos = Demonstrations(
        observations=np.ascontiguousarray(obs, np.float32),
        actions=np.clip(actions, act_space.low, act_space.high),
        rewards=np.asarray(rewards, np.float32),
        next_observations=np.ascontiguousarray(next_obs, np.float32),
        terminated=np.asarray(terminated, bool),
        truncated=np.asarray(truncated, bool),
        episode=np.asarray(episode, np.int64),
        observation_space=obs_space,
        action_space=act_space,
        source=source,
    )
    if env is not None:
        check_spaces(demos, env)
    return demos


def _from_opfor(path: Path, source: str, env: gym.Env | None) -> Demonstrations:
    from opfor.data import load_dataset

    ds = load_dataset(path)
    obs = ds.column("obs")
    episode = ds.column("episode")
    final = np.concatenate([np.asarray(s.final_obs) for s in ds.shards])
    last = np.flatnonzero(np.r_[episode[1:] != episode[:-1], True])
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = final
    actions = ds.column("actions")
    action_space = ds.action_space
    if ds.kind != "demonstrations":
        # A kill-box recording of `opfor record`: its discrete actions through the shipped mapping.
        from opfor.arena.continuous import action_space as continuous_space
        from opfor.arena.continuous import continuous_actions

        if not isinstance(action_space, spaces.Discrete):
            raise _fail(source, "is a recording whose actions are not the kill-box's discrete ones")
        actions = continuous_actions(actions)
        action_space = continuous_space()
    return _finish(
        source,
        obs,
        actions,
        ds.column("rewards"),
        next_obs,
        ds.column("terminated"),
        ds.column("truncated"),
        episode,
        ds.observation_space,
        action_space,
        env,
    )


def _minari_data_path(path: Path) -> Path | None:
    """The ``data`` directory of a Minari dataset at ``path`` (the dataset's or the data dir itself)."""
    for p in (path / "data", path):
        if (p / "metadata.json").is_file():
            return p
    return None


def _from_minari(data_path: Path | str, source: str, env: gym.Env | None) -> Demonstrations:
    import minari

    try:
        md = minari.MinariDataset(data_path)
        episodes = list(md.iterate_episodes())
    except Exception as exc:  # Minari raises many kinds for a damaged dataset
        raise _fail(source, f"is not a readable Minari dataset: {type(exc).__name__}: {exc}") from None
    if not episodes:
        raise _fail(source, "holds no episodes")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "a", "r", "te", "tr", "ep")}
    for ep in episodes:
        o = ep.observations
        if not isinstance(o, np.ndarray):
            raise _fail(source, "its observations are not one array per step (a Dict or Tuple space?)")
        n = len(ep.actions)
        cols["obs"].append(o[:-1])
        cols["next"].append(o[1:])
        cols["a"].append(np.asarray(ep.actions))
        cols["r"].append(np.asarray(ep.rewards))
        cols["te"].append(np.asarray(ep.terminations))
        cols["tr"].append(np.asarray(ep.truncations))
        cols["ep"].append(np.full(n, ep.id, np.int64))
    c = {k: np.concatenate(v) for k, v in cols.items()}
    return _finish(
        source,
        c["obs"],
        c["a"],
        c["r"],
        c["next"],
        c["te"],
        c["tr"],
        c["ep"],
        md.observation_space,
        md.action_space,
        env,
    )


def load_demonstrations(source: str | Path, env: gym.Env | None = None) -> Demonstrations:
    """Demonstrations from an opfor dataset dir, a Minari dataset id or path, or a kill-box recording.

    OpforError (one line naming the source) when it is missing, empty, corrupt, or its spaces do
    not match ``env``'s.
    """
    text = str(source)
    path = Path(source)
    if path.is_dir():
        if not any(path.iterdir()):
            raise _fail(
                text,
                "the directory is empty: no demonstrations",
                hint=f"record some with `opfor col demos --env TASK --out {text}`",
            )
        if (path / "meta.json").is_file():
            return _from_opfor(path, text, env)
        data = _minari_data_path(path)
        if data is not None:
            return _from_minari(data, text, env)
        raise _fail(
            text,
            "is neither an opfor dataset (no meta.json) nor a Minari dataset (no data/metadata.json)",
            hint="record demonstrations with `opfor col demos --env TASK --out DIR`",
        )
    if path.exists():
        raise _fail(text, "is a file; demonstrations are a dataset directory or a Minari dataset id")
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage import get_dataset_path

    from opfor.data.minari_export import absolute_minari_root

    absolute_minari_root()
    try:
        parse_dataset_id(text)
        local = Path(get_dataset_path(text))
    except Exception:
        local = None
    if local is not None and _minari_data_path(local) is not None:
        return _from_minari(_minari_data_path(local), text, env)
    raise _fail(
        text,
        "no such directory, and no local Minari dataset of that id",
        hint="give an `opfor col demos` output directory, a Minari dataset directory, or the id of a "
        "Minari dataset in $MINARI_DATASETS_PATH (`minari list local`)",
    )


# -- recording -------------------------------------------------------------------------------------
def _task_meta(task: str, env: gym.Env) -> dict[str, Any]:
    t = resolve_task(task)
    return {"name": task, "env_id": t.env_id, "sparse": t.sparse}


def _action_names(env: gym.Env) -> list[str]:
    names = getattr(env.unwrapped, "action_names", None)
    if names is not None:
        return list(names)
    if is_continuous_lander(env):
        return ["main engine", "lateral engines"]
    return [f"a{i}" for i in range(env.action_space.shape[0])]


def _arena_meta(env: gym.Env, arena: str | Path | None = None) -> dict[str, Any] | None:
    """The kill-box arena's block of ``meta.json``, as a recording has it; None for other tasks.

    ``arena``: the arena file the env was made from (recorded with its text), if any.
    """
    from opfor.arena import KillBoxEnv

    inner = env.unwrapped
    if not isinstance(inner, KillBoxEnv):
        return None
    from opfor.data.record import _resolve_arena

    return _resolve_arena(arena if arena is not None else inner.config, None)[1]


def make_demonstrator(
    demonstrator: str, task: str, env: gym.Env, *, fps: float | None = None
) -> Demonstrator:
    """The demonstrator called ``demonstrator`` for ``task``: scripted, human, or a behavior file."""
    if demonstrator == SCRIPTED:
        if is_continuous_lander(env):
            return HumanLikeLander()
        raise OpforError(
            f"the scripted demonstrator flies LunarLander; task '{task}' needs another demonstrator",
            hint="demonstrate with --human, or on killbox-continuous with --behavior FILE "
            "(e.g. behaviors/killbox_fsm.yaml)",
        )
    if demonstrator == HUMAN:
        from opfor.col.demonstrators import KeyboardDemonstrator

        return KeyboardDemonstrator(env, fps=fps)
    from opfor.col.demonstrators import BehaviorDemonstrator

    return BehaviorDemonstrator(demonstrator, env)


def _episode_bar(enabled: bool, total: int, done: int, title: str) -> tuple[Any, Any]:
    """A rich progress bar of episodes with the running mean return (disabled: draws nothing)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )
    return bar, bar.add_task(title, total=total, completed=done, note="")


def _command(task: str, out: Path, episodes: int, demonstrator: str, seed: int, arena: str | None) -> str:
    how = {SCRIPTED: [], HUMAN: ["--human"]}.get(demonstrator, ["--behavior", demonstrator])
    args = ["opfor", "col", "demos", "--env", task, "--episodes", str(episodes), "--out", str(out), *how]
    args += ["--arena", arena] if arena is not None else []
    return shlex.join([*args, "--seed", str(seed)])


def play_episode(env: gym.Env, demonstrator: Demonstrator, seed: int, episode: int) -> dict[str, np.ndarray]:
    """One whole episode of ``demonstrator``, reset with ``seed``, as the dataset's columns."""
    obs, _ = env.reset(seed=seed)
    demonstrator.reset(obs, seed)
    rows_obs, rows_act, rows_rew = [], [], []
    while True:
        action = np.asarray(demonstrator.act(obs), np.float32)
        rows_obs.append(obs)
        rows_act.append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        rows_rew.append(reward)
        if terminated or truncated:
            break
    n = len(rows_act)
    term = np.zeros(n, bool)
    trunc = np.zeros(n, bool)
    term[-1], trunc[-1] = bool(terminated), bool(truncated and not terminated)
    return {
        "obs": np.asarray(rows_obs, np.float32),
        "actions": np.asarray(rows_act, np.float32),
        "rewards": np.asarray(rows_rew, np.float32),
        "terminated": term,
        "truncated": trunc,
        "episode": np.full(n, episode, np.int64),
        "step": np.arange(n, dtype=np.int32),
        "final_obs": np.asarray(obs, np.float32)[None],
    }


def record_demonstrations(
    task: str,
    out: str | Path,
    *,
    episodes: int = 20,
    demonstrator: str = SCRIPTED,
    seed: int = 0,
    progress: bool = True,
    resume: bool = False,
    fps: float | None = None,
    arena: str | None = None,
) -> Path:
    """Play ``episodes`` whole episodes of ``task`` into the dataset directory ``out``; returns it.

    ``demonstrator``: ``"scripted"`` (the human-like heuristic), ``"human"`` (the keyboard), or
    a behavior YAML path (on killbox-continuous). Episode ``k`` is reset with
    ``episode_seed(seed, k)``. Each finished shard is kept when the session stops (Ctrl-C, the
    window closed); ``resume`` plays on from the first missing episode, or extends a dataset.
    ``arena``: an arena YAML for killbox-continuous (recorded in ``meta.json``).
    """
    from opfor.arena import episode_seed
    from opfor.data.episodes import EpisodeWriter, demonstrations_meta

    if episodes < 1:
        raise OpforError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out)
    env = make_task_env(task, arena, **({"render_mode": "rgb_array"} if demonstrator == HUMAN else {}))
    demo = None
    try:
        demo = make_demonstrator(demonstrator, task, env, fps=fps)
        described = demo.describe()
        # A person's episodes are kept one by one; a script's are cheap to play again.
        shard_episodes = 1 if demonstrator == HUMAN else SHARD_EPISODES
        meta = demonstrations_meta(
            task=_task_meta(task, env),
            demonstrator=described,
            observation_space=env.observation_space,
            action_space=env.action_space,
            action_names=_action_names(env),
            seed=seed,
            episodes=episodes,
            shard_episodes=shard_episodes,
            command=_command(task, out, episodes, demonstrator, seed, arena),
            behavior=getattr(demo, "behavior_meta", None),
            arena=_arena_meta(env, arena),
        )
        started = time.perf_counter()
        with EpisodeWriter(out, meta, resume=resume) as writer:
            first = writer.episodes_done
            returns: list[float] = []
            bar, bar_task = _episode_bar(progress, episodes, min(first, episodes), f"demonstrating {task}")
            with bar:
                for k in range(first, episodes):
                    columns = play_episode(env, demo, episode_seed(seed, k), k)
                    writer.add(columns)
                    returns.append(float(np.sum(columns["rewards"], dtype=np.float64)))
                    bar.update(bar_task, advance=1, note=f"mean return {np.mean(returns):.1f}")
            meta["timing"] = {
                "wall_s": round(time.perf_counter() - started, 3),
                "episodes_played": len(returns),
            }
            writer.finish()
    finally:
        if demo is not None:
            demo.close()
        env.close()
    return out


# -- the command -----------------------------------------------------------------------------------
def add_demos_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``opfor col demos``."""
    parser.add_argument(
        "--env",
        required=True,
        metavar="TASK",
        help="lunar-dense, lunar-sparse, killbox-continuous, or a gymnasium id",
    )
    parser.add_argument(
        "--episodes", type=int, default=20, help="whole episodes to demonstrate (20, the paper's)"
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="dataset directory to create (or resume)")
    who = parser.add_mutually_exclusive_group()
    who.add_argument("--human", action="store_true", help="you fly it: a pygame window reads the keyboard")
    who.add_argument(
        "--behavior",
        metavar="FILE",
        help="an authored kill-box behavior (YAML) demonstrates killbox-continuous (the shipped mapping)",
    )
    parser.add_argument(
        "--arena", metavar="PATH", help="arena YAML of killbox-continuous (default: the built-in kill-box)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed; episode k uses episode_seed(seed, k)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted or smaller recording")
    parser.add_argument(
        "--fps",
        type=float,
        default=None,
        help="with --human: decisions per second (default: the task's own speed; 0: as fast as possible)",
    )
    parser.add_argument("--minari", metavar="NAME", help="also export them as the Minari dataset NAME")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def demos_command(args: argparse.Namespace) -> int:
    """The body of ``opfor col demos``: record, then print what was written."""
    demonstrator = HUMAN if args.human else args.behavior or SCRIPTED
    if args.fps is not None and not args.human:
        raise OpforError("--fps paces a person at the keyboard; it goes with --human")
    out = record_demonstrations(
        args.env,
        args.out,
        episodes=args.episodes,
        demonstrator=demonstrator,
        seed=args.seed,
        progress=not args.no_progress,
        resume=args.resume,
        fps=args.fps,
        arena=args.arena,
    )
    demos = load_demonstrations(out)
    returns = demos.episode_returns()
    print(
        f"{out}: {demos.num_episodes} episodes, {len(demos)} steps; return mean {returns.mean():.1f} "
        f"(std {returns.std():.1f}, min {returns.min():.1f}, max {returns.max():.1f})"
    )
    if args.minari:
        from opfor.data import export_minari

        path = export_minari(out, args.minari)
        print(f"wrote Minari dataset '{args.minari}' to {path}")
    arena = f" --arena {args.arena}" if args.arena else ""
    print(
        f"train on them with: opfor col train --env {args.env}{arena} --demos {out} --method col",
        file=sys.stderr,
    )
    return 0
