"""Checking a source against an authored behavior: the function the refinement gate calls, and its result.

A *source* is anything that acts in the arena: a policy run directory, another behavior file,
a :class:`~opfor.behavior.Behavior`, or any :class:`opfor.evaluate.Agent`. The *behavior* is the
authored reference: its ``retention:`` rules are checked, and it runs as the shadow beside the
source. :func:`evaluate_retention` rolls the source out once and returns a
:class:`RetentionResult` with the episodes' returns, every rule's rate and verdict, and shadow
agreement -- one call per evaluation point of a training run.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from opfor.arena import VOCABULARY, ArenaConfig, load_arena
from opfor.behavior import Behavior, load_behavior
from opfor.behavior.explain import fresh_copy
from opfor.errors import Diagnostic, Location, OpforError
from opfor.evaluate import Agent, BehaviorAgent, EpisodeResult, summarize
from opfor.retention.measures import Agreement, Transitions, agreement, occupancy, transitions
from opfor.retention.rules import Rule, RuleResult, apply_thresholds, evaluate_rules, load_rules
from opfor.retention.trace import Trace, record_trace


@dataclass
class Source:
    """Something to check: how to drive it and what to call it."""

    name: str
    kind: str  # "behavior", "policy" or "agent"
    path: str | None
    agent: Agent
    behavior: Behavior | None = None  # its own behavior, when it is one (its states are recorded too)
    arena: ArenaConfig | None = None  # the arena it was made for, when it knows (policy runs)


def load_source(
    spec: Source | Behavior | Agent | str | Path,
    name: str | None = None,
    stochastic: bool = False,
    seed: int = 0,
) -> Source:
    """A source from a run directory, a behavior file, a Behavior or an Agent.

    A run's policy takes its most probable action, or with ``stochastic`` samples its actions
    from a generator seeded by ``seed`` (as ``opfor eval --stochastic`` and refinement's sampled
    evaluation points do).
    """
    if isinstance(spec, Source):
        return spec
    if isinstance(spec, Behavior):
        return Source(name or spec.name, "behavior", spec.source, BehaviorAgent(spec), spec)
    if isinstance(spec, str | Path):
        path = Path(spec)
        if not path.exists():
            raise OpforError(Diagnostic(Location(str(path)), "no such run directory or behavior file"))
        if path.is_dir():
            return _load_run(path, name, stochastic, seed)
        behavior = load_behavior(path, VOCABULARY)
        return Source(name or behavior.name, "behavior", str(path), BehaviorAgent(behavior), behavior)
    if callable(getattr(spec, "act", None)) and callable(getattr(spec, "reset", None)):
        return Source(name or type(spec).__name__, "agent", None, spec)
    raise TypeError(f"cannot check {spec!r}: give a run dir, a behavior file, a Behavior or an Agent")


def _load_run(path: Path, name: str | None, stochastic: bool, seed: int) -> Source:
    from opfor.policies import PolicyAgent, load_run  # torch: only when a policy is checked

    run = load_run(path)
    agent = PolicyAgent(run, deterministic=not stochastic, seed=seed)
    label = name or (f"{path.name} (sampled)" if stochastic else path.name)
    return Source(label, "policy", str(path), agent, None, run.arena)


def load_reference(spec: Behavior | str | Path) -> Behavior:
    """The authored behavior whose rules are checked (a Behavior or a behavior file)."""
    return spec if isinstance(spec, Behavior) else load_behavior(spec, VOCABULARY)


def shadow_of(behavior: Behavior) -> Behavior:
    """A fresh instance of ``behavior`` to run beside a source (state is never shared).

    Built from the text the behavior was loaded from, not from its file: a designer saving an
    edit while a long refinement runs must not change (or stop) the checks at its evaluation points.
    """
    return fresh_copy(behavior)


def resolve_arena(arena: ArenaConfig | str | Path | None, *sources: Source) -> ArenaConfig:
    """The arena to check in: the one given, else the first source's own, else the kill-box."""
    if isinstance(arena, ArenaConfig):
        return arena
    if arena is not None:
        return load_arena(arena)
    return next((s.arena for s in sources if s.arena is not None), None) or ArenaConfig()


