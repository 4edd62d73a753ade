"""Retention penalty: PPO's training reward, minus a cost at each decision that breaks a kept rule.

The gate (``--retain``) can only refuse a policy that lost an authored habit; BC (``--bc-strength``)
pulls the whole policy back towards the clone. A penalty instead puts the habit into the objective
PPO optimises: with ``retain.penalty`` X, every decision that violates one of the ``--retain``
per-decision rules costs X in the rewards PPO learns from -- a reload the arena charges 2 for is
kept when skipping it would cost more. The returns that are evaluated, selected on and reported
are the arena's own; the penalty only shapes training.

The rules are checked exactly as ``opfor retention`` checks them (:meth:`Rule.triggers_and_violations`
over a :class:`~opfor.retention.trace.Trace`), here on the last decisions of the episode after
each step, with the authored behavior running as the shadow beside the policy. A rule can be
checked at a decision only once everything it reads has happened, so rules that look ahead
(``next``, ``within``, ``throughout``) are refused.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from opfor.arena import ArenaConfig, PerceptReader
from opfor.behavior import Behavior
from opfor.behavior.expr import Binary, Call, Name, Node, Unary, parse_expr
from opfor.errors import OpforError
from opfor.evaluate import EpisodeResult
from opfor.retention.check import shadow_of
from opfor.retention.trace import Trace

_NO_EPISODE = [EpisodeResult(0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0)]


# Columns that describe a decision's place in its whole episode, which the last few decisions
# kept here do not know.
_EPISODE_POSITION = ("step", "last")


def _names(node: Node) -> set[str]:
    if isinstance(node, Name):
        return {node.name}
    if isinstance(node, Unary):
        return _names(node.operand)
    if isinstance(node, Binary):
        return _names(node.left) | _names(node.right)
    if isinstance(node, Call):
        return set().union(*(_names(arg) for arg in node.args))
    return set()


def penalised_rules(rules: list) -> list:
    """The per-decision rules among ``rules`` a penalty can check; OpforError for one it cannot."""
    step_rules = [r for r in rules if r.kind == "step"]
    keep_it = "or keep the rule in --retain without --retain-penalty"
    for rule in step_rules:
        if rule.horizon()[1] > 0:
            raise OpforError(
                f"{rule.location}: rule '{rule.name}' looks ahead ({rule.text}), so a decision that "
                "breaks it is known only later and cannot be penalised when it is taken",
                hint="penalise rules that read the present and the past (prev, becomes, recently), "
                + keep_it,
            )
        used = set().union(*(_names(parse_expr(t)) for t in (rule.when, rule.expect)))
        if position := sorted(used & set(_EPISODE_POSITION)):
            raise OpforError(
                f"{rule.location}: rule '{rule.name}' reads {', '.join(position)}, a decision's place in "
                "its whole episode, which the penalty does not track",
                hint=keep_it,
            )
    return step_rules


class RetentionPenalty(gym.Wrapper):
    """Subtracts ``penalty`` from the reward of each decision that violates one of ``rules``.

    Wraps a kill-box whose observation is the policy's window (its last row is the decision's
    observation). ``info["retention_penalty"]`` is what was subtracted at the step.
    """

    def __init__(self, env: gym.Env, rules: list, behavior: Behavior, penalty: float, arena: ArenaConfig):
        super().__init__(env)
        self.rules = rules
        self.penalty = penalty
        self.shadow = shadow_of(behavior)
        self.reader = PerceptReader(arena)
        # A decision's verdict needs the decisions its rules read before it, and one more.
        self.memory = 2 + max((r.horizon()[0] for r in rules), default=0)
        self.rows: deque[tuple[int, int, int, list[float], int, float]] = deque(maxlen=self.memory)
        self.percepts: list[float] = []
        self.step_in_episode = 0
        vocab = behavior.vocabulary
        self.names = (tuple(vocab.percepts), tuple(vocab.actions), tuple(behavior.labels))

    def reset(self, **kwargs: Any):
        """Start an episode: the shadow starts over too."""
        obs, info = self.env.reset(**kwargs)
        self.shadow.reset()
        self.rows.clear()
        self.percepts = self.reader.read(obs[-1])
        self.step_in_episode = 0
        return obs, info

    def step(self, action):
        """Step the arena; charge the penalty if the decision breaks a rule."""
        a = int(action)
        shadow_action = self.shadow.act(self.percepts)
        label = self.shadow.label_index
        obs, reward, terminated, truncated, info = self.env.step(action)
        events = int(self.env.unwrapped.last_events)
        self.rows.append((a, shadow_action, label, self.percepts, events, float(reward)))
        broken = sum(bool(self._violated(r)) for r in self.rules)
        cost = self.penalty * broken
        info["retention_penalty"] = cost
        self.percepts = self.reader.read(obs[-1])
        self.step_in_episode += 1
        return obs, float(reward) - cost, terminated, truncated, info

    def _violated(self, rule) -> bool:
        # The kept decisions as one episode: its first row is the episode's first decision only
        # when the episode is that short, which is also the only time it matters (prev() fills).
        rows = list(self.rows)
        percept_names, action_names, label_names = self.names
        trace = Trace(
            actions=np.array([r[0] for r in rows], np.int64),
            shadow=np.array([r[1] for r in rows], np.int64),
            labels=np.array([r[2] for r in rows], np.int64),
            percepts=np.array([r[3] for r in rows], float),
            events=np.array([r[4] for r in rows], np.int64),
            rewards=np.array([r[5] for r in rows], float),
            starts=np.array([0, len(rows)], np.int64),
            episodes=_NO_EPISODE,
            percept_names=percept_names,
            action_names=action_names,
            label_names=label_names,
        )
        _, bad = rule.triggers_and_violations(trace)
        return bool(bad[-1])
