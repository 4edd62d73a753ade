"""Export to Minari, the offline-RL ecosystem's dataset format (``minari.load_dataset(NAME)`` opens it).

Each episode becomes a Minari episode with ``T + 1`` observations (the recorded ones plus the
episode's ``final_obs``), ``T`` actions, rewards, terminations and truncations, the episode's
reset seed, and the behavior's label per observation in ``infos["label"]`` (-1 at the final one,
where no action was chosen). Minari writes into ``$MINARI_DATASETS_PATH`` (default
``~/.minari/datasets``).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from opfor.arena import ArenaConfig, episode_seed
from opfor.data.store import Dataset, load_dataset
from opfor.errors import OpforError


def _episodes(ds: Dataset) -> Iterator[Any]:
    from minari.data_collector import EpisodeBuffer

    seed = ds.meta["recording"]["seed"]
    for ref in ds.episodes:
        ep = ds.episode(ref.episode)
        labels = np.append(np.asarray(ep["label"], np.int64), -1)
        yield EpisodeBuffer(
            id=ref.episode,
            seed=episode_seed(seed, ref.episode),
            observations=np.concatenate([ep["obs"], ep["final_obs"][None]]),
            actions=np.asarray(ep["actions"]),
            rewards=np.asarray(ep["rewards"], np.float64),
            terminations=np.asarray(ep["terminated"]),
            truncations=np.asarray(ep["truncated"]),
            # A list, not an array: Minari 0.5.4's arrow storage cannot decode 1-D array infos.
            infos={"label": labels.tolist()},
        )


def _env_spec(ds: Dataset) -> Any:
    """The gymnasium spec that rebuilds the arena, when it can be named without this dataset."""
    import gymnasium

    from opfor.arena import ENV_ID, load_arena, register_envs

    register_envs()
    if ds.arena == ArenaConfig():
        return gymnasium.spec(ENV_ID)
    path = ds.meta["arena"].get("path")
    if path and Path(path).is_file():
        try:
            same = load_arena(path) == ds.arena
        except OpforError:
            same = False
        if same:
            return dataclasses.replace(gymnasium.spec(ENV_ID), kwargs={"arena": path})
    return None


def export_minari(dataset: str | Path | Dataset, name: str) -> Path:
    """Write the dataset as the Minari dataset ``name`` (``namespace/name-vN``); returns its path."""
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage import get_dataset_path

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
    b = ds.meta["behavior"]
    spec = _env_spec(ds)
    with warnings.catch_warnings():
        # Minari warns when no code permalink or author email is given; we have neither to give.
        warnings.simplefilter("ignore", UserWarning)
        minari.create_dataset_from_buffers(
            dataset_id=name,
            buffer=_episodes(ds),
            env=spec,
            observation_space=ds.observation_space,
            action_space=ds.action_space,
            algorithm_name=f"opfor record: {b['kind']} '{b['name']}'",
            author="opfor",
            description=(
                f"{ds.num_episodes} episodes ({ds.num_steps} steps) of the authored {b['kind']} "
                f"'{b['name']}' ({b['source']}, sha256 {b['sha256']}) in the arena "
                f"'{ds.meta['arena']['config']['name']}', seed {ds.meta['recording']['seed']}; "
                f"opfor dataset sha256 {ds.sha256}. infos['label'] indexes these labels: "
                f"{', '.join(ds.label_names)}."
            ),
            data_format="arrow",
        )
    return Path(get_dataset_path(name))
