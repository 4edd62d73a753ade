"""Play one or two sources on the same seeds and log them into one rerun recording (file or viewer).

The loop is the rollout of :func:`opfor.evaluate.rollout` plus what inspection needs and a step
hook cannot give: the reset state (where the agent stands for its first decision), each episode's
last observation, a replay's checks after each step, and episodes that start at any index (a
dataset's ``--episode K``).
"""

from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import rerun as rr

from opfor.arena import ArenaConfig, KillBoxEnv, load_arena
from opfor.errors import Diagnostic, OpforError
from opfor.evaluate import EpisodeResult
from opfor.inspect.blueprint import Pane, make_blueprint
from opfor.inspect.logger import SOURCE_COLORS, ArenaLogger
from opfor.inspect.sources import Source, common_arena, episode_plan, load_source

APPLICATION_ID = "opfor"
PREFIXES = ("/a", "/b")


@dataclass
class Inspection:
    """What an inspection logged: per source, its prefix, title and episode results; and where it went."""

    out: Path | None
    spawned: bool
    arena: ArenaConfig
    prefixes: list[str] = field(default_factory=list)
    titles: list[str] = field(default_factory=list)
    results: list[list[EpisodeResult]] = field(default_factory=list)


def play(
    source: Source, arena: ArenaConfig, plan: list[tuple[int, int]], logger: ArenaLogger
) -> list[EpisodeResult]:
    """Play ``source`` on every (episode, seed) of ``plan``, logging each decision."""
    env = KillBoxEnv(config=arena)
    read = env.percept_reader.read
    results = []
    for slot, (episode, seed) in enumerate(plan):
        agent = source.agent_for(episode)
        obs, _ = env.reset(seed=seed)
        agent.reset()
        logger.start_episode(env, obs, slot, episode, seed)
        while True:
            action = agent.act(obs, read(obs))
            next_obs, reward, terminated, truncated, info = env.step(action)
            source.check_step(reward, env.last_events)
            logger(env, obs, action, reward)
            obs = next_obs
            if terminated or truncated:
                break
        source.end_episode(env.stats.steps, obs)
        logger.end_episode(env, obs, terminated)
        results.append(EpisodeResult(episode=episode, seed=seed, **info["episode_stats"]))
    return results


def rerun_executable() -> str | None:
    """The ``rerun`` viewer next to this Python (a venv's bin), else on PATH."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


def viewer_problem() -> str | None:
    """Why a native viewer cannot open here (no rerun executable, no display), or None."""
    if rerun_executable() is None:
        return "the rerun viewer is not installed here"
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "there is no display here (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def can_spawn_viewer() -> bool:
    """Whether a native viewer can open here: the rerun executable and, on Linux, a display."""
    return viewer_problem() is None


def default_out(sources: list[str | Path]) -> Path:
    """``NAME.rrd`` (or ``NAME-vs-OTHER.rrd``) in the working directory."""
    return Path("-vs-".join(Path(s).stem for s in sources) + ".rrd")


class _Recording:
    """A recording stream into a file (a temporary name, renamed once whole) and/or a viewer."""

    def __init__(self, title: str, blueprint, out: Path | None, spawn: bool):
        self.out = out
        self.tmp = out.with_name(out.name + ".tmp") if out is not None else None
        self.rec = rr.RecordingStream(APPLICATION_ID)
        self.rec.set_log_time_enabled(False)
        sinks = []
        if spawn:
            problem = viewer_problem()
            if problem is not None:
                raise OpforError(f"--spawn: {problem}", hint="write a file with --out FILE.rrd")
            try:
                rr.spawn(connect=False, executable_path=rerun_executable(), recording=self.rec)
            except Exception as exc:  # another program failing to start is the user's setup, not a bug
                raise OpforError(
                    f"--spawn: cannot start the rerun viewer: {exc}", hint="write a file with --out FILE.rrd"
                ) from None
            sinks.append(rr.GrpcSink())
        if self.tmp is not None:
            self.tmp.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.tmp)))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        self.rec.send_recording_name(title)

    def close(self, ok: bool) -> None:
        """Flush every sink; keep the file only if everything was logged (``ok``)."""
        try:
            self.rec.flush()
            lost = None
        except RuntimeError as exc:  # rerun raises this when the viewer never connected or went away
            lost = exc
        self.rec.disconnect()
        if self.tmp is not None:
            if ok:
                os.replace(self.tmp, self.out)
            else:
                self.tmp.unlink(missing_ok=True)
        if lost is not None and ok:
            kept = f"; {self.out} was written" if self.out is not None else ""
            raise OpforError(f"the rerun viewer did not receive the recording: {lost}{kept}")


def inspect_sources(
    source: str | Path,
    *,
    compare: str | Path | None = None,
    episodes: int = 1,
    episode: int | None = None,
    seed: int | None = None,
    arena: ArenaConfig | str | Path | None = None,
    out: str | Path | None = None,
    spawn: bool = False,
    deterministic: bool = True,
    warnings: list[Diagnostic] | None = None,
) -> Inspection:
    """Log ``source`` (and ``compare`` beside it, on the same seeds) into a rerun recording.

    A source is a behavior file, a policy run dir or a recorded dataset (replayed from episode
    ``episode``). The recording goes to ``out`` (written atomically) and/or a spawned viewer;
    with neither, to a spawned viewer when one can open, else to ``NAME.rrd`` here.
    """
    paths = [source] if compare is None else [source, compare]
    sources = [load_source(p, deterministic=deterministic, seed=seed or 0, warnings=warnings) for p in paths]
    arena_path = str(arena) if isinstance(arena, str | Path) else None
    config = load_arena(arena) if arena_path is not None else arena
    arena_cfg = common_arena(sources, config, arena_path)
    plan = episode_plan(sources, episodes, seed, episode)
    if out is None and not spawn:
        spawn = can_spawn_viewer()
        out = None if spawn else default_out(paths)
    out = Path(out) if out is not None else None
    if out is not None and out.suffix != ".rrd":
        raise OpforError(f"--out {out}: a rerun recording is written as an .rrd file")

    titles = [s.name for s in sources]
    if len(titles) == 2 and titles[0] == titles[1]:
        titles = [f"{t} ({p})" for t, p in zip(titles, paths, strict=True)]
    panes = [
        Pane(prefix, title, bool(s.labels), s.has_action_probs, s.explains)
        for prefix, title, s in zip(PREFIXES, titles, sources, strict=False)
    ]
    recording = _Recording(" vs ".join(titles), make_blueprint(panes, arena_cfg), out, spawn)
    result = Inspection(out=out, spawned=spawn, arena=arena_cfg)
    ok = False
    try:
        for i, (s, pane) in enumerate(zip(sources, panes, strict=True)):
            logger = ArenaLogger(
                recording.rec,
                arena_cfg,
                pane.prefix,
                color=SOURCE_COLORS[i],
                name=pane.title,
                labels=s.labels,
                label=s.label if s.labels else None,
                action_probs=s.action_probs if s.has_action_probs else None,
                why=s.why if s.explains else None,
                percepts=s.percepts if s.explains else None,
            )
            result.prefixes.append(pane.prefix)
            result.titles.append(pane.title)
            result.results.append(play(s, arena_cfg, plan, logger))
        ok = True
    finally:
        recording.close(ok)
    return result
