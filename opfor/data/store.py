"""The dataset directory on disk: checksummed shards of plain ``.npy`` columns, and their loader.

Layout of a dataset ``DIR``::

    DIR/meta.json                  what made it (behavior, arena, seeds, versions), counts, split
    DIR/shards/shard-00000/        one shard: the whole episodes [0, E)
        obs.npy actions.npy ...    one column per file, numpy's .npy format (memory-mappable)
        shard.json                 the shard's episodes and each file's size and sha256

A shard is written into ``shards/.tmp-*`` and renamed into place once every file is on disk, so
a shard directory either is whole or does not exist. ``meta.json`` records the sha256 of every
``shard.json``, which records the sha256 of every column file: :func:`load_dataset` checks the
chain and names the first damaged file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from opfor.arena import ArenaConfig
from opfor.arena.config import check_arena
from opfor.errors import Diagnostic, Diagnostics, Location, OpforError
from opfor.typedconfig import parse_dataclass
from opfor.yamlio import load_yaml_text

FORMAT = "opfor-dataset"
FORMAT_VERSION = 1
META = "meta.json"
SHARDS = "shards"
SHARD_JSON = "shard.json"


@dataclass(frozen=True)
class Column:
    """One stored column: one row per step (or per episode) of a fixed dtype."""

    name: str
    dtype: str
    per: str
    doc: str


COLUMNS: tuple[Column, ...] = (
    Column("obs", "float32", "step", "the observation the action was chosen from, (steps, obs_dim)"),
    Column("actions", "int64", "step", "the behavior's action (index into ACTIONS)"),
    Column("rewards", "float32", "step", "the reward of that step"),
    Column("terminated", "bool", "step", "the step ended the episode (every enemy dead)"),
    Column("truncated", "bool", "step", "the step ended the episode by the step limit"),
    Column("episode", "int64", "step", "global episode id (episode k was reset with episode_seed(seed, k))"),
    Column("step", "int32", "step", "index of the step within its episode"),
    Column("label", "int32", "step", "the behavior's label after choosing the action (index into labels)"),
    Column("events", "uint8", "step", "KillBoxEnv.last_events of the step (EVENT_* bits)"),
    Column("final_obs", "float32", "episode", "the observation after each episode's last step"),
)
STEP_COLUMNS = tuple(c.name for c in COLUMNS if c.per == "step")

DEMONSTRATIONS = "demonstrations"
"""``meta["kind"]`` of a dataset of demonstrations (``opfor col demos``); recordings have no kind."""

DEMO_COLUMNS: tuple[Column, ...] = (
    Column("obs", "float32", "step", "the observation the action was chosen from, (steps, *obs_shape)"),
    Column("actions", "float32", "step", "the demonstrator's continuous action, (steps, act_dim)"),
    Column("rewards", "float32", "step", "the task's reward of that step (sparse for a sparse task)"),
    Column("terminated", "bool", "step", "the step ended the episode (the task's termination)"),
    Column("truncated", "bool", "step", "the step ended the episode by the time limit"),
    Column("episode", "int64", "step", "global episode id (episode k was reset with episode_seed(seed, k))"),
    Column("step", "int32", "step", "index of the step within its episode"),
    Column("final_obs", "float32", "episode", "the observation after each episode's last step"),
)


def columns_of(meta: dict[str, Any]) -> tuple[Column, ...]:
    """The columns a dataset of this metadata stores: a recording's or demonstrations'."""
    return DEMO_COLUMNS if meta.get("kind") == DEMONSTRATIONS else COLUMNS


def shard_name(index: int) -> str:
    """The directory name of shard ``index``."""
    return f"shard-{index:05d}"


def canonical_json(data: Any) -> bytes:
    """The one byte encoding hashed and stored: sorted keys, no whitespace variation."""
    return json.dumps(data, sort_keys=True, separators=(",", ":")).encode()


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 23):
            h.update(chunk)
    return h.hexdigest()


class _HashingWriter:
    """A file that hashes what passes through, so a column is hashed without reading it back."""

    def __init__(self, f):
        self.f = f
        self.h = hashlib.sha256()
        self.size = 0

    def write(self, data) -> int:
        self.h.update(data)
        self.size += len(data)
        return self.f.write(data)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_shard(
    shards_dir: Path,
    index: int,
    first_episode: int,
    columns: dict[str, np.ndarray],
    episodes: Sequence[Sequence[Any]],
    replace: bool = False,
    schema: Sequence[Column] = COLUMNS,
    sync: bool = True,
) -> dict[str, Any]:
    """Write one shard atomically; returns its entry for ``meta.json`` (name, counts, sha256).

    ``episodes`` rows are ``[episode, start, stop, return, terminated]`` with rows local to the
    shard. With ``replace`` an existing shard of that index is swapped out (trimming the last one).
    ``schema``: the columns to write (:func:`columns_of` the dataset's metadata). ``sync=False``
    leaves the fsyncs to the caller (:func:`sync_shard` before the dataset is marked complete):
    the rename still comes after every file is written, so a killed process leaves a shard whole
    or absent, and a shard torn by a power cut fails its checksums and is recorded again.
    """
    name = shard_name(index)
    final = shards_dir / name
    tmp = shards_dir / f".tmp-{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    files = {}
    for col in schema:
        arr = np.ascontiguousarray(columns[col.name], dtype=col.dtype)
        fname = f"{col.name}.npy"
        with open(tmp / fname, "wb") as raw:
            w = _HashingWriter(raw)
            np.save(w, arr, allow_pickle=False)
            raw.flush()
            if sync:
                os.fsync(raw.fileno())
        files[fname] = {"sha256": w.h.hexdigest(), "bytes": w.size, "shape": list(arr.shape)}
    steps = len(columns["actions"])
    info = {
        "shard": index,
        "first_episode": first_episode,
        "steps": steps,
        "episodes": [list(e) for e in episodes],
        "files": files,
    }
    blob = canonical_json(info)
    with open(tmp / SHARD_JSON, "wb") as f:
        f.write(blob)
        f.flush()
        if sync:
            os.fsync(f.fileno())
    if sync:
        _fsync_dir(tmp)
    entry = {
        "name": name,
        "first_episode": first_episode,
        "episodes": len(episodes),
        "steps": steps,
        "sha256": hashlib.sha256(blob).hexdigest(),
    }
    if replace and final.exists():
        old = shards_dir / f".old-{name}-{os.getpid()}"
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old)
    else:
        try:
            os.rename(tmp, final)
        except OSError:
            # Another process (an orphaned worker of a killed run) wrote the same shard first;
            # recording is deterministic, so it must be byte-identical to ours.
            shutil.rmtree(tmp)
            if (
                not final.exists()
                or hashlib.sha256((final / SHARD_JSON).read_bytes()).hexdigest() != (entry["sha256"])
            ):
                raise
    if sync:
        _fsync_dir(shards_dir)
    return entry


def sync_shard(shard_dir: Path) -> None:
    """fsync every file of a shard written with ``sync=False``, the shard directory and its parent."""
    for path in shard_dir.iterdir():
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    _fsync_dir(shard_dir)
    _fsync_dir(shard_dir.parent)


def _corrupt(path: Path, message: str, hint: str | None) -> OpforError:
    return OpforError(Diagnostic(Location(str(path)), message), hint=hint)


def check_shard(
    shard_dir: Path,
    expected_sha256: str | None = None,
    verify: bool = True,
    hint: str | None = None,
    schema: Sequence[Column] = COLUMNS,
) -> dict[str, Any]:
    """Validate a shard directory; its parsed ``shard.json``, or OpforError naming the bad file."""
    name = shard_dir.name
    sj = shard_dir / SHARD_JSON
    if not sj.is_file():
        raise _corrupt(shard_dir, f"shard '{name}' is missing or incomplete (no {SHARD_JSON})", hint)
    blob = sj.read_bytes()
    if expected_sha256 is not None and hashlib.sha256(blob).hexdigest() != expected_sha256:
        raise _corrupt(
            sj, f"shard '{name}' is corrupt: {SHARD_JSON} does not match meta.json's checksum", hint
        )
    try:
        info = json.loads(blob)
        files = info["files"]
    except (ValueError, KeyError, TypeError):
        raise _corrupt(sj, f"shard '{name}' is corrupt: {SHARD_JSON} is not valid", hint) from None
    for col in schema:
        fname = f"{col.name}.npy"
        path = shard_dir / fname
        want = files.get(fname)
        if want is None:
            raise _corrupt(sj, f"shard '{name}' is corrupt: {SHARD_JSON} does not list {fname}", hint)
        if not path.is_file():
            raise _corrupt(path, f"shard '{name}' is incomplete: {fname} is missing", hint)
        size = path.stat().st_size
        if size != want["bytes"]:
            raise _corrupt(
                path,
                f"shard '{name}' is truncated or corrupt: {fname} has {size} bytes, "
                f"{want['bytes']} were written",
                hint,
            )
        if verify and sha256_file(path) != want["sha256"]:
            raise _corrupt(
                path,
                f"shard '{name}' is corrupt: {fname} does not match its sha256 "
                "(the file was changed or damaged after recording)",
                hint,
            )
    return info


@dataclass(frozen=True)
class EpisodeRef:
    """Where one whole episode lies: shard index and its rows ``[start, stop)`` within that shard."""

    episode: int
    shard: int
    start: int
    stop: int

    @property
    def length(self) -> int:
        """Steps in the episode."""
        return self.stop - self.start


class Shard:
    """One shard's columns, memory-mapped read-only (nothing is read until it is indexed)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    label: np.ndarray
    events: np.ndarray
    final_obs: np.ndarray

    def __init__(
        self,
        index: int,
        path: Path,
        info: dict[str, Any],
        hint: str | None = None,
        schema: Sequence[Column] = COLUMNS,
    ):
        self.index = index
        self.path = path
        self.name = path.name
        self.first_episode: int = info["first_episode"]
        self.num_steps: int = info["steps"]
        self.episode_rows: list[list[Any]] = info["episodes"]
        self.num_episodes = len(self.episode_rows)
        self.schema = tuple(schema)
        for col in schema:
            file = path / f"{col.name}.npy"
            try:
                arr = np.load(file, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError) as exc:
                raise _corrupt(file, f"shard '{self.name}' is corrupt: {file.name}: {exc}", hint) from None
            rows = self.num_steps if col.per == "step" else self.num_episodes
            if arr.dtype != np.dtype(col.dtype) or len(arr) != rows:
                raise _corrupt(
                    file,
                    f"shard '{self.name}' is corrupt: {file.name} holds {arr.dtype} {arr.shape}, "
                    f"expected {col.dtype} with {rows} rows",
                    hint,
                )
            setattr(self, col.name, arr)

    def columns(self) -> dict[str, np.ndarray]:
        """Every column by name (memory maps)."""
        return {c.name: getattr(self, c.name) for c in self.schema}

    def __len__(self) -> int:
        return self.num_steps

    def __repr__(self) -> str:
        return f"Shard({self.name}, episodes={self.num_episodes}, steps={self.num_steps})"


def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """A Box or Discrete space as JSON (the kill-box's two kinds)."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n)}
    if isinstance(space, spaces.Box):
        low, high = np.unique(space.low), np.unique(space.high)
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": float(low[0]) if len(low) == 1 else space.low.tolist(),
            "high": float(high[0]) if len(high) == 1 else space.high.tolist(),
        }
    raise TypeError(f"cannot store a {type(space).__name__} space")


def space_from_json(data: dict[str, Any]) -> spaces.Space:
    """The inverse of :func:`space_to_json`."""
    if data["type"] == "Discrete":
        return spaces.Discrete(data["n"])
    dtype = np.dtype(data["dtype"])
    low = np.asarray(data["low"], dtype)
    high = np.asarray(data["high"], dtype)
    shape = tuple(data["shape"])
    return spaces.Box(np.broadcast_to(low, shape), np.broadcast_to(high, shape), shape, dtype)


def arena_from_plain(plain: dict[str, Any], source: str) -> ArenaConfig:
    """Rebuild the ArenaConfig stored in a dataset's metadata (as YAML, through the same checks)."""
    node = load_yaml_text(json.dumps(plain), source)
    diags = Diagnostics()
    config = parse_dataclass(ArenaConfig, node, diags)
    check_arena(config, diags, node.location)
    diags.raise_if_errors()
    return config


def config_sha256(plain: dict[str, Any]) -> str:
    """The hash of an arena configuration: what decides the data, independent of file formatting."""
    return hashlib.sha256(canonical_json(plain)).hexdigest()


def dataset_sha256(meta: dict[str, Any]) -> str:
    """The dataset's identity: its recording settings and every shard's checksum (not the split)."""
    r = meta["recording"]
    if meta.get("kind") == DEMONSTRATIONS:
        made_by = {"task": meta["task"]["name"], "demonstrator": meta["demonstrator"]["sha256"]}
    else:
        made_by = {"behavior": meta["behavior"]["sha256"], "arena": meta["arena"]["sha256"]}
    ident = {
        "format_version": meta["format_version"],
        **made_by,
        "seed": r["seed"],
        "shard_episodes": r["shard_episodes"],
        "shards": [s["sha256"] for s in meta["shards"]],
    }
    return hashlib.sha256(canonical_json(ident)).hexdigest()


def make_split(episodes: int, test_fraction: float, seed: int) -> list[int]:
    """Test episode ids: a seeded ``test_fraction`` of whole episodes (at least one when > 0)."""
    check_test_fraction(test_fraction)
    n_test = round(test_fraction * episodes)
    if test_fraction > 0 and episodes >= 2:
        n_test = min(max(n_test, 1), episodes - 1)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5B117]))
    return sorted(rng.permutation(episodes)[:n_test].tolist())


