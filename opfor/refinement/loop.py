"""The refinement loop (the paper's eqs. 18-22): a cloned run into a refined run that keeps what was authored.

``refine(RUN, OUT, config)`` starts stable-baselines3 PPO (:func:`~opfor.refinement.model.build_model`)
from the clone's policy *and* value weights. Along the way:

- every ``eval.every`` decisions the policy is evaluated on fixed validation seeds
  (``OUT/evaluations.csv``, TensorBoard ``eval/*`` in ``OUT/tb``), with ``--retain`` rules checked
  on the same episodes; the weights of the point the gate would choose are kept;
- at every evaluation point, and every ``checkpoint_every`` decisions, a resumable checkpoint is
  written (:mod:`opfor.refinement.checkpoints`), so a killed run continues with ``resume=True``;
- at the end the gate (:func:`~opfor.refinement.evaluation.choose`) picks the final policy, which
  is tested on ``eval.final_episodes`` episodes of ``eval.final_seed`` beside the authored
  behavior on the same seeds, and written as a run dir like a clone's (:func:`opfor.policies.save_run`).

A resumed run continues from the checkpoint's weights, optimizers, step count and evaluations;
its arenas restart fresh episodes (seeded from ``seed`` and the step count), so it is
reproducible but not bit-identical to a run that was never interrupted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from opfor.policies import Run, save_run
from opfor.refinement.checkpoints import Checkpoints, open_out, resolve_config
from opfor.refinement.config import RefineConfig
from opfor.refinement.evaluation import (
    EVALUATIONS,
    EvalPoint,
    Evaluator,
    behavior_reference,
    choose,
    final_tests,
    write_evaluations_csv,
)
from opfor.refinement.model import build_model
from opfor.refinement.plan import Plan, dataset_provenance, make_plan, resolve_source
from opfor.refinement.progress import RefineProgress

EvalHook = Callable[[EvalPoint], None]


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
    state = open_out(out, resume)
    config = resolve_config(config, state, out)
    source = resolve_source(source, state, config)
    plan = make_plan(source, out, config)
    return Refinement(plan, state, progress, lines, on_eval).run()


class _Callback(BaseCallback):
    """Drives evaluation points, checkpoints and the progress bar from SB3's training loop."""

    def __init__(self, refinement: Refinement):
        super().__init__()
        self.refinement = refinement

    def _on_rollout_start(self) -> None:
        # A rollout boundary: the weights are the ones just updated, nothing is half-collected.
        self.refinement.boundary()

    def _on_step(self) -> bool:
        constraint = self.model.constraint
        if constraint is not None:
            pos = self.model.rollout_buffer.pos  # where SB3 stores this step, right after the callback
            starts = self.model._last_episode_starts  # SB3 stores it beside this step's observation
            constraint.on_step(pos, self.locals["infos"], self.locals["dones"], self.model.policy, starts)
        self.refinement.progress.step(self.model.num_timesteps, self.refinement.status())
        return True

    def _on_rollout_end(self) -> None:
        constraint = self.model.constraint
        if constraint is not None:
            constraint.end_rollout(self.model)
            constraint.log(self.model.logger)


