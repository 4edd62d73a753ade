"""Per-decision retention rules checked as an episode runs: the signal of the penalty, constraint, shield.

``opfor retention`` checks rules over a whole recorded :class:`~opfor.retention.trace.Trace`.
Training and shielding need the verdict *at* a decision: did the decision just taken break a
rule (the penalty's charge, the constraint's cost), and would this candidate action break one
(the shield)? :class:`DecisionChecker` keeps the last few decisions of the running episode and
checks the rules exactly as ``opfor retention`` does (:meth:`Rule.triggers_and_violations`), on a
trace of those decisions, with the authored behavior's action and state beside each.

A rule can be checked at a decision only when everything it reads is known then:
:func:`decision_time_problem` says why one cannot (it looks ahead, or reads a decision's place in
its whole episode; for the shield, also the decision's own outcome).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from opfor.behavior import Behavior
from opfor.behavior.expr import Binary, Call, Name, Node, Unary, parse_expr
from opfor.evaluate import EpisodeResult
from opfor.retention.trace import EVENTS, Trace

_NO_EPISODE = [EpisodeResult(0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0)]

# Columns that describe a decision's place in its whole episode, which the last few decisions
# kept here do not know.
EPISODE_POSITION = ("step", "last")
# Columns that are the decision's own outcome: known after it is taken, not before.
OUTCOME = (*EVENTS, "reward")


def names_used(node: Node) -> set[str]:
    """Every name an expression reads."""
    if isinstance(node, Name):
        return {node.name}
    if isinstance(node, Unary):
        return names_used(node.operand)
    if isinstance(node, Binary):
        return names_used(node.left) | names_used(node.right)
    if isinstance(node, Call):
        return set().union(*(names_used(arg) for arg in node.args))
    return set()


def _outcome_now(node: Node, shift: int = 0) -> set[str]:
    """Outcome names read at the current decision itself (not under a ``prev``)."""
    if isinstance(node, Name):
        return {node.name} & set(OUTCOME) if shift == 0 else set()
    if isinstance(node, Unary):
        return _outcome_now(node.operand, shift)
    if isinstance(node, Binary):
        return _outcome_now(node.left, shift) | _outcome_now(node.right, shift)
    if isinstance(node, Call):
        if node.name == "prev":
            return _outcome_now(node.args[0], shift + 1)
        # becomes/changed/recently read the current decision too.
        return set().union(*(_outcome_now(arg, shift) for arg in node.args))
    return set()


def decision_time_problem(rule, before_acting: bool = False) -> str | None:
    """Why ``rule`` cannot be checked at the decision it is about (None: it can).

    ``before_acting``: the verdict is needed before the action is taken (the shield), so the
    rule may not read the decision's own outcome either.
    """
    if rule.kind != "step":
        return f"rule '{rule.name}' is per episode, known only when the episode ends"
    if rule.horizon()[1] > 0:
        return (
            f"rule '{rule.name}' looks ahead ({rule.text}), so a decision that breaks it is known only later"
        )
    trees = [parse_expr(t) for t in (rule.when, rule.expect)]
    used = set().union(*(names_used(t) for t in trees))
    if position := sorted(used & set(EPISODE_POSITION)):
        return (
            f"rule '{rule.name}' reads {', '.join(position)}, a decision's place in its whole episode, "
            "which is not tracked while it runs"
        )
    if before_acting and (outcome := sorted(set().union(*(_outcome_now(t) for t in trees)))):
        return (
            f"rule '{rule.name}' reads {', '.join(outcome)}, the outcome of the decision itself, "
            "which is known only after the action is taken"
        )
    return None


class DecisionChecker:
    """The last decisions of one running episode, and the per-decision rules checked on them.

    Call :meth:`reset` at each episode start and :meth:`record` after each decision; :meth:`check`
    gives each rule's verdict on the latest decision, :meth:`would_break` a candidate's.
    """

    def __init__(self, rules: list, behavior: Behavior):
        self.rules = rules
        # A decision's verdict needs the decisions its rules read before it, and one more.
        self.memory = 2 + max((r.horizon()[0] for r in rules), default=0)
        self.rows: deque[tuple[int, int, int, list[float], int, float]] = deque(maxlen=self.memory)
        vocab = behavior.vocabulary
        self.names = (tuple(vocab.percepts), tuple(vocab.actions), tuple(behavior.labels))

    def reset(self) -> None:
        """A new episode: nothing before it."""
        self.rows.clear()

    def record(
        self, action: int, shadow: int, label: int, percepts: list[float], events: int, reward: float
    ) -> None:
        """The decision just taken: its action, the behavior's action and state, percepts and outcome."""
        self.rows.append((action, shadow, label, percepts, events, reward))

    def check(self) -> tuple[np.ndarray, np.ndarray]:
        """Per rule, whether it triggered at the latest decision and whether that decision broke it."""
        return self._verdicts(list(self.rows))

    def would_break(self, action: int, shadow: int, label: int, percepts: list[float]) -> np.ndarray:
        """Per rule, whether taking ``action`` now would break it (outcome unknown: no events)."""
        return self.verdict(action, shadow, label, percepts)[1]

    def verdict(
        self, action: int, shadow: int, label: int, percepts: list[float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per rule, whether taking ``action`` now would trigger it and whether it would break it."""
        return self._verdicts([*self.rows, (action, shadow, label, percepts, 0, 0.0)][-self.memory :])

    def would_break_after(
        self, first: int, action: int, shadow: int, label: int, percepts: list[float]
    ) -> np.ndarray:
        """Per rule, whether ``action`` would break it at the next decision if ``first`` were taken now."""
        rows = [
            *self.rows,
            (first, shadow, label, percepts, 0, 0.0),
            (action, shadow, label, percepts, 0, 0.0),
        ]
        return self._verdicts(rows[-self.memory :])[1]

    def breaking(self, n_actions: int, shadow: int, label: int, percepts: list[float]) -> np.ndarray:
        """``(n_actions, rules)``: whether taking each action now would break each rule (outcome unknown).

        :meth:`would_break` of every action at once: one trace whose episodes are the kept
        decisions, each followed by one candidate, so each rule is evaluated once, not per action.
        """
        out = np.zeros((n_actions, len(self.rules)), bool)
        if not self.rules:
            return out
        rows = [*self.rows][-(self.memory - 1) :]
        n = len(rows) + 1

        def column(i: int, now, dtype) -> np.ndarray:
            """Field ``i`` of the kept decisions, then ``now`` at the candidate's, once per candidate."""
            return np.tile(np.array([*(r[i] for r in rows), now], dtype), n_actions)

        actions = column(0, 0, np.int64).reshape(n_actions, n)
        actions[:, -1] = np.arange(n_actions)
        percept_names, action_names, label_names = self.names
        trace = Trace(
            actions=actions.ravel(),
            shadow=column(1, shadow, np.int64),
            labels=column(2, label, np.int64),
            percepts=np.tile(np.array([*(r[3] for r in rows), percepts], float), (n_actions, 1)),
            events=column(4, 0, np.int64),
            rewards=column(5, 0.0, float),
            starts=np.arange(n_actions + 1, dtype=np.int64) * n,
            episodes=_NO_EPISODE * n_actions,
            percept_names=percept_names,
            action_names=action_names,
            label_names=label_names,
        )
        for i, rule in enumerate(self.rules):
            out[:, i] = rule.triggers_and_violations(trace)[1][n - 1 :: n]
        return out

    def continuation_breaks(self, branches: list[list[tuple]]) -> list[np.ndarray]:
        """Per branch (rows as :meth:`record` takes them, each continuing the kept decisions), a
        ``(len(branch), rules)`` array of whether each of its decisions broke each rule."""
        if not branches:
            return []
        kept = [*self.rows][-(self.memory - 1) :]
        episodes = [[*kept, *branch] for branch in branches]
        trace = self._trace([r for episode in episodes for r in episode], [len(e) for e in episodes])
        broken = np.stack([rule.triggers_and_violations(trace)[1] for rule in self.rules], axis=1)
        ends = np.cumsum([len(e) for e in episodes])
        return [broken[end - len(branch) : end] for end, branch in zip(ends, branches, strict=True)]

    def allowed_instead(self, n_actions: int) -> np.ndarray:
        """Which actions, taken in place of the latest decision's, would have broken no rule."""
        *before, (_, shadow, label, percepts, _, _) = self.rows
        return np.array(
            [
                not self._verdicts([*before, (a, shadow, label, percepts, 0, 0.0)])[1].any()
                for a in range(n_actions)
            ]
        )

    def _trace(self, rows: list, lengths: list[int]) -> Trace:
        """``rows`` (as :meth:`record` takes them) as a trace of episodes of ``lengths``."""
        percept_names, action_names, label_names = self.names
        return Trace(
            actions=np.array([r[0] for r in rows], np.int64),
            shadow=np.array([r[1] for r in rows], np.int64),
            labels=np.array([r[2] for r in rows], np.int64),
            percepts=np.array([r[3] for r in rows], float),
            events=np.array([r[4] for r in rows], np.int64),
            rewards=np.array([r[5] for r in rows], float),
            starts=np.cumsum([0, *lengths]).astype(np.int64),
            episodes=_NO_EPISODE * len(lengths),
            percept_names=percept_names,
            action_names=action_names,
            label_names=label_names,
        )

    def _verdicts(self, rows: list) -> tuple[np.ndarray, np.ndarray]:
        # The kept decisions as one episode: its first row is the episode's first decision only
        # when the episode is that short, which is also the only time it matters (prev() fills).
        trace = self._trace(rows, [len(rows)])
        triggered = np.zeros(len(self.rules), bool)
        broken = np.zeros(len(self.rules), bool)
        for i, rule in enumerate(self.rules):
            trig, bad = rule.triggers_and_violations(trace)
            triggered[i], broken[i] = bool(trig[-1]), bool(bad[-1])
        return triggered, broken
