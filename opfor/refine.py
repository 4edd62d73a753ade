"""PPO refinement (the paper's eqs. 18-22): a cloned run into a refined run that keeps what was authored.

``refine(RUN, OUT, config)`` starts stable-baselines3 PPO (:class:`~opfor.refinement.ppo.RefinePPO`)
from the clone's policy *and* value weights, in ``config.envs`` kill-boxes whose observations go
through the same :class:`~opfor.policies.HistoryWrapper` the clone was trained on
(:func:`opfor.policies.make_env`). Along the way:

- every ``eval.every`` decisions the policy is evaluated on fixed validation seeds
  (``OUT/evaluations.csv``, TensorBoard ``eval/*`` in ``OUT/tb``), with ``--retain`` rules checked
  on the same episodes; the weights of the point the gate would choose are kept;
- at every evaluation point, and every ``checkpoint_every`` decisions, a resumable checkpoint is written
  (``OUT/checkpoints/``: SB3 zip, auxiliary optimizers, ``state.json`` written last), so a
  killed run continues with ``resume=True`` from the last one;
- at the end the gate (:func:`~opfor.refinement.evaluation.choose`) picks the final policy, which
  is tested on ``eval.final_episodes`` episodes of ``eval.final_seed`` beside the authored
  behavior on the same seeds, and written as a run dir like a clone's (:func:`opfor.policies.save_run`).

A resumed run continues from the checkpoint's weights, optimizers, step count and evaluations;
its arenas restart fresh episodes (seeded from ``seed`` and the step count), so it is
reproducible but not bit-identical to a run that was never interrupted.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.callbacks import BaseCallback

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.errors import OpforError
from opfor.evaluate import BehaviorAgent, rollout, summarize
from opfor.policies import OpforPolicy, PolicyConfig, Run, load_run, make_env, save_run
from opfor.policies.run import write_json_atomic
from opfor.refinement.config import RefineConfig, check_config, config_from_dict, differences
from opfor.refinement.evaluation import EvalPoint, Evaluator, choose, write_evaluations_csv
from opfor.refinement.ppo import BCRegulariser, RefinePPO, bc_rows
from opfor.refinement.progress import RefineProgress

CHECKPOINTS = "checkpoints"
STATE = "state.json"
STATE_FORMAT = "opfor.refine-checkpoint"
EVALUATIONS = "evaluations.csv"

EvalHook = Callable[[EvalPoint], None]


@dataclass
class _Plan:
    """What a refinement works with, resolved from the source run and the config."""

    config: RefineConfig
    out: Path
    source: Run | None
    arena: ArenaConfig
    policy_config: PolicyConfig
    dataset: Any  # opfor.data.Dataset for the BC loss, or None
    behavior: Behavior | None  # the authored behavior: shadow of the gate, reference of the test
    rules: list  # the --retain requirements (opfor.retention.Rule), thresholds applied


def refine(
    source: str | Path | Run | None,
    out: str | Path,
    config: RefineConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    lines: bool = True,
    on_eval: EvalHook | None = None,
) -> Run:
    """Refine the run dir ``source`` (None with ``config.from_scratch``) with PPO into the run dir ``out``.

    With ``resume`` and an unfinished refinement in ``out``, continue it; ``config`` may then be
    None (the checkpoint's) or differ from it only in ``steps``. ``progress`` draws a bar and
    ``lines`` prints each evaluation point on stderr; ``on_eval`` sees each point too. Returns
    the written run; its ``metrics["selection"]["gate_passed"]`` says whether the gate was met.
    """
    out = Path(out)
    state = _open_out(out, resume)
    config = _resolve_config(config, state, out)
    source = _resolve_source(source, state, config)
    plan = _plan(source, out, config)
    return _Refinement(plan, state, progress, lines, on_eval).run()


def resume_config(out: str | Path) -> RefineConfig | None:
    """The config of the unfinished refinement in ``out``, or None when there is none to resume."""
    path = Path(out) / CHECKPOINTS / STATE
    if not path.is_file():
        return None
    return config_from_dict(_read_state(path)["config"], str(path))


def _read_state(path: Path) -> dict[str, Any]:
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise OpforError(f"{path}: cannot read the refinement checkpoint: {exc}") from None
    if state.get("format") != STATE_FORMAT:
        raise OpforError(f"{path}: not an opfor refinement checkpoint")
    return state


def _open_out(out: Path, resume: bool) -> dict[str, Any] | None:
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
    return _read_state(state_path) if state_path.exists() else None


def _resolve_config(config: RefineConfig | None, state: dict[str, Any] | None, out: Path) -> RefineConfig:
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


def _resolve_source(
    source: str | Path | Run | None, state: dict[str, Any] | None, cfg: RefineConfig
) -> Run | None:
    if cfg.from_scratch:
        if source is not None:
            raise OpforError("give either a run to refine or --from-scratch, not both")
        return None
    if source is None:
        if state is None or state.get("source") is None:
            raise OpforError("no run to refine", hint="give a cloned run dir, or --from-scratch --policy mlp")
        source = state["source"]
    run = source if isinstance(source, Run) else load_run(source)
    if state is not None and Path(state["source"]).resolve() != run.path.resolve():
        raise OpforError(f"the unfinished refinement started from {state['source']}, not {run.path}")
    return run


def _plan(source: Run | None, out: Path, cfg: RefineConfig) -> _Plan:
    if source is None:
        arena = load_arena(cfg.arena) if cfg.arena else ArenaConfig()
        policy_config = cfg.policy.resolved()
    else:
        if cfg.arena:
            raise OpforError("--arena is for --from-scratch; a run is refined in the arena it was made for")
        arena, policy_config = source.arena, source.policy_config
    dataset = _bc_dataset(source, cfg, arena) if cfg.bc.strength > 0 or cfg.retain.boost > 0 else None
    behavior = _behavior(source, cfg, dataset)
    rules = _requirements(behavior, cfg) if cfg.retain.rules else []
    return _Plan(cfg, out, source, arena, policy_config, dataset, behavior, rules)


def _dataset_provenance(source: Run | None) -> dict[str, Any]:
    return (source.info.get("dataset") or {}) if source is not None else {}


def _bc_dataset(source: Run | None, cfg: RefineConfig, arena: ArenaConfig):
    from opfor.clone import check_dataset
    from opfor.data import load_dataset

    recorded = _dataset_provenance(source)
    path = cfg.bc.dataset or recorded.get("path")
    if not path:
        raise OpforError(
            f"{source.path if source else 'from scratch'}: the BC loss needs the recorded dataset, and "
            "this run does not name one",
            hint="give it with --dataset DIR",
        )
    dataset = load_dataset(path)
    check_dataset(dataset, arena)
    if not cfg.bc.dataset and recorded.get("sha256") and dataset.sha256 != recorded["sha256"]:
        raise OpforError(
            f"{path}: is not the dataset {source.path} was cloned from (sha256 {dataset.sha256[:12]}, "
            f"run.json says {recorded['sha256'][:12]})",
            hint="give the right one with --dataset DIR",
        )
    return dataset


def _behavior(source: Run | None, cfg: RefineConfig, dataset) -> Behavior | None:
    """The authored behavior: --behavior, else the one the data was recorded from (if still on disk)."""
    if cfg.retain.behavior:
        return load_behavior(cfg.retain.behavior, VOCABULARY)
    recorded = _dataset_provenance(source).get("behavior") or (
        dataset.meta.get("behavior") if dataset else None
    )
    path = (recorded or {}).get("path")
    if path and Path(path).is_file():
        return load_behavior(path, VOCABULARY)
    if cfg.retain.rules:
        raise OpforError(
            "--retain checks the rules of the authored behavior, and "
            + (f"the recorded one ({path}) is not on disk" if path else "this run names none"),
            hint="give the behavior file with --behavior FILE",
        )
    return None


def _requirements(behavior: Behavior, cfg: RefineConfig) -> list:
    from opfor.retention import apply_thresholds, load_rules, parse_retain

    wanted = dict(parse_retain(text) for text in cfg.retain.rules)
    return [r for r in apply_thresholds(load_rules(behavior), wanted) if r.name in wanted]


class _Callback(BaseCallback):
    """Drives evaluation points, checkpoints and the progress bar from SB3's training loop."""

    def __init__(self, refinement: _Refinement):
        super().__init__()
        self.refinement = refinement

    def _on_rollout_start(self) -> None:
        # A rollout boundary: the weights are the ones just updated, nothing is half-collected.
        self.refinement.boundary()

    def _on_step(self) -> bool:
        self.refinement.progress.step(self.model.num_timesteps, self.refinement.status())
        return True


class _Refinement:
    """One refinement run: the model, its evaluation points and checkpoints."""

    def __init__(
        self, plan: _Plan, state: dict[str, Any] | None, progress: bool, lines: bool, on_eval: EvalHook | None
    ):
        self.plan, self.cfg, self.out = plan, plan.config, plan.out
        self.ckpt_dir = self.out / CHECKPOINTS
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        self.on_eval = on_eval
        cfg = self.cfg
        self.total = math.ceil(cfg.steps / cfg.rollout_size) * cfg.rollout_size
        self.progress = RefineProgress(self.total, progress, lines)
        self.points: list[EvalPoint] = []
        self.seconds_before = 0.0
        start = 0
        if state is not None:
            self.points = [EvalPoint.from_json(p) for p in state["evaluations"]]
            self.seconds_before = float(state["seconds"])
            start = int(state["num_timesteps"])
        self.model = self._build_model(start)
        if state is not None:
            self._restore(state)
        else:
            self._remove_stale(keep=set())
        e = cfg.eval
        self.evaluator = Evaluator(plan.arena, e.episodes, e.seed, plan.behavior, plan.rules, e.deterministic)
        self.next_eval = (
            0 if not self.points else (self.points[-1].steps // cfg.eval.every + 1) * cfg.eval.every
        )
        self.next_checkpoint = (start // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
        self.t0 = time.perf_counter()

    # -- building ---------------------------------------------------------------------------
    def _build_model(self, start: int) -> RefinePPO:
        cfg, plan = self.cfg, self.plan
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        # A resumed run reseeds from the step count so its new episodes differ from the first start's.
        seed = cfg.seed + start
        env = make_env(
            plan.policy_config,
            cfg.envs,
            arena=plan.arena,
            seed=seed,
            subprocess=cfg.subprocess,
            wrapper=self._penalty_wrapper(),
        )
        p = cfg.ppo
        model = RefinePPO(
            OpforPolicy,
            env,
            # SB3 calls a schedule with the fraction of the run left; resumed runs keep their place.
            learning_rate=(lambda left: p.learning_rate * left) if p.anneal_lr else p.learning_rate,
            n_steps=p.n_steps,
            batch_size=p.batch_size,
            n_epochs=p.n_epochs,
            gamma=p.gamma,
            gae_lambda=p.gae_lambda,
            clip_range=p.clip_range,
            normalize_advantage=p.normalize_advantage,
            ent_coef=p.ent_coef,
            vf_coef=p.vf_coef,
            max_grad_norm=p.max_grad_norm,
            target_kl=p.target_kl or None,
            policy_kwargs={"policy_config": plan.policy_config.to_dict()},
            tensorboard_log=str(self.out / "tb"),
            seed=seed,
            device="cpu",
            verbose=0,
            # From scratch the policy is random: a critic trained for it alone would be wasted steps.
            critic_warmup_steps=0 if cfg.from_scratch else cfg.critic_warmup.steps,
            critic_warmup_lr=cfg.critic_warmup.learning_rate,
        )
        if plan.source is not None:
            model.policy.load_state_dict(plan.source.policy.state_dict())
        if plan.dataset is not None:
            model.bc = self._regulariser(model.policy)
        return model

    def _penalty_wrapper(self) -> Callable | None:
        cfg, plan = self.cfg, self.plan
        if cfg.retain.penalty <= 0:
            return None
        from opfor.refinement.penalty import RetentionPenalty, penalised_rules

        rules = penalised_rules(plan.rules)
        if not rules:
            raise OpforError(
                "--retain-penalty charges for per-decision rules, but every --retain rule is per episode",
                hint="name a per-decision rule (one with when/expect) in --retain",
            )
        behavior, arena, penalty = plan.behavior, plan.arena, cfg.retain.penalty
        return lambda env: RetentionPenalty(env, rules, behavior, penalty, arena)

    def _regulariser(self, policy: OpforPolicy) -> BCRegulariser:
        from opfor.clone import WindowSource

        cfg, ds = self.cfg, self.plan.dataset
        source = WindowSource(ds, self.plan.policy_config.frames, cfg.ppo.gamma)
        per_update = cfg.bc.batches or max(1, cfg.rollout_size // cfg.ppo.batch_size)
        rows = source.rows(ds.train_episodes)
        if cfg.bc.actions:
            rows = bc_rows(source, rows, cfg.bc.actions, cfg.bc.context)
            if len(rows) == 0:
                raise OpforError(
                    f"{ds.path}: no training step of the dataset has the action(s) "
                    f"{', '.join(cfg.bc.actions)} that 'bc.actions' restricts BC to",
                    hint="name actions the recorded behavior takes, or leave bc.actions empty",
                )
        return BCRegulariser(
            policy,
            source,
            rows,
            cfg.bc,
            cfg.ppo.learning_rate,
            per_update,
            cfg.seed,
        )

    def _restore(self, state: dict[str, Any]) -> None:
        files = state["files"]
        self.model.set_parameters(str(self.ckpt_dir / files["model"]), exact_match=True, device="cpu")
        aux = torch.load(self.ckpt_dir / files["aux"], weights_only=True)
        self.model.critic_optimizer.load_state_dict(aux["critic_optimizer"])
        if self.model.bc is not None and aux.get("bc") is not None:
            self.model.bc.load_state_dict(aux["bc"])
        self.model.num_timesteps = int(state["num_timesteps"])
        self.model._n_updates = int(state["n_updates"])
        self._remove_stale(
            keep={files["model"], files["aux"], *(p.checkpoint for p in self.points if p.checkpoint)}
        )

    def _remove_stale(self, keep: set[str | None]) -> None:
        for f in self.ckpt_dir.iterdir():
            if f.name != STATE and f.name not in keep:
                f.unlink()

    # -- the loop ---------------------------------------------------------------------------
    def status(self) -> str:
        """Short text for the progress bar."""
        if not self.points:
            return ""
        best = max(p.mean for p in self.points)
        warm = "  critic warm-up" if self.model.warming_up else ""
        return f"eval {self.points[-1].mean:.1f}  best {best:.1f}{warm}"

    def boundary(self) -> None:
        """At a rollout boundary: evaluate and checkpoint when due."""
        t = self.model.num_timesteps
        evaluated = t >= self.next_eval
        if evaluated:
            self.evaluate()
            self.next_eval = (t // self.cfg.eval.every + 1) * self.cfg.eval.every
        # Every evaluation point is also a checkpoint, so a resumed run has all of them.
        if evaluated or t >= self.next_checkpoint:
            self.checkpoint()
            self.next_checkpoint = (t // self.cfg.checkpoint_interval + 1) * self.cfg.checkpoint_interval

    def seconds(self) -> float:
        """Wall time of training so far, over every start of this refinement."""
        return self.seconds_before + time.perf_counter() - self.t0

    def evaluate(self) -> EvalPoint:
        """Evaluate the current policy, keep its weights if the gate may choose it, log it."""
        model, t = self.model, self.model.num_timesteps
        summary, rules = self.evaluator(model.policy, self.out)
        strength = model.bc.strength(t) if model.bc is not None else 0.0
        point = EvalPoint(t, summary, rules, strength, self.seconds())
        self.points.append(point)
        self._keep_candidate(point)
        if model.bc is not None and self.cfg.retain.boost > 0:
            model.bc.boost = 0.0 if point.passed else self.cfg.retain.boost
        write_evaluations_csv(self.out / EVALUATIONS, self.points)
        if hasattr(model, "_logger"):  # SB3 makes its logger when learn() starts
            for key in ("mean", "median", "max", "std", "kills", "friendly_kills", "wall_hits"):
                model.logger.record(f"eval/{key}", summary[key])
            for name, r in rules.items():
                if r["rate"] is not None:
                    model.logger.record(f"retention/{name}", r["rate"])
            model.logger.dump(step=t)
        self.progress.evaluation(point)
        if self.on_eval is not None:
            self.on_eval(point)
        return point

    def _keep_candidate(self, point: EvalPoint) -> None:
        # Only the point the gate would choose now can still be chosen in the end (the passing
        # set only grows), so every other point's weights can go.
        from safetensors.torch import save_model

        name = f"eval-{point.steps:09d}.safetensors"
        tmp = self.ckpt_dir / (name + ".tmp")
        save_model(self.model.policy, str(tmp))
        os.replace(tmp, self.ckpt_dir / name)
        point.checkpoint = name
        chosen = choose(self.points, self.cfg.select).point
        for p in self.points:
            if p is not chosen:
                p.checkpoint = None  # the file goes once a checkpoint no longer names it

    def checkpoint(self) -> None:
        """A resumable checkpoint: model zip and auxiliary optimizers first, ``state.json`` last."""
        model, t = self.model, self.model.num_timesteps
        files = {"model": f"model-{t:09d}.zip", "aux": f"aux-{t:09d}.pt"}
        tmp = self.ckpt_dir / f"model-{t:09d}.tmp.zip"
        model.save(tmp)
        os.replace(tmp, self.ckpt_dir / files["model"])
        aux = {
            "critic_optimizer": model.critic_optimizer.state_dict(),
            "bc": model.bc.state_dict() if model.bc is not None else None,
        }
        tmp = self.ckpt_dir / (files["aux"] + ".tmp")
        torch.save(aux, tmp)
        os.replace(tmp, self.ckpt_dir / files["aux"])
        state = {
            "format": STATE_FORMAT,
            "config": self.cfg.to_dict(),
            "source": str(self.plan.source.path) if self.plan.source is not None else None,
            "num_timesteps": t,
            "n_updates": model._n_updates,
            "seconds": self.seconds(),
            "evaluations": [p.to_json() for p in self.points],
            "files": files,
        }
        write_json_atomic(self.ckpt_dir / STATE, state)
        keep = {*files.values(), *(p.checkpoint for p in self.points if p.checkpoint)}
        for f in self.ckpt_dir.glob("*"):
            if f.name != STATE and f.name not in keep and not f.name.endswith(".tmp"):
                f.unlink()

    def run(self) -> Run:
        """Train, choose, test and write the run dir."""
        model = self.model
        start = model.num_timesteps
        self.progress.start(start)
        try:
            if start < self.cfg.steps:
                model.learn(
                    total_timesteps=self.cfg.steps - start,
                    callback=_Callback(self),
                    reset_num_timesteps=start == 0,
                    tb_log_name="ppo",
                    log_interval=1,
                )
            if not self.points or self.points[-1].steps != model.num_timesteps:
                self.evaluate()
                self.checkpoint()
        finally:
            self.progress.close()
            model.get_env().close()
        return self._finish()

    # -- the end ----------------------------------------------------------------------------
    def _finish(self) -> Run:
        from safetensors.torch import load_model

        cfg, plan, model = self.cfg, self.plan, self.model
        train_seconds = self.seconds()
        selection = choose(self.points, cfg.select)
        load_model(model.policy, str(self.ckpt_dir / selection.point.checkpoint))
        model.policy.set_training_mode(False)

        # The test in the evaluation mode the run selected with, and in the other mode beside it:
        # PPO optimises the sampled policy; the most probable action is what 'opfor eval' scores.
        tests = {}
        for deterministic in (cfg.eval.deterministic, not cfg.eval.deterministic):
            e = cfg.eval
            test_eval = Evaluator(
                plan.arena, e.final_episodes, e.final_seed, plan.behavior, plan.rules, deterministic
            )
            summary, rules = test_eval(model.policy, self.out)
            tests[deterministic] = {
                "episodes": e.final_episodes,
                "seed": e.final_seed,
                "deterministic": deterministic,
                **summary,
                "retention": rules,
            }
        test = tests[cfg.eval.deterministic]
        reference = None
        if plan.behavior is not None:
            fresh = load_behavior(plan.behavior.source, VOCABULARY)
            ref = summarize(
                rollout(BehaviorAgent(fresh), plan.arena, cfg.eval.final_episodes, cfg.eval.final_seed)
            )
            reference = {"behavior": fresh.name, "path": fresh.source, "sha256": fresh.sha256, **ref}
        start = self.points[0]
        metrics = {
            "made_by": "opfor refine",
            "policy": plan.policy_config.kind,
            "frames": plan.policy_config.frames,
            "from_scratch": cfg.from_scratch,
            "source_run": str(plan.source.path) if plan.source is not None else None,
            "steps": model.num_timesteps,
            "seconds": train_seconds,
            "steps_per_s": model.num_timesteps / max(1e-9, train_seconds),
            "selection": {**selection.to_json(), "select": cfg.select, "requirements": cfg.retain.rules},
            "test": test,
            "test_retention": test["retention"],
            "test_other_mode": tests[not cfg.eval.deterministic],
            "start": {"steps": start.steps, **start.summary},
            "reference": reference,
            "evaluations": [{k: v for k, v in p.to_json().items() if k != "checkpoint"} for p in self.points],
        }
        source_info = None
        if plan.source is not None:
            source_info = {"path": str(plan.source.path), "made_by": plan.source.info.get("made_by")}
        run = save_run(
            self.out,
            model.policy,
            plan.arena,
            config={"policy": plan.policy_config.to_dict(), "refine": cfg.to_dict()},
            metrics=metrics,
            provenance={
                "made_by": "opfor refine",
                "source": source_info,
                "dataset": _dataset_provenance(plan.source) or None,
                "seed": cfg.seed,
            },
            model=model,
        )
        shutil.rmtree(self.ckpt_dir, ignore_errors=True)
        return run
