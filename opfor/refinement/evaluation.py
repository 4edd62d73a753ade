"""Evaluation points of a refinement, the retention gate that chooses among them, and ``evaluations.csv``.

At each evaluation point the policy is rolled out (most probable actions by default) on fixed seeds
(:func:`opfor.evaluate.rollout`, episode ``k`` reset with ``episode_seed(seed, k)``); with
``--retain`` rules the same rollout also runs the authored behavior as a shadow and checks the
rules (:func:`opfor.retention.evaluate_retention`), so return and retention are measured on the
very same episodes. :func:`choose` is the gate: the best-returning (or latest) point among those
meeting every requirement. With ``eval.both_modes`` a point also plays the same episodes in the
other mode, and a requirement is met only when it holds in both (PPO optimises the sampled policy,
and its habit can erode in sampled play while the most probable actions keep it).
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opfor.arena import VOCABULARY, ArenaConfig
from opfor.behavior import Behavior, load_behavior
from opfor.evaluate import BehaviorAgent, rollout, summarize
from opfor.policies import OpforPolicy, PolicyAgent, Run
from opfor.refinement.config import EvalConfig
from opfor.retention.rules import percent

EVALUATIONS = "evaluations.csv"

# evaluations.csv column for each summarize() key
CSV_COLUMNS = {
    "mean": "mean_return",
    "median": "median_return",
    "max": "max_return",
    "min": "min_return",
    "std": "std_return",
    "kills": "kills",
    "friendly_kills": "friendly_kills",
    "wall_hits": "wall_hits",
}

# evaluations.csv column prefix for each constraint figure of a point (one column per constrained rule)
CONSTRAINT_COLUMNS = {"lambda": "lambda", "violation": "violation_rate", "cost": "cost"}


def _cell(x: float | None) -> str:
    return "" if x is None else f"{x:.4f}"


@dataclass
class EvalPoint:
    """One evaluation of the policy during refinement."""

    steps: int
    summary: dict[str, float]
    rules: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> rate, threshold, passed, ...
    bc_strength: float = 0.0
    seconds: float = 0.0
    checkpoint: str | None = None  # the weights' file while the gate may still choose this point
    # constrained rule -> lambda now, training violation rate and cost per decision since the last point
    constraint: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def mean(self) -> float:
        """Mean return over the point's episodes."""
        return float(self.summary["mean"])

    def score(self, select: str) -> float:
        """What the gate ranks the point by: its mean return, or with ``best-both`` both modes' mean."""
        if select == "best-both":
            return (self.mean + float(self.summary["mean_other_mode"])) / 2
        return self.mean

    @property
    def passed(self) -> bool:
        """Every --retain requirement met (vacuously true without requirements)."""
        return all(r["passed"] for r in self.rules.values())

    @property
    def failures(self) -> list[str]:
        """``rule rate < threshold`` for each requirement not met (``rule (sampled) ...``: other mode)."""
        out = []
        for name, r in self.rules.items():
            other = r.get("other")
            if not r.get("passed_in_mode", r["passed"]):
                out.append(f"{name} {percent(r['rate'])} < {percent(r['threshold'])}")
            if other is not None and not other["passed"]:
                out.append(f"{name} ({other['mode']}) {percent(other['rate'])} < {percent(r['threshold'])}")
        return out

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (the inverse of :meth:`from_json`)."""
        return {
            "steps": self.steps,
            "summary": self.summary,
            "rules": self.rules,
            "passed": self.passed,
            "bc_strength": self.bc_strength,
            "seconds": self.seconds,
            "checkpoint": self.checkpoint,
            "constraint": self.constraint,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EvalPoint:
        """Rebuild from :meth:`to_json`."""
        return cls(
            steps=int(data["steps"]),
            summary=dict(data["summary"]),
            rules=dict(data["rules"]),
            bc_strength=float(data["bc_strength"]),
            seconds=float(data["seconds"]),
            checkpoint=data.get("checkpoint"),
            constraint=dict(data.get("constraint") or {}),
        )


def policy_agent(
    policy: OpforPolicy,
    arena: ArenaConfig,
    path: Path,
    deterministic: bool = True,
    seed: int = 0,
    *,
    void_repeated_reload: bool = False,
) -> PolicyAgent:
    """A :class:`PolicyAgent` over a live (training) policy, through the one history rule."""
    run = Run(path, {}, {}, arena, policy, {}, void_repeated_reload=void_repeated_reload)
    return PolicyAgent(run, deterministic=deterministic, seed=seed)


class Evaluator:
    """Rolls a policy out on fixed seeds; with rules, checks them on the same rollout."""

    def __init__(
        self,
        arena: ArenaConfig,
        episodes: int,
        seed: int,
        behavior: Behavior | None = None,
        rules: list | None = None,
        deterministic: bool = True,
        shield: list | None = None,
        both_modes: bool = False,
        *,
        void_repeated_reload: bool = False,
    ):
        self.arena, self.episodes, self.seed = arena, episodes, seed
        self.void_repeated_reload = void_repeated_reload
        self.behavior, self.rules = behavior, rules or []
        self.deterministic = deterministic
        self.shield = shield or []
        self.both_modes = both_modes

    def __call__(self, policy: OpforPolicy, path: Path) -> tuple[dict[str, float], dict[str, dict[str, Any]]]:
        """The Table-2 summary of the episodes' returns and each rule's verdict (both modes: module doc)."""
        summary, verdicts = self.play(policy, path, self.deterministic)
        if not self.both_modes:
            return summary, verdicts
        other_summary, other = self.play(policy, path, not self.deterministic)
        mode = "sampled" if self.deterministic else "argmax"
        for name, v in verdicts.items():
            o = other[name]
            v["other"] = {"mode": mode, "rate": o["rate"], "triggers": o["triggers"], "passed": o["passed"]}
            v["passed_in_mode"], v["passed"] = v["passed"], v["passed"] and o["passed"]
        return {**summary, "mean_other_mode": other_summary["mean"]}, verdicts

    def play(
        self, policy: OpforPolicy, path: Path, deterministic: bool
    ) -> tuple[dict[str, float], dict[str, dict[str, Any]]]:
        """The summary and verdicts of the episodes played in one mode."""
        was_training = policy.training
        policy.set_training_mode(False)
        # Sampled actions draw from a generator seeded by the evaluation seed: same seeds, same episodes.
        agent = policy_agent(
            policy, self.arena, path, deterministic, self.seed, void_repeated_reload=self.void_repeated_reload
        )
        if self.shield:
            from opfor.refinement.shield import ShieldedAgent

            agent = ShieldedAgent(agent, self.behavior, self.shield)
        try:
            if not self.rules:
                summary = summarize(rollout(agent, self.arena, self.episodes, self.seed))
                return self._with_shield(summary, agent), {}
            from opfor.retention import evaluate_retention

            result = evaluate_retention(
                agent, self.behavior, self.arena, self.episodes, self.seed, rules=self.rules
            )
            # A requirement never checked at a point is not met there: a policy must not pass the
            # gate by avoiding the situation a rule is about (never moving forward, say).
            verdicts = {
                r.name: {
                    "rate": r.rate,
                    "threshold": r.threshold,
                    "passed": r.passed and r.triggers > 0,
                    "triggers": r.triggers,
                }
                for r in result.rules
            }
            return self._with_shield(result.summary, agent), verdicts
        finally:
            policy.set_training_mode(was_training)

    def _with_shield(self, summary: dict[str, float], agent) -> dict[str, float]:
        if not self.shield:
            return summary
        stats = agent.stats.to_json()
        return {
            **summary,
            "shield_overrides": stats["overrides"],
            "shield_override_rate": stats["override_rate"],
        }


def final_tests(
    policy: OpforPolicy,
    path: Path,
    arena: ArenaConfig,
    behavior: Behavior | None,
    rules: list,
    e: EvalConfig,
    shield: list | None = None,
    *,
    void_repeated_reload: bool = False,
) -> dict[bool, dict[str, Any]]:
    """The chosen policy's test on ``e.final_episodes`` of ``e.final_seed``, keyed by ``deterministic``.

    In the evaluation mode the run selected with, and in the other mode beside it: PPO optimises
    the sampled policy; the most probable action is what 'opfor eval' scores.
    """
    tests = {}
    for deterministic in (e.deterministic, not e.deterministic):
        test_eval = Evaluator(
            arena,
            e.final_episodes,
            e.final_seed,
            behavior,
            rules,
            deterministic,
            shield,
            void_repeated_reload=void_repeated_reload,
        )
        summary, verdicts = test_eval(policy, path)
        tests[deterministic] = {
            "episodes": e.final_episodes,
            "seed": e.final_seed,
            "deterministic": deterministic,
            **summary,
            "retention": verdicts,
        }
    return tests


def behavior_reference(behavior: Behavior, arena: ArenaConfig, episodes: int, seed: int) -> dict[str, Any]:
    """The authored behavior's summary on the test's episodes (a fresh copy, so no state carries over)."""
    fresh = load_behavior(behavior.source, VOCABULARY)
    ref = summarize(rollout(BehaviorAgent(fresh), arena, episodes, seed))
    return {"behavior": fresh.name, "path": fresh.source, "sha256": fresh.sha256, **ref}


@dataclass(frozen=True)
class Selection:
    """Which evaluation point became the final policy, and why."""

    point: EvalPoint
    gate_passed: bool
    reason: str
    rejected: list[dict[str, Any]]  # better-returning points the gate refused, with what they failed

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict for metrics.json."""
        return {
            "steps": self.point.steps,
            "mean": self.point.mean,
            "gate_passed": self.gate_passed,
            "reason": self.reason,
            "rejected": self.rejected,
        }


