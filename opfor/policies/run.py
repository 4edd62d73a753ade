"""Run directories: a trained policy with everything that made it, written atomically, loaded without pickle.

A run dir holds:

- ``policy.safetensors`` + ``policy.json``: the weights and what builds the network around them
  (policy config, observation size, action count, the arena, the window rule). :func:`load_run`
  uses only these, so loading a run unpickles nothing.
- ``policy.zip``: the same policy as a stable-baselines3 PPO model (``PPO.load`` opens it; give
  it ``env=make_env(run, n)`` to continue training).
- ``metrics.json``: what the run measured (for a clone: accuracies, epochs, samples, seconds...).
- ``run.json``: what made it: config, dataset hash, seeds, library versions, the arena.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from opfor.arena import ACTIONS, ArenaConfig, KillBoxEnv
from opfor.data.store import arena_from_plain
from opfor.errors import OpforError
from opfor.policies.history import HistoryWrapper
from opfor.policies.policy import OpforPolicy, PolicyConfig, build_policy
from opfor.typedconfig import to_plain

RUN_FORMAT, POLICY_FORMAT, FORMAT_VERSION = "opfor.run", "opfor.policy", 1
# SB3 also names the one shared base pi_/vf_features_extractor; the weights are stored once.
_BASE_ALIASES = ("pi_features_extractor.", "vf_features_extractor.")
WINDOW_DOC = (
    "float32 (frames, obs_dim), oldest observation first, the current one last; "
    "slots before the episode's first observation are zeros"
)


@dataclass
class Run:
    """A loaded run dir: its policy (eval mode), what made it, and what it measured."""

    path: Path
    config: dict[str, Any]
    metrics: dict[str, Any]
    arena: ArenaConfig
    policy: OpforPolicy
    info: dict[str, Any]
    void_repeated_reload: bool = False
    """The behavior it was cloned from never reloads right after a reload, so an agent redraws
    such a choice as void (:func:`opfor.arena.repeated_reloads`); False for a behavior that does,
    and for runs made before opfor recorded it."""

    @property
    def policy_config(self) -> PolicyConfig:
        """The network's config (kind, frames, sizes)."""
        return self.policy.policy_config

    @property
    def frames(self) -> int:
        """Window length the policy acts on."""
        return self.policy_config.frames


def observation_space(arena: ArenaConfig) -> spaces.Box:
    """The single-observation space of ``arena`` (what one step of the env returns)."""
    return KillBoxEnv(config=arena).observation_space


def arena_differences(a: ArenaConfig, b: ArenaConfig) -> list[str]:
    """``key: A vs B`` for every arena field where the two differ (nested keys dotted)."""

    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v}
        return out

    fa, fb = flat(to_plain(a)), flat(to_plain(b))
    return [f"{k}: {fa[k]} vs {fb.get(k)}" for k in fa if fa[k] != fb.get(k)]


