"""Recording: roll an authored behavior out in the arena into a sharded dataset, in parallel, resumably.

Episode ``k`` is always reset with ``episode_seed(seed, k)`` and shard ``i`` always holds the
episodes ``[i*E, (i+1)*E)`` (``E`` = ``shard_episodes``), so which process records a shard, and
when, cannot change a byte of it: the data is the same for any worker count and across resumes.
The dataset is the shortest run of whole episodes 0, 1, ... with at least ``steps`` steps; the
last shard is cut after the episode that reaches it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import multiprocessing as mp
import os
import platform
import queue as queue_mod
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from opfor.arena import ACTIONS, PERCEPT_NAMES, VOCABULARY, ArenaConfig, KillBoxEnv, episode_seed, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.data.analysis import declared_transitions
from opfor.data.store import (
    COLUMNS,
    FORMAT,
    FORMAT_VERSION,
    META,
    SHARD_JSON,
    SHARDS,
    Column,
    Shard,
    check_shard,
    check_test_fraction,
    config_sha256,
    dataset_sha256,
    make_split,
    read_meta,
    return_stats,
    shard_name,
    space_to_json,
    sync_shard,
    write_json_atomic,
    write_shard,
)
from opfor.errors import Diagnostic, Location, OpforError
from opfor.typedconfig import to_plain
from opfor.yamlio import read_text

SHARD_STEPS = 50_000
"""Default shard size in steps (rounded to whole episodes): what an interruption can cost."""

Log = Callable[[str], None]


@dataclass(frozen=True)
class RecordingPlan:
    """Everything a process needs to record any shard of one dataset."""

    behavior_path: str
    behavior_sha256: str
    arena: ArenaConfig
    seed: int
    shard_episodes: int
    shards_dir: str


class ShardRecorder:
    """One process's env, behavior and preallocated buffers; records shards of a plan."""

    def __init__(self, plan: RecordingPlan):
        self.plan = plan
        self.behavior = load_behavior(plan.behavior_path, VOCABULARY)
        if self.behavior.sha256 != plan.behavior_sha256:
            raise OpforError(
                Diagnostic(
                    Location(plan.behavior_path),
                    "the behavior file changed while the recording ran; rerun with --resume to finish "
                    "with the file the dataset was started with, or record a new dataset",
                )
            )
        self.env = KillBoxEnv(config=plan.arena)
        cap = plan.shard_episodes * plan.arena.episode_steps
        dim = self.env.observation_space.shape[0]
        self.buf = {
            c.name: np.empty((cap if c.per == "step" else plan.shard_episodes, dim), c.dtype)
            if c.name in ("obs", "final_obs")
            else np.zeros(cap, c.dtype)
            for c in COLUMNS
        }

    def record(
        self, index: int, on_episode: Callable[[int], None] | None = None, budget: int | None = None
    ) -> dict[str, Any]:
        """Roll out shard ``index``'s episodes and write it atomically; its ``meta.json`` entry.

        With a ``budget`` (the steps the dataset still lacks) the shard ends after the episode
        that reaches it: the dataset's last shard, recorded no longer than needed.
        """
        plan, env, behavior, b = self.plan, self.env, self.behavior, self.buf
        obs_b, act_b, rew_b, lab_b, ev_b = b["obs"], b["actions"], b["rewards"], b["label"], b["events"]
        read, act, step, reset = env.percept_reader.read, behavior.act, env.step, env.reset
        prop = getattr(type(behavior), "label_index", None)
        label_of = prop.fget if isinstance(prop, property) else lambda bh: bh.label_index
        first = index * plan.shard_episodes
        episodes = []
        i = 0
        b["terminated"][:] = False
        b["truncated"][:] = False
        for j, k in enumerate(range(first, first + plan.shard_episodes)):
            obs, _ = reset(seed=episode_seed(plan.seed, k))
            behavior.reset()
            start = i
            # The hot loop: a row copy and four scalar stores per step, nothing allocated.
            while True:
                obs_b[i] = obs
                a = act(read(obs))
                act_b[i] = a
                lab_b[i] = label_of(behavior)
                obs, r, terminated, truncated, _ = step(a)
                rew_b[i] = r
                ev_b[i] = env.last_events
                i += 1
                if terminated or truncated:
                    break
            b["final_obs"][j] = obs
            b["episode"][start:i] = k
            b["step"][start:i] = np.arange(i - start)
            b["terminated"][i - 1] = terminated
            b["truncated"][i - 1] = truncated
            ret = float(np.sum(rew_b[start:i], dtype=np.float64))
            episodes.append([k, start, i, ret, bool(terminated)])
            if on_episode is not None:
                on_episode(i - start)
            if budget is not None and i >= budget:
                break
        cols = {c.name: b[c.name][: (i if c.per == "step" else len(episodes))] for c in COLUMNS}
        # The fsyncs are left to the recorder's _Syncer, off this process's critical path.
        return write_shard(Path(plan.shards_dir), index, first, cols, episodes, sync=False)