def choose(points: list[EvalPoint], select: str = "best") -> Selection:
    """The gate: the best-returning (``select`` best, best-both) or latest point meeting every requirement.

    Ties go to the earlier point. When no point meets every requirement, the same choice is made
    over all points and ``gate_passed`` is False.
    """
    if not points:
        raise ValueError("no evaluation points to choose from")
    gated = any(p.rules for p in points)
    passing = [p for p in points if p.passed]
    pool = passing or points

    def pick(pool: list[EvalPoint]) -> EvalPoint:
        if select == "last":
            return pool[-1]
        return max(pool, key=lambda p: (p.score(select), -p.steps))

    chosen = pick(pool)
    what = {"best": "highest mean return", "best-both": "highest mean return over both modes"}.get(
        select, "latest"
    )
    where = f"{len(points)} evaluation points"
    if not gated:
        reason = f"the {what} of {where}"
    elif passing:
        reason = f"the {what} of the {len(passing)} of {where} that meet every --retain requirement"
    else:
        reason = f"no evaluation point meets every --retain requirement; the {what} of all {where}"
    rejected = [
        {"steps": p.steps, "mean": p.mean, "failed": p.failures}
        for p in points
        if not p.passed
        and passing
        and (p.steps > chosen.steps if select == "last" else p.score(select) > chosen.score(select))
    ]
    if rejected:
        reason += "; refused " + ", ".join(f"step {r['steps']} ({'; '.join(r['failed'])})" for r in rejected)
    return Selection(chosen, bool(passing) or not gated, reason, rejected)


