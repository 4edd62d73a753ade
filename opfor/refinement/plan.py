"""What a refinement works with: the source run, arena, policy, BC dataset, behavior and rules.

:func:`make_plan` resolves them once, from the source run (or ``from_scratch``) and the settings,
before anything is written: a missing dataset, a dataset that is not the clone's, an authored
behavior that cannot be found or a ``--retain`` rule that does not exist is an error here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.errors import OpforError
from opfor.policies import PolicyConfig, Run, load_run
from opfor.refinement.config import RefineConfig
from opfor.refinement.online import decision_time_problem


@dataclass
class Plan:
    """What a refinement works with, resolved from the source run and the config."""

    config: RefineConfig
    out: Path
    source: Run | None
    arena: ArenaConfig
    policy_config: PolicyConfig
    dataset: Any  # opfor.data.Dataset for the BC loss, or None
    behavior: Behavior | None  # the authored behavior: shadow of the gate, reference of the test
    rules: list  # the --retain requirements (opfor.retention.Rule), thresholds applied
    constrained: list = field(default_factory=list)  # the rules PPO is constrained by
    gated_only: dict[str, str] = field(default_factory=dict)  # rule -> why it is only gated
    shield: list = field(default_factory=list)  # the rules the shield enforces
    notes: list[str] = field(default_factory=list)  # printed once before training

    @property
    def void_repeated_reload(self) -> bool:
        """Whether agents of this refinement redraw a reload right after a reload: the source's."""
        return self.source is not None and self.source.void_repeated_reload


def resolve_source(
    source: str | Path | Run | None, state: dict[str, Any] | None, cfg: RefineConfig
) -> Run | None:
    """The run to refine: ``source``, else the one the checkpoint ``state`` started from (None: scratch)."""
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


def make_plan(source: Run | None, out: Path, cfg: RefineConfig) -> Plan:
    """Resolve the arena, policy, dataset, behavior and rules of refining ``source`` into ``out``."""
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
    constrained, gated_only = [], {}
    if cfg.retain.constrain:
        for rule in rules:
            if problem := decision_time_problem(rule):
                gated_only[rule.name] = problem
            else:
                constrained.append(rule)
    if cfg.constraint.expected_cost > 0:
        for rule in constrained:
            if problem := decision_time_problem(rule, before_acting=True):
                raise OpforError(
                    f"{rule.location}: {problem}, so the expected cost cannot price the actions not taken",
                    hint="leave --expected-cost at 0, or name rules that read only the past in --retain",
                )
    shield = []
    if cfg.shield:
        from opfor.refinement.shield import shield_rules

        shield = shield_rules(behavior, cfg.shield)
        if cfg.retain.constrain:
            # PPO learns from the action it proposed: a proposal the shield overrides is charged as a
            # broken rule, at the rule's --retain threshold, else its own.
            constrained += [r for r in shield if r.name not in {c.name for c in constrained}]
    notes = [note] if (note := reused_selection_episodes(source, cfg)) else []
    return Plan(
        config=cfg,
        out=out,
        source=source,
        arena=arena,
        policy_config=policy_config,
        dataset=dataset,
        behavior=behavior,
        rules=rules,
        constrained=constrained,
        gated_only=gated_only,
        shield=shield,
        notes=notes,
    )


def reused_selection_episodes(source: Run | None, cfg: RefineConfig) -> str | None:
    """A note when ``source`` is a refined run chosen on the episodes this refinement's gate plays."""
    if source is None or source.info.get("made_by") != "opfor refine":
        return None
    made = source.config.get("refine", {})
    chosen_on = made.get("eval", {}).get("seed")
    if made.get("select") == "last" or chosen_on != cfg.eval.seed:
        return None
    # The gate's first point is the source itself. It was the best of its own run's points on these
    # episodes, so its score there is high partly by the draw, and later points must beat that draw.
    return (
        f"{source.path} was chosen on the evaluation episodes of seed {chosen_on}, which this gate plays "
        "too: its first point (the source) scores high there partly by that choice; --eval-seed N "
        "(not a test seed) gives the gate fresh episodes"
    )


def dataset_provenance(source: Run | None) -> dict[str, Any]:
    """The dataset a source run was cloned from, as its run.json records it ({} if none)."""
    return (source.info.get("dataset") or {}) if source is not None else {}


def _bc_dataset(source: Run | None, cfg: RefineConfig, arena: ArenaConfig):
    from opfor.clone import check_dataset
    from opfor.data import load_dataset

    recorded = dataset_provenance(source)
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
    recorded = dataset_provenance(source).get("behavior") or (
        dataset.meta.get("behavior") if dataset else None
    )
    path = (recorded or {}).get("path")
    if path and Path(path).is_file():
        return load_behavior(path, VOCABULARY)
    if cfg.retain.rules or cfg.shield:
        option = "--retain" if cfg.retain.rules else "--shield"
        raise OpforError(
            f"{option} checks the rules of the authored behavior, and "
            + (f"the recorded one ({path}) is not on disk" if path else "this run names none"),
            hint="give the behavior file with --behavior FILE",
        )
    return None


def _requirements(behavior: Behavior, cfg: RefineConfig) -> list:
    from opfor.retention import apply_thresholds, load_rules, parse_retain

    wanted = dict(parse_retain(text) for text in cfg.retain.rules)
    rules = load_rules(behavior, cfg.retain.rules_files)
    return [r for r in apply_thresholds(rules, wanted) if r.name in wanted]