def check_spaces(arena: ArenaConfig, obs_dim: int, n_actions: int, what: str, where: str) -> None:
    """Refuse ``what`` (a dataset, a policy) whose spaces do not fit ``arena``."""
    space = observation_space(arena)
    if space.shape != (obs_dim,) or n_actions != len(ACTIONS):
        raise OpforError(
            f"{where}: {what} has {obs_dim} observation values and {n_actions} actions, but arena "
            f"'{arena.name}' gives {space.shape[0]} values ({arena.sensor.rays} rays) "
            f"and {len(ACTIONS)} actions",
            hint="a policy acts only in an arena with the same sensor and actions it was trained for",
        )


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise OpforError(f"{path}: no {what}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise OpforError(f"{path}: cannot read {what}: {exc}") from None
    if not isinstance(data, dict):
        raise OpforError(f"{path}: {what} must be a JSON object")
    return data


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename, so a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    # JSON has no NaN or infinity: a measure that could not be taken is null, never invalid JSON.
    tmp.write_text(json.dumps(_finite(data), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def versions() -> dict[str, str]:
    """Versions of what a run depends on, for run.json."""
    import gymnasium
    import stable_baselines3
    import torch
    import transformers

    from opfor import __version__

    return {
        "opfor": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "transformers": transformers.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }


def make_env(
    source: Run | str | Path | PolicyConfig,
    n_envs: int = 1,
    *,
    arena: ArenaConfig | None = None,
    seed: int | None = None,
    subprocess: bool = False,
    monitor: bool = True,
    wrapper: Callable[[gym.Env], gym.Env] | None = None,
):
    """A stable-baselines3 VecEnv of ``n_envs`` kill-boxes whose observation is the policy's window.

    ``source`` is a run (or its path), whose arena is used unless ``arena`` is given, or a
    PolicyConfig (then ``arena`` defaults to the built-in kill-box). Each env is a
    :class:`~opfor.policies.history.HistoryWrapper` (inside a ``Monitor`` when ``monitor``, so
    SB3 logs episode returns), wrapped last by ``wrapper`` when one is given (what it does to
    rewards is then not in the Monitor's returns); ``seed`` seeds env i with ``seed + i``.
    """
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if isinstance(source, str | Path):
        source = load_run(source)
    if isinstance(source, Run):
        frames, arena = source.frames, arena or source.arena
    else:
        frames, arena = source.resolved().frames, arena or ArenaConfig()
    if n_envs < 1:
        raise ValueError("n_envs must be at least 1")

    def make_one():
        env = HistoryWrapper(KillBoxEnv(config=arena), frames)
        env = Monitor(env) if monitor else env
        return wrapper(env) if wrapper is not None else env

    vec = (SubprocVecEnv if subprocess else DummyVecEnv)([make_one] * n_envs)
    if seed is not None:
        vec.seed(seed)
    return vec


def save_run(
    out: str | Path,
    policy: OpforPolicy,
    arena: ArenaConfig,
    *,
    config: dict[str, Any],
    metrics: dict[str, Any],
    provenance: dict[str, Any] | None = None,
    model=None,
    void_repeated_reload: bool = False,
) -> Run:
    """Write a complete run dir at ``out`` (created if needed); every file goes through tmp + rename.

    ``model`` is the SB3 PPO model to save as ``policy.zip`` (refinement passes its own, with its
    hyperparameters); without it a PPO model with default hyperparameters is built around
    ``policy``. ``void_repeated_reload`` goes into policy.json (:attr:`Run.void_repeated_reload`).
    ``run.json`` is written last: a dir with a run.json is complete.
    """
    from safetensors.torch import save_file
    from stable_baselines3 import PPO

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = policy.policy_config
    obs_dim = policy.observation_space.shape[1]
    check_spaces(arena, obs_dim, int(policy.action_space.n), "the policy", str(out))

    tmp = out / "policy.safetensors.tmp"
    state = {k: v.contiguous() for k, v in policy.state_dict().items() if not k.startswith(_BASE_ALIASES)}
    save_file(state, str(tmp), metadata={"format": POLICY_FORMAT})
    os.replace(tmp, out / "policy.safetensors")
    write_json_atomic(
        out / "policy.json",
        {
            "format": POLICY_FORMAT,
            "version": FORMAT_VERSION,
            "policy": cfg.to_dict(),
            "obs_dim": obs_dim,
            "actions": list(ACTIONS),
            "window": {"shape": [cfg.frames, obs_dim], "rule": WINDOW_DOC},
            "arena": to_plain(arena),
            "void_repeated_reload": void_repeated_reload,
        },
    )

    if model is None:
        env = make_env(cfg, 1, arena=arena, monitor=False)
        model = PPO(OpforPolicy, env, policy_kwargs={"policy_config": cfg.to_dict()}, device="cpu")
        model.policy.load_state_dict(policy.state_dict())
        env.close()
    tmp = out / "policy.tmp.zip"
    model.save(tmp)
    os.replace(tmp, out / "policy.zip")

    write_json_atomic(out / "metrics.json", metrics)
    info = {
        "format": RUN_FORMAT,
        "version": FORMAT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "config": config,
        "arena": to_plain(arena),
        "versions": versions(),
        **(provenance or {}),
    }
    write_json_atomic(out / "run.json", info)
    return load_run(out)


def foreign_files(out: Path) -> list[str]:
    """The entries of dir ``out`` that :func:`save_run` did not write (its files, and the temporary
    ones an interrupted save leaves): what writing a run into ``out`` would mix with."""
    mine = {"policy.safetensors", "policy.json", "policy.zip", "metrics.json", "run.json", "policy.tmp.zip"}
    return sorted(
        p.name for p in out.iterdir() if p.name not in mine and p.name.removesuffix(".tmp") not in mine
    )


def load_run(path: str | Path) -> Run:
    """Load a run dir through its safetensors weights (no pickle); OpforError if it is not one."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_dir() or not (path / "run.json").is_file():
        raise OpforError(
            f"{path}: not a run directory (no run.json)",
            hint="make one with 'opfor clone DATASET --policy mlp --out RUN'",
        )
    info = _read_json(path / "run.json", "run description")
    if info.get("format") != RUN_FORMAT:
        raise OpforError(f"{path / 'run.json'}: not an opfor run description (format {info.get('format')!r})")
    desc = _read_json(path / "policy.json", "policy description")
    if desc.get("format") != POLICY_FORMAT or desc.get("version") != FORMAT_VERSION:
        raise OpforError(f"{path / 'policy.json'}: unsupported policy format {desc.get('format')!r}")
    arena = arena_from_plain(desc["arena"], str(path / "policy.json"))
    check_spaces(arena, desc["obs_dim"], len(desc["actions"]), "the policy", str(path / "policy.json"))
    policy = build_policy(
        PolicyConfig.from_dict(desc["policy"]), observation_space(arena), spaces.Discrete(len(ACTIONS))
    )
    try:
        state = load_file(str(path / "policy.safetensors"))
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except (OSError, SafetensorError, RuntimeError) as exc:
        raise OpforError(f"{path / 'policy.safetensors'}: cannot load the weights: {exc}") from None
    missing = [k for k in missing if not k.startswith(_BASE_ALIASES)]
    if any(k.startswith("features_extractor.transformer.") for k in unexpected):
        raise OpforError(
            f"{path}: a gpt2 policy of an earlier opfor (absolute positions over whole windows); "
            "this version's gpt2 has relative positions and local attention, and cannot run it",
            hint="clone the dataset again: 'opfor clone DATASET --policy gpt2 --out RUN'",
        )
    if missing or unexpected:
        raise OpforError(
            f"{path / 'policy.safetensors'}: weights do not fit policy.json "
            f"(missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]})"
        )
    policy.set_training_mode(False)
    metrics = _read_json(path / "metrics.json", "metrics") if (path / "metrics.json").exists() else {}
    return Run(
        path=path,
        config=info.get("config", {}),
        metrics=metrics,
        arena=arena,
        policy=policy,
        info=info,
        void_repeated_reload=bool(desc.get("void_repeated_reload", False)),
    )
