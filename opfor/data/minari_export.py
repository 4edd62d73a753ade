"""Export to Minari, the offline-RL ecosystem's dataset format (``minari.load_dataset(NAME)`` opens it).

Each episode becomes a Minari episode with ``T + 1`` observations (the recorded ones plus the
episode's ``final_obs``), ``T`` actions, rewards, terminations and truncations, the episode's
reset seed, and, for a recording of a behavior, the behavior's label per observation in
``infos["label"]`` (-1 at the final one, where no action was chosen). Demonstrations
(``opfor col demos``) keep their continuous actions and name their task's env, sparse-reward
wrapper included, so ``recover_environment()`` makes it. Minari writes into
``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from opfor.arena import ArenaConfig, episode_seed
from opfor.data.store import DEMONSTRATIONS, Dataset, load_dataset
from opfor.errors import OpforError


def absolute_minari_root() -> None:
    """Make a relative ``$MINARI_DATASETS_PATH`` absolute: Minari 0.5 joins a relative one twice."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    if root and not os.path.isabs(root):
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(root)


def _episodes(ds: Dataset) -> Iterator[Any]:
    from minari.data_collector import EpisodeBuffer

    seed = ds.meta["recording"]["seed"]
    labelled = "label" in ds.step_columns
    for ref in ds.episodes:
        ep = ds.episode(ref.episode)
        labels = np.append(np.asarray(ep["label"], np.int64), -1) if labelled else None
        yield EpisodeBuffer(
            id=ref.episode,
            seed=episode_seed(seed, ref.episode),
            observations=np.concatenate([ep["obs"], ep["final_obs"][None]]),
            actions=np.asarray(ep["actions"]),
            rewards=np.asarray(ep["rewards"], np.float64),
            terminations=np.asarray(ep["terminated"]),
            truncations=np.asarray(ep["truncated"]),
            # A list, not an array: Minari 0.5.4's arrow storage cannot decode 1-D array infos.
            infos={"label": labels.tolist()} if labelled else None,
        )


def _task_spec(ds: Dataset) -> Any:
    """The spec of a demonstrations dataset's task env (its sparse-reward wrapper included)."""
    import gymnasium
    from gymnasium.envs.registration import WrapperSpec

    from opfor.arena import CONTINUOUS_ENV_ID

    task = ds.meta["task"]
    if task["env_id"] == CONTINUOUS_ENV_ID:
        return _env_spec(ds, CONTINUOUS_ENV_ID)
    try:
        spec = gymnasium.spec(task["env_id"])
    except gymnasium.error.Error:
        return None
    if task["sparse"]:
        sparse = WrapperSpec("SparseEpisodeReward", "opfor.col.tasks:SparseEpisodeReward", {})
        spec = dataclasses.replace(spec, additional_wrappers=(*spec.additional_wrappers, sparse))
    return spec


def _env_spec(ds: Dataset, env_id: str | None = None) -> Any:
    """The gymnasium spec that rebuilds the arena, when it can be named without this dataset."""
    import gymnasium

    from opfor.arena import ENV_ID, load_arena, register_envs

    register_envs()
    env_id = env_id or ENV_ID
    if ds.arena == ArenaConfig():
        return gymnasium.spec(env_id)
    path = ds.meta["arena"].get("path")
    if path and Path(path).is_file():
        try:
            same = load_arena(path) == ds.arena
        except OpforError:
            same = False
        if same:
            return dataclasses.replace(gymnasium.spec(env_id), kwargs={"arena": path})
    return None


def _algorithm(ds: Dataset) -> str:
    if ds.kind == DEMONSTRATIONS:
        return f"opfor col demos: {ds.meta['demonstrator']['name']}"
    b = ds.meta["behavior"]
    return f"opfor record: {b['kind']} '{b['name']}'"


def _description(ds: Dataset) -> str:
    seed = ds.meta["recording"]["seed"]
    if ds.kind == DEMONSTRATIONS:
        task, d = ds.meta["task"], ds.meta["demonstrator"]
        return (
            f"{ds.num_episodes} demonstrated episodes ({ds.num_steps} steps) of {task['name']} "
            f"({task['env_id']}{', sparse reward' if task['sparse'] else ''}) by {d['name']} "
            f"(demonstrator sha256 {d['sha256']}), seed {seed}; opfor dataset sha256 {ds.sha256}. "
            f"Actions: {', '.join(ds.action_names)}."
        )
    b = ds.meta["behavior"]
    return (
        f"{ds.num_episodes} episodes ({ds.num_steps} steps) of the authored {b['kind']} "
        f"'{b['name']}' ({b['source']}, sha256 {b['sha256']}) in the arena "
        f"'{ds.meta['arena']['config']['name']}', seed {seed}; "
        f"opfor dataset sha256 {ds.sha256}. infos['label'] indexes these labels: "
        f"{', '.join(ds.label_names)}."
    )


def export_minari(dataset: str | Path | Dataset, name: str) -> Path:
    """Write the dataset as the Minari dataset ``name`` (``namespace/name-vN``); returns its path."""
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage import get_dataset_path

    absolute_minari_root()
    try:
        parse_dataset_id(name)
    except ValueError:
        raise OpforError(
            f"'{name}' is not a Minari dataset id; write it as [NAMESPACE/]NAME-vN, e.g. opfor/killbox-fsm-v0"
        ) from None
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    if Path(get_dataset_path(name)).exists():
        raise OpforError(
            f"a Minari dataset '{name}' already exists in {get_dataset_path(name)}",
            hint=f"delete it with `minari delete {name}` or export under a new version",
        )
    demos = ds.kind == DEMONSTRATIONS
    spec = _task_spec(ds) if demos else _env_spec(ds)
    with warnings.catch_warnings():
        # Minari warns when no code permalink or author email is given; we have neither to give.
        warnings.simplefilter("ignore", UserWarning)
        minari.create_dataset_from_buffers(
            dataset_id=name,
            buffer=_episodes(ds),
            env=spec,
            observation_space=ds.observation_space,
            action_space=ds.action_space,
            algorithm_name=_algorithm(ds),
            author="opfor",
            description=_description(ds),
            data_format="arrow",
        )
    return Path(get_dataset_path(name))
