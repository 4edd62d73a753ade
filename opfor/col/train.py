"""``opfor col train``: one method on one task, from demonstrations, into a resumable run directory.

A run directory holds:

- ``run.json``: what made it (task, method, every resolved setting, the demonstrations, seeds,
  versions) and, once finished, the final evaluation;
- ``evaluations.csv``: one row per evaluation point (environment steps, updates, wall seconds,
  mean/std/min/max return over the same seeded episodes every time); the row at step 0 is the
  pre-trained policy;
- ``episode_returns.csv``: the same points, each evaluation episode's return (``steps`` and one
  column per episode, in the order of their reset seeds), so a run scored on more episodes can be
  read on its first ones too;
- ``pretrained.zip`` and ``policy.zip``: SB3 saves (``CoL.load``, and ``TD3.load`` for the
  deterministic-actor methods, read them); ``tb/``: TensorBoard logs;
- ``checkpoint/``: the model, both memories and the counters at the last evaluation point, from
  which ``--resume`` continues (written atomically; Ctrl-C loses at most one evaluation period).

Evaluation episode ``k`` of a run seeded ``S`` is reset with :func:`eval_seed` ``(S, k)``, a
stream no training run, recording or tuning run of another seed uses.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from opfor.col.methods import ACTIVATIONS, Method, algorithm_class, method_settings, resolve_method
from opfor.col.tasks import make_task_env, resolve_task
from opfor.errors import OpforError

EVAL_COLUMNS = [
    "steps",
    "updates",
    "seconds",
    "mean_return",
    "std_return",
    "min_return",
    "max_return",
    "episodes",
]


EVAL_LOCKSTEP = 20  # evaluation episodes played side by side, one batched forward per step


def eval_seed(seed: int, episode: int) -> int:
    """The reset seed of evaluation episode ``episode`` of a run seeded ``seed``."""
    return int(np.random.SeedSequence([seed, episode, 0xC0]).generate_state(1)[0])


def evaluate(model, envs: gym.Env | list[gym.Env], seeds: list[int]) -> np.ndarray:
    """Episode returns of the model's deterministic policy, one episode per reset seed.

    With several environments, ``len(envs)`` episodes run in lockstep and the policy acts for all
    of them in one batched ``predict`` per step (SB3's per-call overhead is most of a step here).
    A batched forward can differ from a one-row one in the last float bit, so a run always plays
    its episodes in the same lockstep (:data:`EVAL_LOCKSTEP`) to stay reproducible.
    """
    envs = envs if isinstance(envs, list) else [envs]
    returns = np.zeros(len(seeds))
    for start in range(0, len(seeds), len(envs)):
        chunk = list(range(start, min(start + len(envs), len(seeds))))
        obs = {i: env.reset(seed=seeds[i])[0] for i, env in zip(chunk, envs, strict=False)}
        live = dict(zip(chunk, envs, strict=False))
        while live:
            ids = list(live)
            actions, _ = model.predict(np.stack([obs[i] for i in ids]), deterministic=True)
            for i, action in zip(ids, actions, strict=True):
                obs[i], reward, terminated, truncated, _ = live[i].step(action)
                returns[i] += float(reward)
                if terminated or truncated:
                    del live[i]
    return returns


def _atomic_bytes(path: Path, write: Callable[[io.BufferedWriter], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_json(path: Path, data: Any) -> None:
    """JSON through a temporary file and a rename."""
    _atomic_bytes(path, lambda f: f.write(json.dumps(data, indent=1).encode()))


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """``evaluations.csv`` rewritten atomically."""
    text = io.StringIO()
    w = csv.DictWriter(text, EVAL_COLUMNS)
    w.writeheader()
    w.writerows(rows)
    _atomic_bytes(path, lambda f: f.write(text.getvalue().encode()))


def write_episode_returns(path: Path, rows: list[dict[str, Any]], returns: list[list[float]]) -> None:
    """``episode_returns.csv`` rewritten atomically: each point's steps and its episodes' returns."""
    text = io.StringIO()
    w = csv.writer(text)
    w.writerow(["steps", *(f"episode_{k}" for k in range(len(returns[0]) if returns else 0))])
    w.writerows([row["steps"], *(round(r, 3) for r in rets)] for row, rets in zip(rows, returns, strict=True))
    _atomic_bytes(path, lambda f: f.write(text.getvalue().encode()))


def read_episode_returns(path: Path) -> dict[int, np.ndarray]:
    """Each evaluation point's episode returns from ``episode_returns.csv``, by environment steps."""
    with open(path) as f:
        lines = list(csv.reader(f))[1:]
    return {int(line[0]): np.array([float(v) for v in line[1:]]) for line in lines}


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The evaluation rows of ``evaluations.csv`` (numbers as numbers)."""
    with open(path) as f:
        return [
            {k: (int(v) if k in ("steps", "updates", "episodes") else float(v)) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def save_model(model, path: Path) -> None:
    """An SB3 save through a temporary file and a rename."""
    buf = io.BytesIO()
    model.save(buf)
    _atomic_bytes(path, lambda f: f.write(buf.getvalue()))


def policy_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """``net_arch``/``activation`` settings as SB3 policy keyword arguments."""
    out: dict[str, Any] = {}
    if "net_arch" in settings:
        out["net_arch"] = list(settings.pop("net_arch"))
    if "activation" in settings:
        act = settings.pop("activation")
        out["activation_fn"] = {"elu": th.nn.ELU, "relu": th.nn.ReLU, "tanh": th.nn.Tanh}[act]
        assert act in ACTIVATIONS
    return out


def make_model(
    method: Method,
    env: gym.Env,
    demos,
    seed: int,
    overrides: dict[str, Any] | None = None,
    tensorboard_log: str | None = None,
    paper: bool = False,
    task: str | None = None,
):
    """The method's SB3 model on ``env``, its expert memory holding ``demos``, with ``task``'s defaults."""
    settings = method_settings(method, overrides, paper, task)
    kwargs = policy_kwargs(settings)
    cls = algorithm_class(method.algorithm)
    if kwargs:
        settings["policy_kwargs"] = kwargs
    return cls(
        "MlpPolicy",
        env,
        demos if method.uses_demos else None,
        seed=seed,
        tensorboard_log=tensorboard_log,
        **settings,
    )


@dataclass
class Evaluator:
    """Scores the model on the run's fixed evaluation episodes and keeps ``evaluations.csv``."""

    envs: list[gym.Env]
    seeds: list[int]
    path: Path
    rows: list[dict[str, Any]]
    started: float  # perf_counter at the run's start, less the seconds of earlier sessions
    returns: list[list[float]] | None  # each row's episode returns (None: a run from before the file)

    def __call__(self, model) -> dict[str, Any]:
        """Evaluate now; append and write the row."""
        returns = evaluate(model, self.envs, self.seeds)
        row = {
            "steps": int(model.num_timesteps),
            "updates": int(getattr(model, "_n_updates", 0)),
            "seconds": round(time.perf_counter() - self.started, 2),
            "mean_return": round(float(returns.mean()), 3),
            "std_return": round(float(returns.std()), 3),
            "min_return": round(float(returns.min()), 3),
            "max_return": round(float(returns.max()), 3),
            "episodes": len(returns),
        }
        self.rows.append(row)
        write_rows(self.path, self.rows)
        if self.returns is not None:
            self.returns.append(returns.tolist())
            write_episode_returns(self.path.with_name("episode_returns.csv"), self.rows, self.returns)
        return row


class TrainCallback(BaseCallback):
    """Evaluation points, checkpoints and the progress display of a training run."""

    def __init__(self, run: Path, evaluator: Evaluator, eval_every: int, show: Callable[[str], None], bar):
        super().__init__()
        self.run, self.evaluator, self.eval_every = run, evaluator, eval_every
        self.show, self.bar = show, bar
        self.next_eval = 0

    def _evaluate(self) -> None:
        row = self.evaluator(self.model)
        self.show(
            f"step {row['steps']:>9,}  updates {row['updates']:>9,}  return {row['mean_return']:8.2f} "
            f"± {row['std_return']:6.2f}  (min {row['min_return']:.1f}, max {row['max_return']:.1f})  "
            f"{row['seconds']:.0f} s"
        )
        save_checkpoint(self.model, self.run / "checkpoint", self.evaluator)

    def _on_training_start(self) -> None:
        done = [r["steps"] for r in self.evaluator.rows]
        if not done:
            if getattr(self.model, "pretrained_updates", 0):
                save_model(self.model, self.run / "pretrained.zip")
            self._evaluate()
        last = done[-1] if done else 0
        self.next_eval = (last // self.eval_every + 1) * self.eval_every

    def _on_step(self) -> bool:
        n = self.model.num_timesteps
        if self.bar is not None:
            self.bar(n, getattr(self.model, "_n_updates", 0))
        if n >= self.next_eval:
            self._evaluate()
            self.next_eval += self.eval_every
        return True


def save_checkpoint(model, folder: Path, evaluator: Evaluator) -> None:
    """Model, memories and counters, each file written atomically, the state file last."""
    folder.mkdir(exist_ok=True)
    save_model(model, folder / "model.zip")
    table = getattr(model, "table", None)
    if table is not None:
        buf = io.BytesIO()
        np.savez(buf, **table.state())
        _atomic_bytes(folder / "memory.npz", lambda f: f.write(buf.getvalue()))
    write_json(
        folder / "state.json",
        {
            "steps": int(model.num_timesteps),
            "updates": int(getattr(model, "_n_updates", 0)),
            "pretrained_updates": int(getattr(model, "pretrained_updates", 0)),
            "evaluations": len(evaluator.rows),
            "seconds": round(time.perf_counter() - evaluator.started, 2),
        },
    )


def _versions() -> dict[str, str]:
    import stable_baselines3

    from opfor import __version__

    return {
        "opfor": __version__,
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gym.__version__,
        "python": platform.python_version(),
    }


def _demos_summary(demos) -> dict[str, Any] | None:
    if demos is None:
        return None
    returns = demos.episode_returns()
    return {
        "source": str(demos.source),
        "steps": len(demos),
        "episodes": len(returns),
        "mean_return": round(float(np.mean(returns)), 3),
        "std_return": round(float(np.std(returns)), 3),
    }


def _jsonable(settings: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (v if isinstance(v, int | float | str | bool | list | type(None)) else str(v))
        for k, v in settings.items()
    }


def _check_same_arena(demos: Path, env: gym.Env) -> None:
    """Kill-box demonstrations must come from the arena the run trains in."""
    from opfor.col.demos import _arena_meta

    here = _arena_meta(env)
    if here is None or not (demos / "meta.json").is_file():
        return
    recorded = (json.loads((demos / "meta.json").read_text()).get("arena") or {}).get("sha256")
    if recorded is not None and recorded != here["sha256"]:
        raise OpforError(
            f"{demos}: its demonstrations were recorded in another arena than this run's; "
            "give the --arena they were recorded with"
        )


def _check_budget(steps: int, eval_every: int, eval_episodes: int) -> None:
    if steps < 1:
        raise OpforError(f"--steps must be at least 1, got {steps}")
    if eval_every < 1:
        raise OpforError(f"--eval-every must be at least 1, got {eval_every}")
    if eval_episodes < 1:
        raise OpforError(f"--eval-episodes must be at least 1, got {eval_episodes}")


def train_run(
    task: str,
    method: str,
    out: str | Path,
    *,
    demos=None,
    steps: int = 200_000,
    seed: int = 0,
    eval_every: int = 10_000,
    eval_episodes: int = 20,
    overrides: dict[str, Any] | None = None,
    intervener=None,
    intervene: str | None = None,
    paper: bool = False,
    arena: str | None = None,
    resume: bool = False,
    progress: bool = True,
    print_lines: bool = True,
) -> Path:
    """Train ``method`` on ``task`` for ``steps`` environment steps into the run dir ``out``; returns it.

    ``demos`` is a demonstrations directory or Minari id, or already loaded
    :class:`~opfor.col.demos.Demonstrations`; ``intervener`` (or the one named ``intervene``:
    ``keyboard``, ``lander-tilt[:RADIANS]``) may take over any step; ``paper`` runs
    the paper's values where opfor's defaults depart from them (:data:`~opfor.col.methods.DEVIATIONS`);
    ``arena`` is an arena YAML of killbox-continuous (it must be the demonstrations' arena).
    """
    _check_budget(steps, eval_every, eval_episodes)
    th.set_num_threads(1)
    spec = resolve_method(method)
    resolve_task(task)
    run = Path(out)
    checkpoint = run / "checkpoint"
    if resume:
        if not (checkpoint / "state.json").exists():
            raise OpforError(
                f"{run}: nothing to resume (no checkpoint/state.json); start it without --resume"
            )
        meta = json.loads((run / "run.json").read_text())
        if (meta["task"], meta["method"], meta["seed"]) != (task, method, seed):
            raise OpforError(
                f"{run} was started as --env {meta['task']} --method {meta['method']} --seed {meta['seed']}; "
                "resume it with those"
            )
        overrides = {**meta.get("overrides", {}), **(overrides or {})}
        paper = bool(meta.get("paper", False))
        arena = meta.get("arena", arena)
        if demos is None and meta.get("demos"):
            demos = meta["demos"]["source"]
    elif run.exists() and any(run.iterdir()):
        raise OpforError(f"{run} exists and is not empty; choose a new --out, or add --resume to continue it")
    if spec.uses_demos and demos is None:
        raise OpforError(
            f"method '{method}' learns from demonstrations: give --demos DIR (made by 'opfor col demos')"
        )
    if intervene is not None and intervener is not None:
        raise ValueError("give an intervener or its name, not both")
    env = make_task_env(task, arena, **({"render_mode": "rgb_array"} if intervene == "keyboard" else {}))
    if intervene is not None:
        from opfor.col.intervention import make_intervener

        intervener = make_intervener(intervene, env)
    demonstrations = None
    if resume and spec.algorithm != "dapg":
        pass  # the checkpoint's memory holds the demonstrations (and any interventions)
    elif spec.uses_demos and isinstance(demos, str | Path):
        from opfor.col.demos import load_demonstrations

        demonstrations = load_demonstrations(demos, env)
        _check_same_arena(Path(demos), env)
    elif spec.uses_demos:
        demonstrations = demos  # already loaded (the Python API)
    if intervener is not None and spec.algorithm == "dapg":
        raise OpforError("interventions need an off-policy method (not dapg)")
    run.mkdir(parents=True, exist_ok=True)
    eval_envs = [make_task_env(task, arena) for _ in range(min(eval_episodes, EVAL_LOCKSTEP))]
    seeds = [eval_seed(seed, k) for k in range(eval_episodes)]
    tb = str(run / "tb")
    if resume:
        state = json.loads((checkpoint / "state.json").read_text())
        cls = algorithm_class(spec.algorithm)
        model = cls.load(checkpoint / "model.zip", env=env, device="cpu")
        if hasattr(model, "table"):
            with np.load(checkpoint / "memory.npz") as f:
                model.table.load_state(dict(f))
        else:
            model.add_demonstrations(demonstrations)
        # A fresh, still reproducible stream for the rest of the run.
        model.set_random_seed(seed + int(state["steps"]))
        model._rng = np.random.default_rng([seed, int(state["steps"])])
        rows = read_rows(run / "evaluations.csv")[: state["evaluations"]]
        returns = None  # a run started before episode_returns.csv existed goes on without it
        if (run / "episode_returns.csv").is_file():
            episodes = read_episode_returns(run / "episode_returns.csv")
            returns = [episodes[row["steps"]].tolist() for row in rows]
        started = time.perf_counter() - float(state["seconds"])
        remaining = steps - int(state["steps"])
    else:
        model = make_model(spec, env, demonstrations, seed, overrides, paper=paper, task=task)
        rows, returns, started, remaining = [], [], time.perf_counter(), steps
        write_json(
            run / "run.json",
            {
                "kind": "opfor-col-run",
                "task": task,
                "method": method,
                "seed": seed,
                "steps": steps,
                "eval_every": eval_every,
                "eval_episodes": eval_episodes,
                "paper": paper,
                "arena": arena,
                "overrides": _jsonable(overrides or {}),
                "settings": _jsonable(method_settings(spec, overrides, paper, task)),
                "demos": _demos_summary(demonstrations),
                "versions": _versions(),
                "torch_threads": th.get_num_threads(),
            },
        )
    model.intervener = intervener
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(tb, ["tensorboard"]))
    evaluator = Evaluator(eval_envs, seeds, run / "evaluations.csv", rows, started, returns)
    with _Display(steps, progress, print_lines, method, task) as display:
        if spec.uses_demos and model.pretrained_updates < model.pretrain_steps:
            model.pretrain(on_update=display.pretrain)
        callback = TrainCallback(
            run, evaluator, eval_every, display.line, display.online if progress else None
        )
        if remaining > 0:
            model.learn(remaining, callback=callback, reset_num_timesteps=not resume, tb_log_name="run")
        if not evaluator.rows or evaluator.rows[-1]["steps"] != model.num_timesteps:
            callback.init_callback(model)
            callback._evaluate()
        else:  # the last evaluation's checkpoint predates the last burst of updates
            save_checkpoint(model, checkpoint, evaluator)
    save_model(model, run / "policy.zip")
    meta = json.loads((run / "run.json").read_text())
    meta["final"] = evaluator.rows[-1]
    meta["intervened_steps"] = int(getattr(model, "intervened_steps", 0))
    meta["pretrained_updates"] = int(getattr(model, "pretrained_updates", 0))
    write_json(run / "run.json", meta)
    return run


class _Display:
    """A rich progress bar over pre-training and environment steps, and the evaluation lines."""

    def __init__(self, steps: int, bar: bool, lines: bool, method: str, task: str):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.lines, self.progress, self._last = lines, None, 0.0
        if bar:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[status]}"),
                TimeElapsedColumn(),
                console=self.console,
            )
            self.console = self.progress.console
            self.pre = self.progress.add_task(f"{method} pre-train", total=None, status="", visible=False)
            self.task = self.progress.add_task(f"{method} {task}", total=steps, status="")
        self._t0 = time.perf_counter()

    def __enter__(self) -> _Display:
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def _due(self) -> bool:
        now = time.perf_counter()
        if self.progress is None or now - self._last < 0.25:
            return False
        self._last = now
        return True

    def pretrain(self, done: int, total: int) -> None:
        """Pre-training has made ``done`` of ``total`` updates."""
        if self.progress is not None and (self._due() or done == total):
            rate = done / max(1e-9, time.perf_counter() - self._t0)
            self.progress.update(
                self.pre, total=total, completed=done, visible=True, status=f"{rate:.0f} updates/s"
            )  # type: ignore[union-attr]

    def online(self, steps: int, updates: int) -> None:
        """Training has reached ``steps`` environment steps."""
        if self._due():
            self.progress.update(self.task, completed=steps, status=f"{updates:,} updates")  # type: ignore[union-attr]

    def line(self, text: str) -> None:
        """An evaluation line above the bar."""
        if self.lines:
            self.console.print(text, highlight=False, markup=False, soft_wrap=True)