def _other_mode_cells(point: EvalPoint, rule_names: list[str]) -> list[str]:
    """A point's mean return and rules' rates in the other mode (``eval.both_modes``)."""
    rates = [point.rules.get(n, {}).get("other", {}).get("rate") for n in rule_names]
    return [_cell(point.summary.get("mean_other_mode")), *(_cell(r) for r in rates)]


def write_evaluations_csv(path: Path, points: list[EvalPoint]) -> None:
    """Write every evaluation point as one row of ``evaluations.csv`` (tmp + rename)."""
    rule_names = list(dict.fromkeys(name for p in points for name in p.rules))
    constrained = list(dict.fromkeys(name for p in points for name in p.constraint))
    both = any("mean_other_mode" in p.summary for p in points)
    header = ["steps", "episodes", *CSV_COLUMNS.values(), *(f"rate:{n}" for n in rule_names)]
    if both:
        header += ["mean_return_other_mode", *(f"rate_other_mode:{n}" for n in rule_names)]
    header += [f"{key}:{n}" for n in constrained for key in CONSTRAINT_COLUMNS]
    shielded = any("shield_override_rate" in p.summary for p in points)
    header += ["shield_override_rate"] if shielded else []
    header += ["passed", "bc_strength", "seconds"]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for p in points:
        rates = [p.rules.get(n, {}).get("rate") for n in rule_names]
        writer.writerow(
            [
                p.steps,
                int(p.summary["episodes"]),
                *(f"{p.summary[c]:.4f}" for c in CSV_COLUMNS),
                *("" if r is None else f"{r:.4f}" for r in rates),
                *(_other_mode_cells(p, rule_names) if both else []),
                *(
                    _cell(p.constraint.get(n, {}).get(key))
                    for n in constrained
                    for key in CONSTRAINT_COLUMNS.values()
                ),
                *([_cell(p.summary.get("shield_override_rate"))] if shielded else []),
                int(p.passed),
                f"{p.bc_strength:.4f}",
                f"{p.seconds:.1f}",
            ]
        )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