# -- worker processes ------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(plan: RecordingPlan, progress: Any, parent: int) -> None:
    # Ctrl-C reaches the whole process group: workers finish the shard they hold, the parent
    # stops handing out new ones.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER.update(plan=plan, progress=progress)
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    # An idle worker blocks on the task queue forever if the recorder is killed (its siblings
    # hold the queue's other end), so a watchdog ends it; a shard left half-written is only a
    # temporary directory that --resume removes.
    while os.getppid() == parent:
        time.sleep(0.25)
    os._exit(3)


def _worker_record(index: int, budget: int | None) -> dict[str, Any]:
    if "recorder" not in _WORKER:
        _WORKER["recorder"] = ShardRecorder(_WORKER["plan"])
    return _WORKER["recorder"].record(index, _WORKER["progress"].put, budget)


# -- planning --------------------------------------------------------------------------------------
def shards_needed(done: dict[int, dict[str, Any]], shard_cap: int, steps: int) -> int:
    """A lower bound on the shards the dataset needs, exact once every one of them is done.

    A shard not yet recorded is counted at its most steps (every episode truncated), so every
    shard below the bound is certainly needed and none is ever recorded in vain.
    """
    total, i = 0, 0
    while total < steps:
        total += done[i]["steps"] if i in done else shard_cap
        i += 1
    return i


def _budget(done: dict[int, dict[str, Any]], index: int, steps: int) -> int | None:
    """The steps shard ``index`` may need to hold, when every shard before it is done; else None."""
    if any(j not in done for j in range(index)):
        return None
    return steps - sum(done[j]["steps"] for j in range(index))


def _check_args(steps: int, episode_steps: int | None, workers: int, test_fraction: float) -> None:
    if steps < 1:
        raise OpforError(f"--steps must be at least 1, got {steps}: a dataset needs at least one step")
    if episode_steps is not None and episode_steps < 1:
        raise OpforError(f"--episode-steps must be at least 1, got {episode_steps}")
    if workers < 1:
        raise OpforError(f"--workers must be at least 1, got {workers}")
    check_test_fraction(test_fraction)


def _resolve_arena(
    arena: str | Path | ArenaConfig | None, episode_steps: int | None
) -> tuple[ArenaConfig, dict[str, Any]]:
    if isinstance(arena, str | Path):
        config, source, text = load_arena(arena), str(arena), read_text(arena, "arena file")
    else:
        config = arena if arena is not None else ArenaConfig()
        source, text = None, None
    if episode_steps is not None:
        config = replace(config, episode_steps=episode_steps)
    plain = to_plain(config)
    if text is None:
        text = yaml.safe_dump({"kind": "arena", **plain}, sort_keys=False)
    info = {
        "source": source,
        "path": str(Path(source).resolve()) if source else None,
        "text": text,
        "text_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "config": plain,
        "sha256": config_sha256(plain),
    }
    return config, info


def _behavior_meta(behavior: Behavior, source: str) -> dict[str, Any]:
    return {
        "source": source,
        "path": str(Path(source).resolve()),
        "name": behavior.name,
        "kind": behavior.kind,
        "text": behavior.text,
        "sha256": behavior.sha256,
        "labels": list(behavior.labels),
        "transitions": declared_transitions(behavior),
    }


