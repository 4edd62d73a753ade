"""A finished (or interrupted) ``opfor col train`` run as ``opfor eval`` and ``opfor inspect`` see it.

:func:`load_col_run` reads ``run.json`` and the SB3 policy; :func:`rollout` plays seeded
episodes (episode ``k`` of seed ``S`` reset with :func:`opfor.arena.episode_seed`, as every opfor
command does); :func:`inspect_run` logs them into rerun: for LunarLander the lander's trajectory
and pose over the terrain and landing pad, and for every task the actions, the reward, the return
and the critic's Q(s, π(s)) at each step (DAPG, which has no Q, logs its V(s)).
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from opfor.col.methods import algorithm_class, resolve_method
from opfor.col.tasks import make_task_env
from opfor.errors import OpforError

StepHook = Callable[[np.ndarray, np.ndarray, float], None]
EpisodeHook = Callable[[int, Any], None]


@dataclass
class ColRun:
    """A CoL run directory: its metadata, the task and the loaded SB3 model."""

    path: Path
    meta: dict[str, Any]
    model: Any

    @property
    def task(self) -> str:
        """The task it was trained on."""
        return self.meta["task"]

    @property
    def title(self) -> str:
        """``method on task (path)``."""
        return f"{self.meta['method']} on {self.task} ({self.path})"

    def q_value(self, obs: np.ndarray) -> float:
        """The critic's Q(s, π(s)) (mean over an ensemble), or V(s) for DAPG."""
        import torch as th

        m = self.model
        with th.no_grad():
            x = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)
            if hasattr(m, "critic") and hasattr(m.critic, "q1_forward"):
                return float(m.critic.q1_forward(x, m.actor(x)))
            if hasattr(m, "critic"):
                return float(m.critic(x, m.actor(x, deterministic=True)).mean())
            return float(m.policy.predict_values(x))


def is_col_run(path: str | Path) -> bool:
    """Whether ``path`` is a run directory of ``opfor col train``."""
    meta = Path(path) / "run.json"
    if not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("kind") == "opfor-col-run"
    except (json.JSONDecodeError, OSError):
        return False


def load_col_run(path: str | Path) -> ColRun:
    """The run's metadata and policy (``policy.zip``, else the last checkpoint's)."""
    p = Path(path)
    meta = json.loads((p / "run.json").read_text())
    zip_path = p / "policy.zip"
    if not zip_path.is_file():
        zip_path = p / "checkpoint" / "model.zip"
    if not zip_path.is_file():
        raise OpforError(f"{p}: the run has no policy yet (no policy.zip, no checkpoint)")
    cls = algorithm_class(resolve_method(meta["method"]).algorithm)
    return ColRun(p, meta, cls.load(zip_path, device="cpu"))


def rollout(
    run: ColRun,
    episodes: int,
    seed: int = 0,
    deterministic: bool = True,
    on_step: StepHook | None = None,
    on_episode: EpisodeHook | None = None,
) -> list[dict[str, Any]]:
    """Seeded episodes; ``on_episode(k, env)`` sees each reset, ``on_step(obs, action, reward)`` each step."""
    from opfor.arena import episode_seed

    if episodes < 1:
        raise OpforError(f"--episodes must be at least 1, got {episodes}")
    env = make_task_env(run.task)
    results = []
    for k in range(episodes):
        s = episode_seed(seed, k)
        obs, _ = env.reset(seed=s)
        if on_episode is not None:
            on_episode(k, env)
        total, steps, done = 0.0, 0, False
        while not done:
            action, _ = run.model.predict(obs, deterministic=deterministic)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            if on_step is not None:
                on_step(obs, action, float(reward))
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
            obs = next_obs
        results.append({"episode": k, "seed": s, "steps": steps, "return": total})
    env.close()
    return results


def summary(results: list[dict[str, Any]]) -> dict[str, float]:
    """Mean, median, max, min and (population) std of the episode returns."""
    r = [e["return"] for e in results]
    return {
        "episodes": len(r),
        "mean": statistics.fmean(r),
        "median": statistics.median(r),
        "max": max(r),
        "min": min(r),
        "std": statistics.pstdev(r),
    }


def print_results(results: list[dict[str, Any]], title: str, as_json: bool = False) -> None:
    """The per-episode table and the summary, or both as JSON."""
    s = summary(results)
    if as_json:
        print(json.dumps({"episodes": results, "summary": s}, indent=2))
        return
    print(title)
    print(f"{'episode':>7} {'seed':>20} {'steps':>6} {'return':>9}")
    for e in results:
        print(f"{e['episode']:>7} {e['seed']:>20} {e['steps']:>6} {e['return']:>9.2f}")
    print(
        f"return mean {s['mean']:.2f}  median {s['median']:.2f}  max {s['max']:.2f}  "
        f"min {s['min']:.2f}  std {s['std']:.2f}  over {s['episodes']} episodes"
    )


def eval_command(source: str, episodes: int, seed: int, deterministic: bool, as_json: bool) -> int:
    """``opfor eval RUN`` for a CoL run."""
    run = load_col_run(source)
    print_results(rollout(run, episodes, seed, deterministic), run.title, as_json)
    return 0


