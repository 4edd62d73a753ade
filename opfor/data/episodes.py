"""Datasets of demonstrations: whole episodes with continuous actions, written as they finish, resumably.

A recording (:mod:`opfor.data.record`) rolls out a behavior whose every episode can be re-made from
its seed, many at a time. Demonstrations come one episode at a time from a demonstrator that may be
a person, so :class:`EpisodeWriter` writes each shard of ``shard_episodes`` episodes the moment it
is whole: Ctrl-C, a closed window or a kill loses at most the shard being played, and ``resume``
carries on from the next episode. The directory is the same dataset format (checksummed shards,
``meta.json``), with ``meta["kind"] == "demonstrations"`` and the columns of
:data:`~opfor.data.store.DEMO_COLUMNS`.
"""

from __future__ import annotations

import hashlib
import shutil
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from opfor.data.record import _finalize, _locked, _scan_shards, _versions
from opfor.data.store import (
    DEMO_COLUMNS,
    DEMONSTRATIONS,
    FORMAT,
    FORMAT_VERSION,
    META,
    SHARDS,
    canonical_json,
    read_meta,
    space_to_json,
    write_json_atomic,
    write_shard,
)
from opfor.errors import Diagnostic, Location, OpforError


def demonstrations_meta(
    *,
    task: dict[str, Any],
    demonstrator: dict[str, Any],
    observation_space: Any,
    action_space: Any,
    action_names: list[str],
    seed: int,
    episodes: int,
    shard_episodes: int,
    command: str,
    behavior: dict[str, Any] | None = None,
    arena: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``meta.json`` of a demonstrations dataset before its first shard."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": DEMONSTRATIONS,
        "status": "recording",
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
        "task": task,
        "demonstrator": {**demonstrator, "sha256": hashlib.sha256(canonical_json(demonstrator)).hexdigest()},
        "behavior": behavior,
        "arena": arena,
        "recording": {
            "seed": seed,
            "episodes": episodes,
            "shard_episodes": shard_episodes,
            "episode_seed": "episode k is reset with opfor.arena.episode_seed(seed, k)",
            "command": command,
        },
        "spaces": {
            "observation": space_to_json(observation_space),
            "action": {**space_to_json(action_space), "names": list(action_names)},
        },
        "columns": {c.name: {"dtype": c.dtype, "per": c.per, "doc": c.doc} for c in DEMO_COLUMNS},
    }


def _identity(meta: dict[str, Any]) -> dict[str, Any]:
    r = meta["recording"]
    return {
        "task": meta["task"]["name"],
        "demonstrator": meta["demonstrator"]["sha256"],
        "seed": r["seed"],
        "shard_episodes": r["shard_episodes"],
        "format_version": meta["format_version"],
    }