def _versions() -> dict[str, str]:
    import gymnasium
    import pymunk

    from opfor import __version__

    return {
        "opfor": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
        "pymunk": pymunk.version,
    }


def _identity(meta: dict[str, Any]) -> dict[str, Any]:
    r = meta["recording"]
    return {
        "behavior": meta["behavior"]["sha256"],
        "arena": meta["arena"]["sha256"],
        "seed": r["seed"],
        "shard_episodes": r["shard_episodes"],
        "format_version": meta["format_version"],
    }


def _refuse_mismatch(out: Path, old: dict[str, Any], new: dict[str, Any]) -> None:
    a, b = _identity(old), _identity(new)
    if a == b:
        return
    why = []
    if a["behavior"] != b["behavior"]:
        why.append(
            f"behavior: the dataset was recorded from {old['behavior']['source']} "
            f"(sha256 {a['behavior'][:12]}), this command gives {new['behavior']['source']} "
            f"(sha256 {b['behavior'][:12]})"
        )
    if a["arena"] != b["arena"]:
        oc, nc = old["arena"]["config"], new["arena"]["config"]
        diff = [k for k in nc if oc.get(k) != nc[k]]
        why.append(
            f"arena: recorded with {old['arena']['source'] or 'the built-in kill-box'}, this command gives "
            f"{new['arena']['source'] or 'the built-in kill-box'} (differs in: {', '.join(diff)})"
        )
    if a["seed"] != b["seed"]:
        why.append(f"seed: recorded with --seed {a['seed']}, this command gives --seed {b['seed']}")
    if a["shard_episodes"] != b["shard_episodes"]:
        why.append(
            f"shard size: recorded with {a['shard_episodes']} episodes per shard, asked {b['shard_episodes']}"
        )
    if a["format_version"] != b["format_version"]:
        why.append(f"format: version {a['format_version']} on disk, this opfor writes {b['format_version']}")
    raise OpforError(
        [Diagnostic(Location(str(out)), f"cannot resume: it was recorded differently; {w}") for w in why],
        hint="resume with the same behavior, arena, --episode-steps and --seed, or record into a new --out",
    )


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    with open(out / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OpforError(
                Diagnostic(Location(str(out)), "another opfor record is writing this dataset right now")
            ) from None
        yield


def _scan_shards(
    shards_dir: Path, shard_episodes: int, log: Log, schema: tuple[Column, ...] = COLUMNS
) -> dict[int, dict[str, Any]]:
    """The whole, valid shards already on disk; leftovers, damaged and trimmed shards are removed."""
    done: dict[int, dict[str, Any]] = {}
    if not shards_dir.is_dir():
        return done
    for d in sorted(shards_dir.iterdir()):
        if d.name.startswith((".tmp-", ".old-")):
            shutil.rmtree(d)  # a shard that was being written when the recording stopped
            continue
        if not d.name.startswith("shard-"):
            continue
        try:
            info = check_shard(d, schema=schema)
        except OpforError as exc:
            log(f"{exc.diagnostics[0]}; re-recording it")
            shutil.rmtree(d)
            continue
        index = int(d.name.removeprefix("shard-"))
        if info["first_episode"] != index * shard_episodes or len(info["episodes"]) != shard_episodes:
            shutil.rmtree(d)  # the cut last shard of a finished recording that is now extended
            continue
        done[index] = {
            "name": d.name,
            "first_episode": info["first_episode"],
            "episodes": len(info["episodes"]),
            "steps": info["steps"],
            "sha256": hashlib.sha256((d / SHARD_JSON).read_bytes()).hexdigest(),
        }
    return done


def _complete_already(out: Path, old: dict[str, Any], steps: int) -> bool:
    """True when a finished dataset of exactly this size is intact (nothing to do)."""
    if old.get("status") != "complete":
        return False
    recorded = old["recording"]["steps"]
    if steps < recorded:
        raise OpforError(
            Diagnostic(
                Location(str(out)),
                f"holds a finished recording of {recorded} steps; --steps {steps} would shrink it",
            ),
            hint="a dataset is never shrunk; record the smaller one into a new --out",
        )
    if steps > recorded:
        return False
    try:
        for entry in old["shards"]:
            check_shard(out / SHARDS / entry["name"], entry["sha256"])
    except OpforError:
        return False
    return True


# -- progress --------------------------------------------------------------------------------------
class _Progress:
    """A rich progress bar of steps with steps/s and ETA on stderr, or nothing."""

    def __init__(self, enabled: bool, total: int, done: int, title: str):
        self.bar = None
        self.console = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.text import Text

        class Rate(ProgressColumn):
            def render(self, task) -> Text:
                speed = task.finished_speed or task.speed
                return Text(f"{speed:,.0f} steps/s" if speed else "- steps/s", style="progress.data.speed")

        self.console = Console(stderr=True)
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            Rate(),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=self.console,
            speed_estimate_period=10.0,
        )
        self.task = self.bar.add_task(title, total=total, completed=min(done, total))
        self.total = total
        self.count = done

    def finish(self, done: int) -> None:
        """Show ``done`` steps (workers' last counts may still be in flight when the results are in)."""
        if self.bar is not None:
            self.advance(done - self.count)

    def advance(self, n: int) -> None:
        """Count ``n`` more recorded steps."""
        if self.bar is not None:
            n = min(n, self.total - self.count)
            self.count += n
            self.bar.advance(self.task, n)

    def log(self, text: str) -> None:
        """A note above the bar (or nowhere when the bar is off)."""
        if self.console is not None:
            self.console.print(text, markup=False, highlight=False)

    def __enter__(self) -> _Progress:
        if self.bar is not None:
            self.bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()