def check_test_fraction(test_fraction: float) -> None:
    """Refuse a test fraction outside [0, 1)."""
    if not 0.0 <= test_fraction < 1.0:
        raise OpforError(f"--test-fraction must be in [0, 1), got {test_fraction}")


def return_stats(returns: Iterable[float]) -> dict[str, float]:
    """Mean, median, min, max and population std of episode returns."""
    r = list(returns)
    return {
        "mean": statistics.fmean(r),
        "median": statistics.median(r),
        "min": min(r),
        "max": max(r),
        "std": statistics.pstdev(r),
    }


def read_meta(path: Path) -> dict[str, Any]:
    """A dataset directory's ``meta.json``, or OpforError if ``path`` is not a dataset."""
    meta_path = path / META
    if not path.is_dir():
        raise OpforError(Diagnostic(Location(str(path)), "no such dataset directory"))
    if not meta_path.is_file():
        raise OpforError(
            Diagnostic(
                Location(str(path)), f"not an opfor dataset (no {META}); record one with `opfor record`"
            )
        )
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as exc:
        raise OpforError(Diagnostic(Location(str(meta_path)), f"{META} is not valid JSON: {exc}")) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise OpforError(
            Diagnostic(Location(str(meta_path)), f"not an opfor dataset ({META} has no format '{FORMAT}')")
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise OpforError(
            Diagnostic(
                Location(str(meta_path)),
                f"dataset format version {meta.get('format_version')} is not supported "
                f"(this opfor reads version {FORMAT_VERSION})",
            )
        )
    return meta


def resume_hint(meta: dict[str, Any], path: Path) -> str:
    """The command that finishes or repairs this dataset."""
    r = meta["recording"]
    if meta.get("kind") == DEMONSTRATIONS:
        return f"re-record it with: {r['command']} --resume"
    arena = f" --arena {meta['arena']['source']}" if meta["arena"].get("source") else ""
    return (
        f"re-record it with: opfor record {meta['behavior']['source']} --out {path}{arena} "
        f"--steps {r['steps']} --episode-steps {r['episode_steps']} --seed {r['seed']} --resume"
    )


class Dataset:
    """A recorded dataset: metadata, memory-mapped shards, whole-episode index and split.

    Columns stay on disk; :meth:`take` gathers rows by global index (``offsets[shard] + row``)
    without touching the rest, so training can sample batches from datasets larger than memory.
    """

    def __init__(self, path: Path, meta: dict[str, Any], shards: list[Shard]):
        self.path = path
        self.meta = meta
        self.sha256: str = meta["sha256"]
        self.shards = shards
        self.kind: str = meta.get("kind", "recording")
        self.step_columns = tuple(c.name for c in columns_of(meta) if c.per == "step")
        # Demonstrations on a task other than the kill-box have no arena and no behavior.
        arena = meta.get("arena")
        self.arena = arena_from_plain(arena["config"], f"{path / META} (arena)") if arena else None
        self.observation_space = space_from_json(meta["spaces"]["observation"])
        self.action_space = space_from_json(meta["spaces"]["action"])
        self.label_names: tuple[str, ...] = tuple((meta.get("behavior") or {}).get("labels", ()))
        self.action_names: tuple[str, ...] = tuple(meta["spaces"]["action"]["names"])
        self.offsets = np.cumsum([0, *(s.num_steps for s in shards)])
        self.num_steps = int(self.offsets[-1])
        self.episodes: list[EpisodeRef] = [
            EpisodeRef(int(e[0]), s.index, int(e[1]), int(e[2])) for s in shards for e in s.episode_rows
        ]
        self.num_episodes = len(self.episodes)
        self.episode_returns = np.array([e[3] for s in shards for e in s.episode_rows], dtype=np.float64)
        self.episode_lengths = np.array([e.length for e in self.episodes], dtype=np.int64)
        test = np.asarray(meta["split"]["test_episodes"], dtype=np.int64)
        if test.size and (test.min() < 0 or test.max() >= self.num_episodes):
            raise OpforError(
                Diagnostic(
                    Location(str(path / META)),
                    f"the split names episodes outside 0..{self.num_episodes - 1}; "
                    "store a new one with `opfor dataset split`",
                )
            )
        mask = np.zeros(self.num_episodes, dtype=bool)
        mask[test] = True
        self.test_episodes = np.flatnonzero(mask)
        self.train_episodes = np.flatnonzero(~mask)

    def __repr__(self) -> str:
        return (
            f"Dataset({self.path}, steps={self.num_steps}, episodes={self.num_episodes}, "
            f"shards={len(self.shards)}, sha256={self.sha256[:12]})"
        )

    def episode(self, k: int) -> dict[str, np.ndarray]:
        """Episode ``k``'s step columns as memory-map views, plus its ``final_obs`` row."""
        ref = self.episodes[k]
        shard = self.shards[ref.shard]
        out = {name: getattr(shard, name)[ref.start : ref.stop] for name in self.step_columns}
        out["final_obs"] = shard.final_obs[ref.episode - shard.first_episode]
        return out

    def episode_rows(self, episodes: Iterable[int] | np.ndarray) -> np.ndarray:
        """Global row indices of every step of the given episodes, in episode order."""
        parts = [
            np.arange(self.offsets[r.shard] + r.start, self.offsets[r.shard] + r.stop)
            for r in (self.episodes[int(k)] for k in episodes)
        ]
        return np.concatenate(parts) if parts else np.empty(0, np.int64)

    def take(self, column: str, rows: np.ndarray) -> np.ndarray:
        """Gather one step column at global row indices (any order) into a new in-memory array."""
        if column not in self.step_columns:
            raise KeyError(f"unknown step column {column!r}; columns: {', '.join(self.step_columns)}")
        rows = np.asarray(rows, dtype=np.int64)
        first = getattr(self.shards[0], column)
        out = np.empty((len(rows), *first.shape[1:]), dtype=first.dtype)
        which = np.searchsorted(self.offsets, rows, side="right") - 1
        for s in np.unique(which):
            sel = which == s
            out[sel] = getattr(self.shards[s], column)[rows[sel] - self.offsets[s]]
        return out

    def column(self, column: str) -> np.ndarray:
        """A whole step column concatenated over shards (a copy in memory; mind the size of obs)."""
        return np.concatenate([getattr(s, column) for s in self.shards])


def load_dataset(path: str | Path, verify: bool = True) -> Dataset:
    """Open a dataset directory; checks every shard's checksums (``verify=False``: sizes only)."""
    path = Path(path)
    meta = read_meta(path)
    hint = resume_hint(meta, path)
    if meta.get("status") != "complete":
        done = len(list((path / SHARDS).glob("shard-*")))
        r = meta["recording"]
        asked = f"{r['steps']} steps" if "steps" in r else f"{r['episodes']} episodes"
        raise OpforError(
            Diagnostic(
                Location(str(path)), f"the recording is unfinished ({done} shards written, {asked} requested)"
            ),
            hint=hint.replace("re-record it", "finish it"),
        )
    shards = []
    schema = columns_of(meta)
    for i, entry in enumerate(meta["shards"]):
        shard_dir = path / SHARDS / entry["name"]
        info = check_shard(shard_dir, entry["sha256"], verify=verify, hint=hint, schema=schema)
        shards.append(Shard(i, shard_dir, info, hint, schema))
    if dataset_sha256(meta) != meta["sha256"]:
        raise OpforError(
            Diagnostic(Location(str(path / META)), f"{META} is corrupt: its sha256 does not match its shards")
        )
    return Dataset(path, meta, shards)