def arena_warnings(source: Source, arena: ArenaConfig) -> list[str]:
    """Differences between the arena a source was made for and the one it is checked in.

    A different sensor is an OpforError: a policy cannot read observations of another size.
    """
    if source.arena is None or source.arena == arena:
        return []
    if source.arena.sensor.rays != arena.sensor.rays:
        raise OpforError(
            f"{source.path or source.name}: made for an arena with {source.arena.sensor.rays} rays, "
            f"checked in '{arena.name}' with {arena.sensor.rays}",
            hint="check a policy in the arena it was trained for (leave out --arena)",
        )
    from opfor.policies import arena_differences

    diffs = arena_differences(source.arena, arena)
    return [f"{source.name} was made for another arena than the one it is checked in: {'; '.join(diffs)}"]


@dataclass
class RetentionResult:
    """One source checked against a behavior's rules over seeded episodes."""

    source: Source
    behavior: Behavior
    rules: list[RuleResult]
    agreement: Agreement
    transitions: Transitions
    trace: Trace
    seed: int
    warnings: list[str]

    @property
    def episodes(self) -> list[EpisodeResult]:
        """Per-episode stats of the rollout (the rows of ``opfor run`` / ``opfor eval``)."""
        return self.trace.episodes

    @property
    def summary(self) -> dict[str, float]:
        """The Table-2 summary of the returns (mean, median, max, std, ...)."""
        return summarize(self.trace.episodes)

    @property
    def passed(self) -> bool:
        """Every rule meets its threshold."""
        return all(r.passed for r in self.rules)

    @property
    def failures(self) -> list[str]:
        """Names of the rules that do not."""
        return [r.name for r in self.rules if not r.passed]

    @property
    def rates(self) -> dict[str, float | None]:
        """Each rule's rate (None for a rule never triggered)."""
        return {r.name: r.rate for r in self.rules}

    def rule(self, name: str) -> RuleResult:
        """One rule's result by name."""
        for r in self.rules:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def label_occupancy(self) -> dict[str, float]:
        """Share of decisions the behavior spends in each state on this source's trajectory."""
        names = self.trace.label_names
        return dict(zip(names, occupancy(self.trace.labels, len(names)).tolist(), strict=True))

    def to_json(self) -> dict[str, Any]:
        """Rules, agreement, transitions, occupancy and episodes as a JSON-ready dict."""
        ag = self.agreement
        return {
            "name": self.source.name,
            "kind": self.source.kind,
            "path": self.source.path,
            "passed": self.passed,
            "failures": self.failures,
            "warnings": self.warnings,
            "returns": self.summary,
            "rules": [r.to_json() for r in self.rules],
            "agreement": {
                "overall": ag.overall,
                "per_episode": ag.per_episode.tolist(),
                "per_label": [asdict(x) for x in ag.per_label],
                "confusion": ag.confusion.tolist(),
            },
            "transitions": {
                "counts": self.transitions.counts.tolist(),
                "rates": _nan_to_none(self.transitions.rates.tolist()),
                "action_share": self.transitions.action_share.tolist(),
            },
            "label_occupancy": self.label_occupancy,
            "episodes": [asdict(e) for e in self.episodes],
        }


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return None if isinstance(x, float) and x != x else x


def evaluate_retention(
    source: Source | Behavior | Agent | str | Path,
    behavior: Behavior | str | Path,
    arena: ArenaConfig | str | Path | None = None,
    episodes: int = 10,
    seed: int = 0,
    thresholds: Mapping[str, float] | None = None,
    rules: list[Rule] | None = None,
) -> RetentionResult:
    """Roll ``source`` out for ``episodes`` seeded episodes beside ``behavior`` and check its rules.

    ``thresholds`` overrides rule thresholds by name (``{"reload-on-forward": 0.95}``; an unknown
    name is an OpforError); ``rules`` replaces the behavior file's rules (pass the result of
    :func:`~opfor.retention.rules.load_rules` to skip re-parsing at every evaluation point).
    Episode ``k`` is reset with ``episode_seed(seed, k)``, as in ``opfor run`` and ``opfor eval``.
    """
    if episodes < 1:
        raise OpforError(f"episodes must be at least 1, got {episodes}")
    reference = load_reference(behavior)
    src = load_source(source)
    checked = apply_thresholds(rules if rules is not None else load_rules(reference), thresholds)
    used = resolve_arena(arena, src)
    warnings = arena_warnings(src, used)
    trace = record_trace(src.agent, shadow_of(reference), used, episodes, seed, own=src.behavior)
    return RetentionResult(
        source=src,
        behavior=reference,
        rules=evaluate_rules(checked, trace),
        agreement=agreement(trace),
        transitions=transitions(trace),
        trace=trace,
        seed=seed,
        warnings=warnings,
    )