# -- running ---------------------------------------------------------------------------------------
class _Syncer:
    """fsyncs finished shards on a thread of the recorder while the rollouts go on.

    Workers write their shards without waiting for the disk (on the development machine an
    fsync of a 50k-step shard waited ~0.3 s, a tenth of the shard's rollout), and the recorder
    syncs each one as it comes in; after :meth:`stop`, :func:`record_dataset` syncs every shard
    of the dataset again (cheap when already on disk, and where a failure is reported) before
    ``meta.json`` calls it complete.
    """

    def __init__(self, shards_dir: Path):
        self.shards_dir = shards_dir
        self.queue: queue_mod.Queue[str | None] = queue_mod.Queue()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while (name := self.queue.get()) is not None:
            with contextlib.suppress(OSError):  # the final pass syncs it again and reports
                sync_shard(self.shards_dir / name)

    def add(self, entry: dict[str, Any]) -> None:
        """Sync this finished shard soon."""
        self.queue.put(entry["name"])

    def stop(self) -> None:
        """Wait for the queued syncs to end."""
        self.queue.put(None)
        self.thread.join()


def _record_inline(plan: RecordingPlan, done: dict, steps: int, bar: _Progress, syncer: _Syncer) -> list[int]:
    recorder = None
    cap = plan.shard_episodes * plan.arena.episode_steps
    recorded = []
    while missing := [i for i in range(shards_needed(done, cap, steps)) if i not in done]:
        recorder = recorder or ShardRecorder(plan)
        for i in missing:
            done[i] = recorder.record(i, bar.advance, _budget(done, i, steps))
            syncer.add(done[i])
            recorded.append(i)
    return recorded