def _refuse_mismatch(out: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    if old.get("kind") != DEMONSTRATIONS:
        raise OpforError(
            Diagnostic(
                Location(str(out)), "cannot resume: it holds a recording of a behavior, not demonstrations"
            ),
            hint="record the demonstrations into a new --out",
        )
    a, b = _identity(old), _identity(new)
    why = {
        "task": f"task: recorded on {a['task']}, this command gives {b['task']}",
        "demonstrator": (
            f"demonstrator: recorded by {old['demonstrator'].get('name')}, this command gives "
            f"{new['demonstrator'].get('name')} (or the same one with other settings)"
        ),
        "seed": f"seed: recorded with --seed {a['seed']}, this command gives --seed {b['seed']}",
        "shard_episodes": (
            f"shard size: {a['shard_episodes']} episodes per shard on disk, asked {b['shard_episodes']}"
        ),
        "format_version": (
            f"format: version {a['format_version']} on disk, this opfor writes {b['format_version']}"
        ),
    }
    differ = [why[k] for k in a if a[k] != b[k]]
    if differ:
        raise OpforError(
            [
                Diagnostic(Location(str(out)), f"cannot resume: it was recorded differently; {w}")
                for w in differ
            ],
            hint="resume with the same task, demonstrator and --seed, or record into a new --out",
        )


class EpisodeWriter:
    """Appends whole episodes to a demonstrations dataset; use as a context manager.

    On entry the directory is checked (a dataset there needs ``resume``; anything else there is
    refused), locked, and scanned: :attr:`episodes_done` whole episodes are kept and the caller
    plays episode ``episodes_done`` next. :meth:`add` buffers an episode and writes the shard it
    completes; :meth:`finish` writes the last, shorter shard and marks the dataset complete.
    """

    def __init__(self, out: str | Path, meta: dict[str, Any], resume: bool = False):
        self.out = Path(out)
        self.meta = meta
        self.resume = resume
        self.shard_episodes: int = meta["recording"]["shard_episodes"]
        self.done: dict[int, dict[str, Any]] = {}
        self.pending: list[dict[str, np.ndarray]] = []
        self.notes: list[str] = []
        self.complete = False
        self._lock = None

    @property
    def episodes_done(self) -> int:
        """Whole episodes on disk and buffered: the index of the episode to play next."""
        return sum(d["episodes"] for d in self.done.values()) + len(self.pending)

    def __enter__(self) -> EpisodeWriter:
        out = self.out
        if out.exists() and not out.is_dir():
            raise OpforError(Diagnostic(Location(str(out)), "exists and is not a directory"))
        old = None
        if (out / META).exists():
            if not self.resume:
                raise OpforError(
                    Diagnostic(Location(str(out)), "already holds a dataset"),
                    hint="pass --resume to continue or extend it, or choose another --out",
                )
            old = read_meta(out)
            _refuse_mismatch(out, old, self.meta)
        elif out.exists() and any(p.name != ".lock" for p in out.iterdir()):
            raise OpforError(
                Diagnostic(Location(str(out)), "is not empty and holds no dataset; choose another --out")
            )
        out.mkdir(parents=True, exist_ok=True)
        self._lock = _locked(out)
        self._lock.__enter__()
        try:
            asked = self.meta["recording"]["episodes"]
            if old is not None:
                self.meta["created"] = old["created"]
                if old.get("status") == "complete" and old["counts"]["episodes"] > asked:
                    raise OpforError(
                        Diagnostic(
                            Location(str(out)),
                            f"holds {old['counts']['episodes']} finished episodes; --episodes {asked} "
                            "would shrink it",
                        ),
                        hint="a dataset is never shrunk; record the smaller one into a new --out",
                    )
            write_json_atomic(out / META, self.meta)
            (out / SHARDS).mkdir(exist_ok=True)
            found = _scan_shards(out / SHARDS, self.shard_episodes, self.notes.append, DEMO_COLUMNS)
            # Only an unbroken run of shards from the first one continues the episode count.
            i = 0
            while i in found:
                self.done[i] = found.pop(i)
                i += 1
            for entry in found.values():
                self.notes.append(f"{entry['name']} follows a missing shard; it is recorded again")
                shutil.rmtree(out / SHARDS / entry["name"])
        except BaseException:
            self._lock.__exit__(None, None, None)
            raise
        return self

    def add(self, columns: dict[str, np.ndarray]) -> None:
        """Buffer one whole episode (its step columns and ``final_obs`` of shape ``(1, ...)``)."""
        self.pending.append(columns)
        if len(self.pending) == self.shard_episodes:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        index = len(self.done)
        first = index * self.shard_episodes
        cols: dict[str, np.ndarray] = {}
        for c in DEMO_COLUMNS:
            cols[c.name] = np.concatenate([ep[c.name] for ep in self.pending])
        rows, start = [], 0
        for j, ep in enumerate(self.pending):
            n = len(ep["actions"])
            ret = float(np.sum(ep["rewards"], dtype=np.float64))
            rows.append([first + j, start, start + n, ret, bool(ep["terminated"][-1])])
            start += n
        self.done[index] = write_shard(
            self.out / SHARDS, index, first, cols, rows, replace=True, schema=DEMO_COLUMNS
        )
        self.pending = []

    def finish(self) -> None:
        """Write what is buffered and mark the dataset complete."""
        self._flush()
        if not self.done:
            raise OpforError(Diagnostic(Location(str(self.out)), "no episode was demonstrated"))
        _finalize(self.out, self.meta, self.done, len(self.done), 0.0)
        self.complete = True

    def __exit__(self, *exc: object) -> None:
        if self._lock is not None:
            self._lock.__exit__(None, None, None)
            self._lock = None
