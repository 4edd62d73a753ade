"""The rules' costs during training: which decisions break a kept rule, in ``info``, and the penalty.

The gate (``--retain``) can only refuse a policy that lost an authored habit; BC (``--bc-strength``)
pulls the whole policy back towards the clone. :class:`RuleCosts` puts the habit into training
itself: after each step it reports, per per-decision ``--retain`` rule, whether the decision
triggered the rule and whether it broke it (``info["retention_trigger"]``,
``info["retention_cost"]``: 1 at a decision that breaks it, 0 elsewhere; at such a decision
``info["retention_allowed"]``, the actions the correction step moves it to: the behavior's when it
breaks none in its place, else all that do; with ``price_actions``, at every decision
``info["retention_breaking"]``, ``(actions, rules)``: which actions would have broken which rule
there, what the constraint's expected cost is made of). The constraint
(:mod:`opfor.refinement.constraint`) learns from those costs; with ``retain.penalty`` X, every
broken rule also costs X in the rewards PPO learns from (``info["retention_penalty"]``) -- a
reload the arena charges 2 for is kept when skipping it would cost more. The returns that are
evaluated, selected on and reported are the arena's own; costs and penalty only shape training.

The rules are checked by :class:`~opfor.refinement.online.DecisionChecker`, exactly as
``opfor retention`` checks them, with the authored behavior running as the shadow beside the
policy; rules whose verdict is not known at the decision (:func:`decision_time_problem`) are refused.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from opfor.arena import ArenaConfig, PerceptReader
from opfor.behavior import Behavior
from opfor.errors import OpforError
from opfor.refinement.online import DecisionChecker, decision_time_problem
from opfor.retention.check import shadow_of


def penalised_rules(rules: list) -> list:
    """The per-decision rules among ``rules`` a penalty can check; OpforError for one it cannot."""
    step_rules = [r for r in rules if r.kind == "step"]
    for rule in step_rules:
        if problem := decision_time_problem(rule):
            raise OpforError(
                f"{rule.location}: {problem}, so it cannot be penalised when the decision is taken",
                hint="penalise rules that read the present and the past (prev, becomes, recently), "
                "or keep the rule in --retain without --retain-penalty",
            )
    return step_rules


def correction_target(allowed: np.ndarray, behavior_action: int) -> np.ndarray:
    """The actions a decision that broke a rule is corrected towards: the behavior's, when it keeps
    every rule there, else every action that does (an arbitrary one of those, say a dry fire, can
    be worse than the break: the behavior's is the authored answer)."""
    if allowed[behavior_action]:
        target = np.zeros_like(allowed)
        target[behavior_action] = True
        return target
    return allowed


class RuleCosts(gym.Wrapper):
    """Reports each rule's trigger and cost per step; subtracts ``penalty`` per broken rule from the reward.

    Wraps a kill-box whose observation is the policy's window (its last row is the decision's
    observation). ``info["retention_penalty"]`` is what was subtracted at the step.
    """

    def __init__(
        self,
        env: gym.Env,
        rules: list,
        behavior: Behavior,
        penalty: float,
        arena: ArenaConfig,
        price_actions: bool = False,
    ):
        super().__init__(env)
        self.rules = rules
        self.penalty = penalty
        self.price_actions = price_actions
        self.shadow = shadow_of(behavior)
        self.reader = PerceptReader(arena)
        self.checker = DecisionChecker(rules, behavior)
        self.percepts: list[float] = []

    def reset(self, **kwargs: Any):
        """Start an episode: the shadow starts over too."""
        obs, info = self.env.reset(**kwargs)
        self.shadow.reset()
        self.checker.reset()
        self.percepts = self.reader.read(obs[-1])
        return obs, info

    def step(self, action):
        """Step the arena; report the rules' verdicts on the decision, charge the penalty."""
        shadow_action = self.shadow.act(self.percepts)
        label = self.shadow.label_index
        n_actions = int(self.action_space.n)
        if self.price_actions:
            breaking = self.checker.breaking(n_actions, shadow_action, label, self.percepts)
        obs, reward, terminated, truncated, info = self.env.step(action)
        events = int(self.env.unwrapped.last_events)
        self.checker.record(int(action), shadow_action, label, self.percepts, events, float(reward))
        triggered, broken = self.checker.check()
        cost = self.penalty * int(broken.sum())
        info["retention_trigger"] = triggered.astype(np.float32)
        info["retention_cost"] = broken.astype(np.float32)
        info["retention_penalty"] = cost
        if self.price_actions:
            info["retention_breaking"] = breaking
        if broken.any():
            # Where the constraint's correction step moves the policy's probability to.
            info["retention_allowed"] = correction_target(
                self.checker.allowed_instead(n_actions), shadow_action
            )
        self.percepts = self.reader.read(obs[-1])
        return obs, float(reward) - cost, terminated, truncated, info
