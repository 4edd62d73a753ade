"""A shield for shipping (Alshiekh et al., AAAI 2018, "Safe Reinforcement Learning via Shielding").

A retained habit becomes a guarantee: at each decision where a per-decision rule would trigger and
the policy's action would break it, the authored behavior's action is taken instead (and if that
too would break a rule, the policy's most probable action that breaks none). The behavior runs
beside the policy on the same percepts, so its state and timers follow the trajectory; the rules
are checked by :class:`~opfor.refinement.online.DecisionChecker` before the action is taken.

- :class:`ShieldedAgent` wraps any :class:`opfor.evaluate.Agent` (a run's policy, say) for
  evaluation, retention reports and games driven from Python;
- :class:`ShieldWrapper` puts the shield into a training arena, so that ``opfor refine --shield``
  optimises the shielded policy: PPO learns from the action its policy proposed, and the arena
  answers the action the shield let through. A proposal the shield overrides is reported to the
  retention constraint as a broken rule (``info["retention_cost"]``), so the policy is charged for
  it: otherwise a breaking proposal costs nothing and PPO unlearns the habit behind the shield;
- :func:`shield_rules` picks and checks the rules (a rule that reads the decision's own outcome,
  looks ahead or is per episode cannot shield).

Every override is counted per rule (:class:`ShieldStats`): a shield that fires often says that the
policy did not learn the habit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from opfor.arena import ArenaConfig, PerceptReader
from opfor.behavior import Behavior
from opfor.errors import OpforError, did_you_mean
from opfor.refinement.online import DecisionChecker, decision_time_problem
from opfor.retention.check import shadow_of

if TYPE_CHECKING:
    from opfor.policies import PolicyAgent


def run_behavior(run, path: str | None = None) -> Behavior:
    """The behavior to shield a run with: ``path``, else the one its data was recorded with (its text)."""
    from opfor.arena import VOCABULARY
    from opfor.behavior import BUILDERS, load_behavior
    from opfor.errors import Diagnostics
    from opfor.yamlio import load_yaml_text

    if path:
        return load_behavior(path, VOCABULARY)
    recorded = (run.info.get("dataset") or {}).get("behavior") or {}
    if not recorded.get("text"):
        raise OpforError(
            f"{run.path}: names no recorded behavior to shield with",
            hint="give the behavior file with --behavior FILE",
        )
    diags = Diagnostics()
    source = recorded.get("source", "recorded behavior")
    behavior = BUILDERS[recorded["kind"]](
        load_yaml_text(recorded["text"], source), source, recorded["text"], VOCABULARY, diags
    )
    diags.raise_if_errors()
    return behavior


def shield_rules(behavior: Behavior, names: list[str]) -> list:
    """The behavior's per-decision rules named in ``names``; OpforError for one that cannot shield."""
    from opfor.retention import load_rules

    rules = {r.name: r for r in load_rules(behavior)}
    out = []
    for name in names:
        if name not in rules:
            raise OpforError(
                f"{behavior.source}: no retention rule '{name}'{did_you_mean(name, rules)}; "
                f"rules: {', '.join(rules) or 'none'}",
                hint="name rules of the behavior's retention: section",
            )
        rule = rules[name]
        if problem := decision_time_problem(rule, before_acting=True):
            raise OpforError(
                f"{rule.location}: {problem}, so a shield cannot check it before the action is taken",
                hint="shield rules that read the present decision's percepts and action and the past",
            )
        if uses := _outcomes_anywhere(rule):
            raise OpforError(
                f"{rule.location}: rule '{rule.name}' reads {', '.join(uses)}, outcomes a shield "
                "does not carry from one decision to the next",
                hint="shield rules over actions, states and percepts",
            )
        out.append(rule)
    if not out:
        raise OpforError(
            "--shield names no rule", hint="give per-decision rules of the behavior's retention:"
        )
    return out


def _outcomes_anywhere(rule) -> list[str]:
    from opfor.behavior.expr import parse_expr
    from opfor.refinement.online import OUTCOME, names_used

    used = set().union(*(names_used(parse_expr(t)) for t in (rule.when, rule.expect)))
    return sorted(used & set(OUTCOME))