class Refinement:
    """One refinement run: the model, its evaluation points and checkpoints."""

    def __init__(
        self, plan: Plan, state: dict[str, Any] | None, progress: bool, lines: bool, on_eval: EvalHook | None
    ):
        self.plan, self.cfg, self.out = plan, plan.config, plan.out
        self.checkpoints = Checkpoints(self.out)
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
        self.model = build_model(plan, start, self.out / "tb")
        if state is not None:
            self.checkpoints.restore(self.model, state, self.points)
        else:
            self.checkpoints.remove_stale(keep=set())
        e = cfg.eval
        self.evaluator = Evaluator(
            plan.arena,
            e.episodes,
            e.seed,
            plan.behavior,
            plan.rules,
            e.deterministic,
            plan.shield,
            e.both_modes,
            void_repeated_reload=plan.void_repeated_reload,
        )
        self.next_eval = 0 if not self.points else (self.points[-1].steps // e.every + 1) * e.every
        self.next_checkpoint = (start // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
        self.t0 = time.perf_counter()
        for name, why in plan.gated_only.items():
            self.progress.print(f"{name}: gated, not constrained: {why}")
        for note in plan.notes:
            self.progress.print(f"note: {note}")

    def status(self) -> str:
        """Short text for the progress bar."""
        if not self.points:
            return ""
        best = max(p.score(self.cfg.select) for p in self.points)  # what the gate ranks by
        warm = "  critic warm-up" if self.model.warming_up else ""
        lambdas = ""
        if self.model.constraint is not None and self.model.constraint.last:
            c = self.model.constraint
            lambdas = "".join(
                f"  λ {name} {lam:.2f} ({100 * rate:.1f}% broken)"
                for name, lam, rate in zip(c.names, c.last["lambda"], c.last["violation_rate"], strict=True)
            )
        return f"eval {self.points[-1].mean:.1f}  best {best:.1f}{warm}{lambdas}"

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
        last = self.points[-1] if self.points else None
        if last is not None and t <= model.critic_warmup_steps:
            # Every update so far trained the value head alone, so the policy acts as it did at the
            # last point, on the same seeds: its figures are those, and the rollouts are saved.
            summary, rules = dict(last.summary), {name: dict(r) for name, r in last.rules.items()}
        else:
            summary, rules = self.evaluator(model.policy, self.out)
        strength = model.bc.strength(t) if model.bc is not None else 0.0
        constraint = model.constraint.report() if model.constraint is not None else {}
        point = EvalPoint(t, summary, rules, strength, self.seconds(), constraint=constraint)
        self.points.append(point)
        self.checkpoints.keep_candidate(model.policy, point, self.points, self.cfg.select)
        if model.bc is not None and self.cfg.retain.boost > 0:
            model.bc.boost = 0.0 if point.passed else self.cfg.retain.boost
        write_evaluations_csv(self.out / EVALUATIONS, self.points)
        if hasattr(model, "_logger"):  # SB3 makes its logger when learn() starts
            for key in ("mean", "median", "max", "std", "kills", "friendly_kills", "wall_hits"):
                model.logger.record(f"eval/{key}", summary[key])
            for name, r in rules.items():
                if r["rate"] is not None:
                    model.logger.record(f"retention/{name}", r["rate"])
            for name, c in constraint.items():
                if c["violation_rate"] is not None:
                    model.logger.record(f"constraint/eval_violation_rate/{name}", c["violation_rate"])
            model.logger.dump(step=t)
        self.progress.evaluation(point)
        if self.on_eval is not None:
            self.on_eval(point)
        return point

    def checkpoint(self) -> None:
        """A resumable checkpoint of where the run is now."""
        source = str(self.plan.source.path) if self.plan.source is not None else None
        self.checkpoints.save(self.model, self.cfg, source, self.points, self.seconds())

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

    def _finish(self) -> Run:
        cfg, plan, model = self.cfg, self.plan, self.model
        train_seconds = self.seconds()
        selection = choose(self.points, cfg.select)
        self.checkpoints.load_weights(model.policy, selection.point)
        model.policy.set_training_mode(False)
        tests = final_tests(
            model.policy,
            self.out,
            plan.arena,
            plan.behavior,
            plan.rules,
            cfg.eval,
            plan.shield,
            void_repeated_reload=plan.void_repeated_reload,
        )
        test = tests[cfg.eval.deterministic]
        reference = None
        if plan.behavior is not None:
            reference = behavior_reference(
                plan.behavior, plan.arena, cfg.eval.final_episodes, cfg.eval.final_seed
            )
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
            "constraint": {
                "rules": [r.name for r in plan.constrained],
                "gated_only": plan.gated_only,
                "settings": cfg.to_dict()["constraint"] if plan.constrained else None,
                "at_selection": selection.point.constraint,
            },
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
                "dataset": dataset_provenance(plan.source) or None,
                "seed": cfg.seed,
            },
            model=model,
            void_repeated_reload=plan.void_repeated_reload,
        )
        self.checkpoints.remove()
        return run