def _record_parallel(
    plan: RecordingPlan, done: dict, steps: int, workers: int, bar: _Progress, syncer: _Syncer
) -> list[int]:
    ctx = mp.get_context("spawn")  # fork would copy numba's and rich's threads into the children
    progress = ctx.Queue()
    cap = plan.shard_episodes * plan.arena.episode_steps
    inflight: dict[Future, int] = {}
    recorded = []
    pool = ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_worker_init, initargs=(plan, progress, os.getpid())
    )
    try:
        while True:
            # At most one shard per worker is handed out, so that a shard is given its budget
            # (and the last one ends on time) whenever the shards before it are done.
            running = set(inflight.values())
            for i in range(shards_needed(done, cap, steps)):
                if len(inflight) >= workers:
                    break
                if i not in done and i not in running:
                    inflight[pool.submit(_worker_record, i, _budget(done, i, steps))] = i
            if not inflight:
                return recorded
            finished, _ = wait(inflight, timeout=0.2, return_when=FIRST_COMPLETED)
            try:
                while True:
                    bar.advance(progress.get_nowait())
            except queue_mod.Empty:
                pass
            for f in finished:
                i = inflight.pop(f)
                done[i] = f.result()
                syncer.add(done[i])
                recorded.append(i)
    except BrokenProcessPool:
        raise OpforError(
            f"a recording worker died (killed, or out of memory) while recording; the {len(done)} shards "
            "finished so far are kept",
            hint="rerun the same command with --resume to record the rest",
        ) from None
    except KeyboardInterrupt:
        bar.log("interrupted: the workers finish the shards they are recording, then stop")
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _trim_last(shards_dir: Path, done: dict[int, dict[str, Any]], need: int, steps: int) -> None:
    """Cut the last shard after the episode that brings the dataset to ``steps`` steps."""
    last = need - 1
    before = sum(done[i]["steps"] for i in range(last))
    info = check_shard(shards_dir / shard_name(last), done[last]["sha256"], verify=False)
    lengths = [e[2] - e[1] for e in info["episodes"]]
    keep = int(np.searchsorted(before + np.cumsum(lengths), steps)) + 1
    if keep == len(lengths):
        return
    shard = Shard(last, shards_dir / shard_name(last), info)
    rows = info["episodes"][keep - 1][2]
    cols = {c.name: getattr(shard, c.name)[: (rows if c.per == "step" else keep)] for c in COLUMNS}
    done[last] = write_shard(
        shards_dir, last, info["first_episode"], cols, info["episodes"][:keep], replace=True
    )


