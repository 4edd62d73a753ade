"""``opfor watch``: validate and replay a behavior every time it is saved, into one rerun viewer.

The loop an author edits in: each save of the behavior file (or of a file it includes, or of the
arena) is validated; a valid version is played on the same seeds as the last one and logged
under ``/v<N>`` of one recording, so the viewer shows the new version beside the previous one,
step for step; a broken save prints its located errors and the loop waits for the next save.
The recording is served over gRPC with rerun's web viewer on localhost (a headless machine
needs only a browser, local or through an SSH tunnel), or streamed to a spawned native viewer,
and can be saved to an ``.rrd`` as well.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO

import rerun as rr

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.behavior.explain import stuck_warning
from opfor.errors import Diagnostic, OpforError
from opfor.evaluate import EpisodeResult, summarize
from opfor.inspect.blueprint import Pane, make_blueprint
from opfor.inspect.logger import SOURCE_COLORS, ArenaLogger
from opfor.inspect.session import APPLICATION_ID, play, rerun_executable, viewer_problem
from opfor.inspect.sources import BehaviorSource, episode_plan


@dataclass
class Version:
    """One valid save of the behavior, as played and logged."""

    number: int
    prefix: str
    title: str
    results: list[EpisodeResult]

    @property
    def mean(self) -> float:
        """Mean return of its episodes."""
        return summarize(self.results)["mean"]


@dataclass
class Watch:
    """Watches ``path``; :meth:`poll` plays a new version when the files changed, :meth:`run` loops.

    ``serve`` hosts the recording over gRPC (``grpc_port``) and rerun's web viewer over HTTP
    (``web_port``) on localhost; ``spawn`` streams it to a native viewer instead; ``save`` writes
    it to an ``.rrd`` too. Messages go to ``out`` and errors to ``err``.
    """

    path: Path
    seed: int = 0
    episodes: int = 1
    arena_path: Path | None = None
    serve: bool = True
    web_port: int = 9090
    grpc_port: int = 9876
    spawn: bool = False
    save: Path | None = None
    out: IO[str] = field(default_factory=lambda: sys.stdout)
    err: IO[str] = field(default_factory=lambda: sys.stderr)
    versions: list[Version] = field(default_factory=list)
    errors: int = 0  # broken saves seen
    url: str | None = None

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self._signature: tuple | None = None
        self._files: list[Path] = [self.path] + ([Path(self.arena_path)] if self.arena_path else [])
        self.rec = rr.RecordingStream(APPLICATION_ID)
        self.rec.set_log_time_enabled(False)
        sinks: list = []
        try:
            if self.spawn:
                if (problem := viewer_problem()) is not None:
                    raise OpforError(
                        f"--spawn: {problem}", hint="leave out --spawn: the web viewer needs no display"
                    )
                rr.spawn(connect=False, executable_path=rerun_executable(), recording=self.rec)
                sinks.append(rr.GrpcSink())
            elif self.serve:
                sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=self.grpc_port))
            if self.save is not None:
                self.save = Path(self.save)
                if self.save.suffix != ".rrd":
                    raise OpforError(f"--save {self.save}: a rerun recording is written as an .rrd file")
                self.save.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(self.save)))
            self.rec.set_sinks(*sinks)
            if self.serve and not self.spawn:
                grpc = f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"
                rr.serve_web_viewer(web_port=self.web_port, open_browser=False, connect_to=grpc)
                self.url = f"http://localhost:{self.web_port}/?url={urllib.parse.quote(grpc, safe='')}"
        except OpforError:
            raise
        except Exception as exc:  # a port in use, a viewer that does not start: the user's setup
            raise OpforError(
                f"cannot start the rerun viewer: {exc}",
                hint="choose other ports with --web-port and --grpc-port, or save to a file with --save",
            ) from None
        self.rec.send_recording_name(f"watching {self.path}")

    # -- one poll ---------------------------------------------------------------------------------
    def _stat(self) -> tuple:
        def one(p: Path) -> tuple:
            try:
                st = p.stat()
                return (str(p), st.st_mtime_ns, st.st_size)
            except OSError:
                return (str(p), None, None)

        return tuple(one(p) for p in self._files)

    def changed(self) -> bool:
        """Whether any watched file changed since the last poll (waiting for a save to settle)."""
        sig = self._stat()
        if sig == self._signature:
            return False
        for _ in range(10):  # an editor may write a file in several steps: wait until it holds still
            time.sleep(0.05)
            again = self._stat()
            if again == sig:
                break
            sig = again
        self._signature = sig
        return True

    def poll(self) -> Version | None:
        """Validate and play the behavior if its files changed; the new version, or None."""
        if not self.changed():
            return None
        stamp = datetime.now().strftime("%H:%M:%S")
        try:
            behavior, arena, warnings = self._load()
        except OpforError as exc:
            self.errors += 1
            for d in exc.diagnostics:
                print(d, file=self.err)
            print(f"{stamp} {self.path}: not played (fix it and save again; still watching)", file=self.err)
            self.err.flush()
            return None
        for w in warnings:
            print(w, file=self.err)
        version = self._play(behavior, arena, stamp)
        last = self.versions[-2] if len(self.versions) > 1 else None
        change = f", {version.mean - last.mean:+.2f} from v{last.number}" if last else ""
        n = len(version.results)
        print(
            f"{stamp} v{version.number}: {behavior.name}, mean return {version.mean:.2f} over "
            f"{n} episode{'s' if n != 1 else ''} of seed {self.seed}{change}",
            file=self.out,
        )
        self.out.flush()
        return version

    def _load(self) -> tuple[Behavior, ArenaConfig, list[Diagnostic]]:
        from opfor.retention.rules import load_rules

        warnings: list[Diagnostic] = []
        behavior = load_behavior(self.path, VOCABULARY, warnings)
        load_rules(behavior)  # a broken rule is a broken save too
        arena = load_arena(self.arena_path) if self.arena_path else ArenaConfig()
        # Watch what this version is made of: included trees and rules files too.
        included = [Path(p) for p in getattr(behavior, "sources", {})] + [
            Path(p) for p, _ in behavior.rule_files
        ]
        files = list(
            dict.fromkeys([self.path, *included] + ([Path(self.arena_path)] if self.arena_path else []))
        )
        if files != self._files:
            self._files = files
            self._signature = self._stat()
        return behavior, arena, warnings

    def _play(self, behavior: Behavior, arena: ArenaConfig, stamp: str) -> Version:
        number = len(self.versions) + 1
        source = BehaviorSource(behavior, self.path)
        prefix = f"/v{number}"
        title = f"v{number} ({stamp})"
        logger = ArenaLogger(
            self.rec,
            arena,
            prefix,
            color=SOURCE_COLORS[(number - 1) % 2],
            name=title,
            labels=source.labels,
            label=source.label,
            why=source.why,
            percepts=source.percepts,
        )
        results = play(source, arena, episode_plan([source], self.episodes, self.seed, None), logger)
        if (stuck := stuck_warning(behavior, source.explainer.tally.decisions)) is not None:
            print(stuck, file=self.err)
        version = Version(number, prefix, title, results)
        self.versions.append(version)
        # The last two versions side by side, on the same steps of the same seeds.
        panes = [Pane(v.prefix, v.title, True, False, True) for v in self.versions[-2:]]
        self.rec.send_blueprint(make_blueprint(panes, arena), make_active=True)
        self.rec.flush()
        return version

    # -- the loop -----------------------------------------------------------------------------------
    def run(
        self,
        stop: threading.Event | None = None,
        interval: float = 0.5,
        on_poll: Callable[[Watch], None] | None = None,
    ) -> None:
        """Poll every ``interval`` seconds until ``stop`` is set (or Ctrl-C)."""
        stop = stop or threading.Event()
        while not stop.is_set():
            self.poll()
            if on_poll is not None:
                on_poll(self)
            stop.wait(interval)

    def close(self) -> None:
        """Flush and disconnect every sink (the served viewer stops with the process)."""
        with contextlib.suppress(RuntimeError):  # a viewer that went away: nothing more to send it
            self.rec.flush()
        self.rec.disconnect()
