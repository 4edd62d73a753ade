"""A refinement's resumable checkpoints in ``OUT/checkpoints/``, and what resuming one requires.

A checkpoint is an SB3 zip of the model, a torch file of the auxiliary optimizers (critic warm-up,
BC) and ``state.json`` (settings, source, step count, evaluation points, file names), written in
that order, each by temp file and rename: a run killed at any moment leaves either the previous
checkpoint or the new one. Besides them the weights of the one evaluation point the gate would
choose now are kept (``eval-STEPS.safetensors``), since only that point can still be chosen.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from opfor.errors import OpforError
from opfor.policies.run import write_json_atomic
from opfor.refinement.config import RefineConfig, check_config, config_from_dict, differences
from opfor.refinement.evaluation import EVALUATIONS, EvalPoint, choose

CHECKPOINTS = "checkpoints"
STATE = "state.json"
STATE_FORMAT = "opfor.refine-checkpoint"


def read_state(path: Path) -> dict[str, Any]:
    """The checkpoint state at ``path``; OpforError when it is unreadable or not one."""
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise OpforError(f"{path}: cannot read the refinement checkpoint: {exc}") from None
    if state.get("format") != STATE_FORMAT:
        raise OpforError(f"{path}: not an opfor refinement checkpoint")
    return state


def resume_config(out: str | Path) -> RefineConfig | None:
    """The config of the unfinished refinement in ``out``, or None when there is none to resume."""
    path = Path(out) / CHECKPOINTS / STATE
    if not path.is_file():
        return None
    return config_from_dict(read_state(path)["config"], str(path))


def open_out(out: Path, resume: bool) -> dict[str, Any] | None:
    """Check ``out`` may be written (nothing is created yet); the checkpoint state to resume from, if any."""
    if (out / "run.json").exists():
        raise OpforError(f"{out}: already holds a finished run", hint="choose another --out, or delete it")
    state_path = out / CHECKPOINTS / STATE
    if state_path.exists() and not resume:
        raise OpforError(
            f"{out}: holds an unfinished refinement",
            hint="add --resume to continue it, or choose another --out",
        )
    if out.exists() and not out.is_dir():
        raise OpforError(f"{out}: exists and is not a directory", hint="choose another --out")
    ours = {"tb", CHECKPOINTS, EVALUATIONS}
    if out.exists() and any(p.name not in ours for p in out.iterdir()):
        raise OpforError(f"{out}: exists and is not a refinement's directory", hint="choose another --out")
    return read_state(state_path) if state_path.exists() else None


def resolve_config(config: RefineConfig | None, state: dict[str, Any] | None, out: Path) -> RefineConfig:
    """The settings: ``config``, or on resume the checkpoint's (which only ``steps`` may change)."""
    if state is None:
        return check_config(config or RefineConfig())
    saved = config_from_dict(state["config"], str(out / CHECKPOINTS / STATE))
    if config is None:
        return saved
    changed = [d for d in differences(saved, check_config(config)) if not d.startswith("steps:")]
    if changed:
        raise OpforError(
            f"{out}: the unfinished refinement used other settings: " + "; ".join(changed),
            hint="resume with the same settings (only --steps may change), or choose another --out",
        )
    return config


class Checkpoints:
    """The files of ``OUT/checkpoints/`` for one refinement."""

    def __init__(self, out: Path):
        self.dir = out / CHECKPOINTS
        self.dir.mkdir(parents=True, exist_ok=True)

    def save(
        self, model, config: RefineConfig, source: str | None, points: list[EvalPoint], seconds: float
    ) -> None:
        """A resumable checkpoint: model zip and auxiliary optimizers first, ``state.json`` last."""
        t = model.num_timesteps
        files = {"model": f"model-{t:09d}.zip", "aux": f"aux-{t:09d}.pt"}
        tmp = self.dir / f"model-{t:09d}.tmp.zip"
        model.save(tmp)
        os.replace(tmp, self.dir / files["model"])
        aux = {
            "critic_optimizer": model.critic_optimizer.state_dict(),
            "bc": model.bc.state_dict() if model.bc is not None else None,
            "constraint": model.constraint.state_dict() if model.constraint is not None else None,
        }
        tmp = self.dir / (files["aux"] + ".tmp")
        torch.save(aux, tmp)
        os.replace(tmp, self.dir / files["aux"])
        state = {
            "format": STATE_FORMAT,
            "config": config.to_dict(),
            "source": source,
            "num_timesteps": t,
            "n_updates": model._n_updates,
            "seconds": seconds,
            "evaluations": [p.to_json() for p in points],
            "files": files,
        }
        write_json_atomic(self.dir / STATE, state)
        keep = {*files.values(), *(p.checkpoint for p in points if p.checkpoint)}
        for f in self.dir.glob("*"):
            if f.name != STATE and f.name not in keep and not f.name.endswith(".tmp"):
                f.unlink()

    def restore(self, model, state: dict[str, Any], points: list[EvalPoint]) -> None:
        """Load the checkpoint ``state`` into ``model`` (weights, optimizers, counters); drop other files."""
        files = state["files"]
        model.set_parameters(str(self.dir / files["model"]), exact_match=True, device="cpu")
        aux = torch.load(self.dir / files["aux"], weights_only=True)
        model.critic_optimizer.load_state_dict(aux["critic_optimizer"])
        if model.bc is not None and aux.get("bc") is not None:
            model.bc.load_state_dict(aux["bc"])
        if model.constraint is not None and aux.get("constraint") is not None:
            model.constraint.load_state_dict(aux["constraint"])
        model.num_timesteps = int(state["num_timesteps"])
        model._n_updates = int(state["n_updates"])
        self.remove_stale(
            keep={files["model"], files["aux"], *(p.checkpoint for p in points if p.checkpoint)}
        )

    def remove_stale(self, keep: set[str | None]) -> None:
        """Delete every file but ``state.json`` and those named in ``keep``."""
        for f in self.dir.iterdir():
            if f.name != STATE and f.name not in keep:
                f.unlink()

    def keep_candidate(self, policy, point: EvalPoint, points: list[EvalPoint], select: str) -> None:
        """Save ``point``'s weights; only the point the gate would choose now keeps its file name."""
        # The passing set only grows, so every other point's weights can go.
        from safetensors.torch import save_model

        name = f"eval-{point.steps:09d}.safetensors"
        tmp = self.dir / (name + ".tmp")
        save_model(policy, str(tmp))
        os.replace(tmp, self.dir / name)
        point.checkpoint = name
        chosen = choose(points, select).point
        for p in points:
            if p is not chosen:
                p.checkpoint = None  # the file goes once a checkpoint no longer names it

    def load_weights(self, policy, point: EvalPoint) -> None:
        """Load the kept weights of ``point`` into ``policy``."""
        from safetensors.torch import load_model

        load_model(policy, str(self.dir / point.checkpoint))

    def remove(self) -> None:
        """Delete the checkpoints (the run is finished)."""
        shutil.rmtree(self.dir, ignore_errors=True)