def _finalize(out: Path, meta: dict[str, Any], done: dict, need: int, test_fraction: float) -> None:
    shards = [done[i] for i in range(need)]
    episodes = []
    for entry in shards:
        episodes += json.loads((out / SHARDS / entry["name"] / SHARD_JSON).read_bytes())["episodes"]
    lengths = [e[2] - e[1] for e in episodes]
    meta["shards"] = shards
    meta["counts"] = {
        "steps": sum(lengths),
        "episodes": len(episodes),
        "shards": len(shards),
        "terminated": sum(1 for e in episodes if e[4]),
        "truncated": sum(1 for e in episodes if not e[4]),
        "mean_episode_length": sum(lengths) / len(lengths),
    }
    meta["returns"] = return_stats(e[3] for e in episodes)
    seed = meta["recording"]["seed"]
    meta["split"] = {
        "test_fraction": test_fraction,
        "seed": seed,
        "test_episodes": make_split(len(episodes), test_fraction, seed),
    }
    meta["sha256"] = dataset_sha256(meta)
    meta["status"] = "complete"
    meta["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
    write_json_atomic(out / META, meta)


def record_dataset(
    behavior: str | Path,
    out: str | Path,
    *,
    arena: str | Path | ArenaConfig | None = None,
    steps: int = 1_000_000,
    episode_steps: int | None = None,
    workers: int = 1,
    seed: int = 0,
    resume: bool = False,
    progress: bool = True,
    test_fraction: float = 0.1,
    shard_episodes: int | None = None,
) -> Path:
    """Record ``behavior`` in the arena into the dataset directory ``out``; returns its path.

    ``episode_steps`` overrides the arena's episode length; ``shard_episodes`` the shard size
    (default: about :data:`SHARD_STEPS` steps of whole episodes). With ``resume`` an interrupted
    or smaller recording of the same behavior, arena and seed is continued (damaged shards are
    re-recorded); anything else in ``out`` is refused.
    """
    _check_args(steps, episode_steps, workers, test_fraction)
    if shard_episodes is not None and shard_episodes < 1:
        raise OpforError(f"--shard-episodes must be at least 1, got {shard_episodes}")
    started = time.perf_counter()
    source = str(behavior)
    compiled = load_behavior(source, VOCABULARY)
    config, arena_meta = _resolve_arena(arena, episode_steps)
    E = shard_episodes or max(1, math.ceil(SHARD_STEPS / config.episode_steps))
    env = KillBoxEnv(config=config)
    out = Path(out)
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "status": "recording",
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "versions": _versions(),
        "behavior": _behavior_meta(compiled, source),
        "arena": arena_meta,
        "recording": {
            "seed": seed,
            "steps": steps,
            "episode_steps": config.episode_steps,
            "shard_episodes": E,
            "episode_seed": "episode k is reset with opfor.arena.episode_seed(seed, k)",
        },
        "spaces": {
            "observation": space_to_json(env.observation_space),
            "action": {**space_to_json(env.action_space), "names": list(ACTIONS)},
        },
        "percepts": list(PERCEPT_NAMES),
        "columns": {c.name: {"dtype": c.dtype, "per": c.per, "doc": c.doc} for c in COLUMNS},
    }
    if out.exists() and not out.is_dir():
        raise OpforError(Diagnostic(Location(str(out)), "exists and is not a directory"))
    old = None
    if (out / META).exists():
        if not resume:
            raise OpforError(
                Diagnostic(Location(str(out)), "already holds a dataset"),
                hint="pass --resume to continue or extend it, or choose another --out",
            )
        old = read_meta(out)
        if old.get("dagger"):  # opfor clone --dagger added rounds the recorder would drop
            raise OpforError(
                Diagnostic(Location(str(out)), "holds DAgger rounds; a dataset with rounds is not extended"),
                hint="record into another --out",
            )
        _refuse_mismatch(out, old, meta)
    elif out.exists() and any(p.name != ".lock" for p in out.iterdir()):
        raise OpforError(
            Diagnostic(Location(str(out)), "is not empty and holds no dataset; choose another --out")
        )
    out.mkdir(parents=True, exist_ok=True)
    plan = RecordingPlan(str(Path(source).resolve()), compiled.sha256, config, seed, E, str(out / SHARDS))
    with _locked(out):
        notes: list[str] = []
        if old is not None and _complete_already(out, old, steps):
            if progress:
                from rich.console import Console

                Console(stderr=True).print(f"{out}: already complete ({old['counts']['steps']} steps)")
            return out
        if old is not None:
            meta["created"] = old["created"]
        write_json_atomic(out / META, meta)
        shards_dir = out / SHARDS
        shards_dir.mkdir(exist_ok=True)
        done = _scan_shards(shards_dir, E, notes.append)
        already = sum(d["steps"] for d in done.values())
        syncer = _Syncer(shards_dir)
        try:
            with _Progress(progress, steps, already, f"recording {compiled.name}") as bar:
                for note in notes:
                    bar.log(note)
                first_batch = shards_needed(done, E * config.episode_steps, steps) - len(done)
                if min(workers, first_batch) <= 1:  # a pool would cost more to start than it saves
                    recorded = _record_inline(plan, done, steps, bar, syncer)
                else:
                    recorded = _record_parallel(plan, done, steps, workers, bar, syncer)
                bar.finish(sum(d["steps"] for d in done.values()))
        finally:
            syncer.stop()
        recorded_steps = sum(done[i]["steps"] for i in recorded)
        need = shards_needed(done, E * config.episode_steps, steps)
        for i in [i for i in done if i >= need]:
            shutil.rmtree(shards_dir / shard_name(i))  # recorded for a larger --steps that was given up
            del done[i]
        _trim_last(shards_dir, done, need, steps)
        for i in range(need):
            sync_shard(shards_dir / done[i]["name"])
        wall = time.perf_counter() - started
        meta["timing"] = {
            "wall_s": round(wall, 3),
            "workers": workers,
            "shards_recorded": len(recorded),
            "steps_recorded": recorded_steps,
            "steps_per_s": round(recorded_steps / wall, 1),
        }
        _finalize(out, meta, done, need, test_fraction)
    return out