def _lander_geometry(env) -> tuple[np.ndarray, np.ndarray, float] | None:
    """LunarLander's terrain polyline and pad in observation coordinates, and its y scale, if it is one."""
    from gymnasium.envs.box2d import lunar_lander as ll

    inner = env.unwrapped
    if not isinstance(inner, ll.LunarLander) or not getattr(inner, "sky_polys", None):
        return None
    w, h = ll.VIEWPORT_W / ll.SCALE, ll.VIEWPORT_H / ll.SCALE
    xs = np.array([p[0][0] for p in inner.sky_polys] + [inner.sky_polys[-1][1][0]])
    ys = np.array([p[0][1] for p in inner.sky_polys] + [inner.sky_polys[-1][1][1]])
    # The observation's x, y: (pos - centre) / (half width), (pos - pad height - leg) / (half height).
    to_obs = np.stack(
        [(xs - w / 2) / (w / 2), (ys - (inner.helipad_y + ll.LEG_DOWN / ll.SCALE)) / (h / 2)], 1
    )
    pad = np.array([[(inner.helipad_x1 - w / 2) / (w / 2), 0.0], [(inner.helipad_x2 - w / 2) / (w / 2), 0.0]])
    return to_obs, pad, h / 2


def _blueprint(episodes: int):
    """Per episode: the lander from above, then the actions and the critic's view over time."""
    import rerun.blueprint as rrb

    tabs = []
    for k in range(episodes):
        base = f"/episode_{k}"
        tabs.append(
            rrb.Horizontal(
                rrb.Spatial2DView(
                    name="lander",
                    origin=f"{base}/lander",
                    visual_bounds=rrb.VisualBounds2D(x_range=[-1.1, 1.1], y_range=[-0.3, 1.6]),
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="actions", origin=f"{base}/actions"),
                    rrb.TimeSeriesView(name="Q(s, π(s))", contents=[f"{base}/q_pi"]),
                    rrb.TimeSeriesView(
                        name="reward and return", contents=[f"{base}/reward", f"{base}/return"]
                    ),
                ),
                name=f"episode {k}",
            )
        )
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


def inspect_run(
    source: str | Path, episodes: int = 1, seed: int = 0, out: str | Path | None = None, spawn: bool = False,
    deterministic: bool = True,
) -> tuple[list[dict[str, Any]], str, Path | None]:  # fmt: skip
    """Log the run's episodes into rerun (a file and/or the viewer); the results, title and file."""
    import rerun as rr

    from opfor.inspect.session import _Recording

    run = load_col_run(source)
    path = Path(out) if out is not None else (None if spawn else Path(f"{Path(source).name}.rrd"))
    rec = _Recording(run.title, _blueprint(episodes), path, spawn)
    names = [f"a{i}" for i in range(int(np.prod(run.model.action_space.shape)))]
    state: dict[str, Any] = {"t": 0, "base": "", "trail": [], "return": 0.0, "lander": False}
    log = rec.rec.log

    def on_episode(k: int, env) -> None:
        state.update(base=f"episode_{k}", trail=[], t=0)
        state["return"] = 0.0
        geometry = _lander_geometry(env)
        state["lander"] = geometry is not None
        if geometry is not None:
            terrain, pad, _ = geometry
            log(
                f"{state['base']}/lander/terrain",
                rr.LineStrips2D([terrain], colors=[[160, 160, 160]]),
                static=True,
            )
            log(f"{state['base']}/lander/pad", rr.LineStrips2D([pad], colors=[[250, 200, 0]]), static=True)

    def on_step(obs: np.ndarray, action: np.ndarray, reward: float) -> None:
        base = state["base"]
        rec.rec.set_time("step", sequence=state["t"])
        state["return"] += reward
        if state["lander"]:
            x, y, angle = float(obs[0]), float(obs[1]), float(obs[4])
            state["trail"].append([x, y])
            up = [-0.12 * np.sin(angle), 0.12 * np.cos(angle)]
            thrust = max(0.0, float(action[0]))
            log(f"{base}/lander/trajectory", rr.LineStrips2D([state["trail"]], colors=[[80, 160, 255]]))
            log(f"{base}/lander/body", rr.Points2D([[x, y]], radii=0.03, colors=[[240, 240, 255]]))
            log(f"{base}/lander/up", rr.Arrows2D(origins=[[x, y]], vectors=[up]))
            log(
                f"{base}/lander/thrust",
                rr.Arrows2D(
                    origins=[[x, y]], vectors=[[-up[0] * thrust, -up[1] * thrust]], colors=[[255, 120, 0]]
                ),
            )
        for name, value in zip(names, np.asarray(action, dtype=np.float64).ravel(), strict=True):
            log(f"{base}/actions/{name}", rr.Scalars(value))
        log(f"{base}/q_pi", rr.Scalars(run.q_value(obs)))
        log(f"{base}/reward", rr.Scalars(reward))
        log(f"{base}/return", rr.Scalars(state["return"]))
        state["t"] += 1

    ok = False
    try:
        results = rollout(run, episodes, seed, deterministic, on_step=on_step, on_episode=on_episode)
        ok = True
    finally:
        rec.close(ok)
    return results, run.title, path


def inspect_command(args) -> int:
    """``opfor inspect RUN`` for a CoL run (``--compare`` and ``--arena`` are the kill-box's)."""
    if args.compare or args.arena:
        raise OpforError(
            f"{args.source}: a CoL run is inspected alone, in its own task (no --compare or --arena)"
        )
    results, title, path = inspect_run(
        args.source,
        args.episodes,
        0 if args.seed is None else args.seed,
        args.out,
        args.spawn,
        not args.stochastic,
    )
    print_results(results, title)
    if path is not None:
        print(f"wrote {path}; open it with: rerun {path}")
    return 0