@dataclass
class ShieldStats:
    """What the shield did: decisions seen, and overrides per rule."""

    rules: list[str]
    decisions: int = 0
    overrides: int = 0
    by_rule: dict[str, int] = field(default_factory=dict)
    unavoidable: int = 0  # decisions where every action broke a rule: the behavior's was taken

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict with the override rate."""
        return {
            "rules": self.rules,
            "decisions": self.decisions,
            "overrides": self.overrides,
            "override_rate": self.overrides / self.decisions if self.decisions else 0.0,
            "by_rule": dict(self.by_rule),
            "unavoidable": self.unavoidable,
        }


class Shield:
    """The shield's decision: the behavior as shadow, the recent decisions, and the override rule."""

    def __init__(self, behavior: Behavior, rules: list, n_actions: int):
        self.rules = rules
        self.shadow = shadow_of(behavior)
        self.checker = DecisionChecker(rules, behavior)
        self.n_actions = n_actions
        self.stats = ShieldStats([r.name for r in rules], by_rule={r.name: 0 for r in rules})
        # The last proposal's verdict per rule: (triggered, broken) had it been taken.
        self.proposal = (np.zeros(len(rules), bool), np.zeros(len(rules), bool))

    def reset(self) -> None:
        """A new episode."""
        self.shadow.reset()
        self.checker.reset()

    def filter(self, proposed: int, percepts: list[float], preference: np.ndarray | None = None) -> int:
        """The action to take when the policy proposes ``proposed`` (``preference``: its probabilities)."""
        shadow = self.shadow.act(percepts)
        label = self.shadow.label_index
        self.stats.decisions += 1
        action = proposed
        self.proposal = self.checker.verdict(proposed, shadow, label, percepts)
        broken = self.proposal[1]
        if broken.any():
            self.stats.overrides += 1
            for name, b in zip(self.stats.rules, broken, strict=True):
                self.stats.by_rule[name] += int(b)
            action = shadow
            if self.checker.would_break(shadow, shadow, label, percepts).any():
                order = (
                    np.argsort(-preference, kind="stable")
                    if preference is not None
                    else self._enabling_order(proposed, shadow, label, percepts)
                )
                ok = [
                    int(a)
                    for a in order
                    if not self.checker.would_break(int(a), shadow, label, percepts).any()
                ]
                if ok:
                    action = ok[0]
                else:
                    self.stats.unavoidable += 1
        self.checker.record(action, shadow, label, percepts, 0, 0.0)
        return action

    def _enabling_order(self, proposed: int, shadow: int, label: int, percepts: list[float]) -> list[int]:
        """Without the policy's probabilities (training): first the actions after which the proposal
        keeps every rule (a reload, before a step forward), so that the shield does not hold the arena
        in a loop of stand-ins the policy keeps proposing past (action 0 first would: a noop)."""
        enables = [
            not self.checker.would_break_after(a, proposed, shadow, label, percepts).any()
            for a in range(self.n_actions)
        ]
        return sorted(range(self.n_actions), key=lambda a: not enables[a])


class ShieldedAgent:
    """A policy's agent whose actions pass through a :class:`Shield` of the behavior's ``rules``."""

    def __init__(self, agent: PolicyAgent, behavior: Behavior, rules: list, n_actions: int = 7):
        self.agent = agent
        self.shield = Shield(behavior, rules, n_actions)

    @property
    def stats(self) -> ShieldStats:
        """Overrides so far."""
        return self.shield.stats

    def reset(self) -> None:
        """Start an episode: the agent, the shadow and the rules' memory."""
        self.agent.reset()
        self.shield.reset()

    def act(self, obs: np.ndarray, percepts: list[float]) -> int:
        """The agent's action, unless it would break a shielded rule."""
        proposed = self.agent.act(obs, percepts)
        taken = self.shield.filter(int(proposed), percepts, self.agent.last_action_probs)
        # The agent's repeated-reload check reads the action the arena took, not the one it proposed.
        self.agent.previous = taken
        return taken


class ShieldWrapper(gym.Wrapper):
    """A training arena behind the shield: the action proposed is filtered before the arena takes it.

    Wraps a kill-box whose observation is the policy's window (its last row is the decision's
    observation). ``info["shield_override"]`` is 1 at a decision the shield changed. ``charged``
    pairs a shielded rule's index with its index in ``info["retention_cost"]`` (the constraint's
    or the penalised rules, reported by :class:`~opfor.refinement.costs.RuleCosts` inside this
    wrapper, on the action taken); those entries are replaced by the verdict on the action
    *proposed*, and ``penalty`` is charged per rule the proposal broke (the action taken broke
    none that the shield could keep), so that a proposal the shield overrides costs what taking it
    would have.
    """

    def __init__(
        self,
        env: gym.Env,
        behavior: Behavior,
        rules: list,
        arena: ArenaConfig,
        charged: list[tuple[int, int]] | None = None,
        penalty: float = 0.0,
    ):
        super().__init__(env)
        self.shield = Shield(behavior, rules, int(env.action_space.n))
        self.charged = charged or []
        self.penalty = penalty
        self.reader = PerceptReader(arena)
        self.percepts: list[float] = []

    def reset(self, **kwargs: Any):
        """Start an episode: the shield starts over too."""
        obs, info = self.env.reset(**kwargs)
        self.shield.reset()
        self.percepts = self.reader.read(obs[-1])
        return obs, info

    def step(self, action):
        """Step the arena with the shielded action."""
        taken = self.shield.filter(int(action), self.percepts)
        obs, reward, terminated, truncated, info = self.env.step(taken)
        info["shield_override"] = float(taken != int(action))
        if self.charged:
            triggered, broken = self.shield.proposal
            charge = 0.0
            for k, j in self.charged:
                charge += self.penalty * (float(broken[k]) - float(info["retention_cost"][j]))
                info["retention_trigger"][j] = float(triggered[k])
                info["retention_cost"][j] = float(broken[k])
            if charge:
                reward = float(reward) - charge
                info["retention_penalty"] = info.get("retention_penalty", 0.0) + charge
            if broken.any():
                # The correction moves the proposal to what the shield let through.
                info["retention_allowed"] = np.eye(self.shield.n_actions, dtype=bool)[taken]
        self.percepts = self.reader.read(obs[-1])
        return obs, reward, terminated, truncated, info
