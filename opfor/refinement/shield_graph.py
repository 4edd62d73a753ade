"""The shield as one torch module, so ``opfor export --shield`` puts it into the ONNX graph with the policy.

A game engine that loads the exported file runs no opfor code: the graph computes the percepts
from the observation, steps the authored state machine (its state, ``time_in_state`` and pending
``on_enter`` action are inputs and outputs, carried by the engine from one decision to the next
like the observation window), checks the shielded rules for every candidate action against the
last decisions (also carried: the ``history`` input), and overrides the policy's action exactly
as :class:`~opfor.refinement.shield.Shield` does in Python.

Three compilers, each a mirror of the Python semantics it replaces (the export's check holds
them equal action for action on a rollout):

- :class:`Percepts`: ``opfor.arena.percepts._percepts`` in float64 tensor ops;
- :class:`StateMachineStep`: one decision of :class:`opfor.behavior.fsm.StateMachine`, its
  transition conditions compiled from the same parsed expressions;
- :class:`RuleCheck`: the shielded rules (the past-only part of the rule language: ``prev``,
  ``becomes``, ``changed``, ``recently``, ``in_state``) over a window of the last decisions and
  every candidate action at once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from opfor.arena import ArenaConfig
from opfor.behavior import Behavior
from opfor.behavior.expr import Binary, Call, Name, Node, Num, Unary, parse_expr
from opfor.errors import OpforError
from opfor.retention.lang import ACTION, CONDITION, NUMBER, STATE, SYMBOL

Fn = Callable[[dict[str, torch.Tensor]], torch.Tensor]
_FILL = {CONDITION: 0.0, NUMBER: float("nan"), ACTION: -1.0, STATE: -1.0}


class Percepts(nn.Module):
    """The percepts of observations ``(B, obs_dim)``, as ``PerceptReader`` computes them, ``(B, P)``."""

    def __init__(self, arena: ArenaConfig):
        super().__init__()
        s = arena.sensor
        self.rays, self.range, self.magazine = s.rays, float(s.range), float(arena.weapon.magazine)
        self.block_frac, self.block_rays = s.block_distance / s.range, s.block_rays

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Percept values in ``PERCEPT_NAMES`` order (float64)."""
        obs = obs.double()
        rays, centre = self.rays, self.rays // 2
        ray = obs[:, : 5 * rays].reshape(-1, rays, 5)
        dist, kind_none, enemy, friend = (ray[:, :, i] for i in range(4))
        c = ray[:, centre]
        lo, hi = centre - self.block_rays, centre + self.block_rays + 1
        blocked = ((kind_none[:, lo:hi] == 0) & (dist[:, lo:hi] < self.block_frac)).any(1).double()
        zero = torch.zeros_like(obs[:, 0])
        left = slice(0, centre)
        right = slice(centre + 1, rays)
        el = enemy[:, left].amax(1) if centre > 0 else zero
        er = enemy[:, right].amax(1) if centre + 1 < rays else zero
        fl = friend[:, left].amax(1) if centre > 0 else zero
        fr = friend[:, right].amax(1) if centre + 1 < rays else zero
        nearest = torch.where(enemy > 0, dist, torch.ones_like(dist)).amin(1).clamp(max=1.0)
        ammo = torch.round(obs[:, 5 * rays] * self.magazine)
        return torch.stack(
            [
                c[:, 2],
                c[:, 3],
                c[:, 4],
                blocked,
                el,
                er,
                fl,
                fr,
                enemy.sum(1),
                friend.sum(1),
                nearest * self.range,
                c[:, 0] * self.range,
                ammo,
                (ammo == 0).double(),
                (ammo == self.magazine).double(),
                obs[:, 5 * rays + 1],
            ],
            dim=1,
        )


# The grammar's arithmetic on tensors; a division or modulo by 0 is 0, as the Python evaluator's.
ARITHMETIC = {
    "+": torch.add,
    "-": torch.sub,
    "*": torch.mul,
    "/": lambda x, y: torch.where(y != 0, x / torch.where(y != 0, y, 1.0), 0.0),
    "%": lambda x, y: torch.where(y != 0, torch.remainder(x, torch.where(y != 0, y, 1.0)), 0.0),
}


def _truth(x: torch.Tensor) -> torch.Tensor:
    return ((x != 0) & ~torch.isnan(x)).double()


def _compile_condition(node: Node, names: dict[str, int]) -> Fn:
    """A behavior condition over ``ctx["x"]`` = percepts + extras ``(B, N)`` (the FSM's language)."""

    def rec(n: Node) -> Fn:
        if isinstance(n, Num):
            v = float(n.value)
            return lambda ctx: torch.full_like(ctx["x"][:, 0], v)
        if isinstance(n, Name):
            i = names[n.name]
            return lambda ctx: ctx["x"][:, i]
        if isinstance(n, Unary):
            inner = rec(n.operand)
            if n.op == "not":
                return lambda ctx: (inner(ctx) == 0).double()
            return lambda ctx: -inner(ctx)
        if isinstance(n, Call):
            raise OpforError(f"behaviors' conditions have no functions, got {n.name}()")
        assert isinstance(n, Binary)
        a, b = rec(n.left), rec(n.right)
        ops = {
            "and": lambda x, y: ((x != 0) & (y != 0)).double(),
            "or": lambda x, y: ((x != 0) | (y != 0)).double(),
            "<": lambda x, y: (x < y).double(),
            "<=": lambda x, y: (x <= y).double(),
            ">": lambda x, y: (x > y).double(),
            ">=": lambda x, y: (x >= y).double(),
            "==": lambda x, y: (x == y).double(),
            "!=": lambda x, y: (x != y).double(),
            **ARITHMETIC,
        }
        op = ops[n.op]
        return lambda ctx: op(a(ctx), b(ctx))

    return rec(node)


class StateMachineStep(nn.Module):
    """One decision of a state machine (``StateMachine.act``) on a batch; state carried by the caller."""

    def __init__(self, behavior: Behavior):
        super().__init__()
        from opfor.behavior.fsm import StateMachine

        if not isinstance(behavior, StateMachine):
            raise OpforError(
                f"{behavior.source}: the exported shield runs state machines; this behavior is a "
                f"{behavior.kind.replace('_', ' ')}",
                hint="shield it in Python (opfor.refinement.shield.ShieldedAgent), or author a state machine",
            )
        names = {n: i for i, n in enumerate((*behavior.vocabulary.percepts, "time_in_state"))}
        self.edges = []
        for i, s in enumerate(behavior.states):
            todo = (*(t for t in behavior.from_any if t.target != i), *s.transitions)
            self.edges.append(
                [
                    (
                        _compile_condition(parse_expr(t.when_text), names),
                        t.target,
                        behavior._entry_action(t.target),
                    )
                    for t in todo
                ]
            )
        self.register_buffer(
            "actions", torch.tensor([float(s.action) for s in behavior.states], dtype=torch.float64)
        )
        on_enter = behavior.states[behavior.initial].on_enter
        self.initial = behavior.initial
        self.initial_pending = 0.0 if on_enter is None else 1.0
        self.pending_action = float(on_enter if on_enter is not None else 0)

    def forward(
        self, percepts: torch.Tensor, state: torch.Tensor, time_in_state: torch.Tensor, pending: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """This decision's action, and the next state, time in state and pending flag (all float64)."""
        ctx = {"x": torch.cat([percepts, time_in_state[:, None]], dim=1)}
        taken = torch.zeros_like(state, dtype=torch.bool)
        new_state, action = state, self.actions[state.long()]
        for s, edges in enumerate(self.edges):
            here = state == s
            for cond, target, entry in edges:
                fire = here & ~taken & (cond(ctx) != 0)
                new_state = torch.where(fire, float(target), new_state)
                action = torch.where(fire, float(entry), action)
                taken = taken | fire
        stay = torch.where(pending > 0, self.pending_action, action)
        action = torch.where(taken, action, stay)
        new_time = torch.where(taken, 1.0, time_in_state + 1.0)
        return action, new_state, new_time, torch.zeros_like(pending)


class RuleCheck(nn.Module):
    """Which candidate actions would break a shielded rule, ``(B, A)``, given the last decisions.

    ``history`` ``(B, H, 4 + P)`` holds per past decision (oldest first) whether it happened in
    this episode, its action, the behavior's action, the behavior's state and the percepts.
    """

    def __init__(self, rules: list, behavior: Behavior, n_actions: int):
        super().__init__()
        self.actions = tuple(behavior.vocabulary.actions)
        self.labels = tuple(behavior.labels)
        self.percepts = {n: i for i, n in enumerate(behavior.vocabulary.percepts)}
        self.n_actions = n_actions
        self.checks = []
        for rule in rules:
            self.checks.append(
                (self._compile(parse_expr(rule.when), rule), self._compile(parse_expr(rule.expect), rule))
            )
        self.horizon = max((r.horizon()[0] for r in rules), default=0)

    # -- the compiler ------------------------------------------------------------------------------
    def _compile(self, node: Node, rule) -> tuple[Fn, str]:
        try:
            return self._node(node)
        except _Unsupported as exc:
            raise OpforError(
                f"{rule.location}: rule '{rule.name}' uses {exc}, which the exported shield does not compute",
                hint="shield it in Python (ShieldedAgent), or write it with prev, becomes, changed, recently",
            ) from None

    def _node(self, n: Node) -> tuple[Fn, str]:
        if isinstance(n, Num):
            v = float(n.value)
            return (lambda ctx: torch.full_like(ctx["valid"], v)), CONDITION if isinstance(
                n.value, bool
            ) else NUMBER
        if isinstance(n, Name):
            return self._name(n.name)
        if isinstance(n, Unary):
            if n.op == "not":
                f = self._condition(n.operand)
                return (lambda ctx: 1.0 - f(ctx)), CONDITION
            f = self._number(n.operand)
            return (lambda ctx: -f(ctx)), NUMBER
        if isinstance(n, Call):
            return self._call(n)
        assert isinstance(n, Binary)
        if n.op in ("and", "or"):
            a, b = self._condition(n.left), self._condition(n.right)
            if n.op == "and":
                return (lambda ctx: a(ctx) * b(ctx)), CONDITION
            return (lambda ctx: torch.clamp(a(ctx) + b(ctx), max=1.0)), CONDITION
        if n.op in ("==", "!="):
            return self._equality(n)
        cmp = {"<": torch.lt, "<=": torch.le, ">": torch.gt, ">=": torch.ge}
        a, b = self._number(n.left), self._number(n.right)
        if n.op in cmp:
            op = cmp[n.op]
            return (lambda ctx: op(a(ctx), b(ctx)).double()), CONDITION
        op = ARITHMETIC[n.op]
        return (lambda ctx: op(a(ctx), b(ctx))), NUMBER

    def _name(self, name: str) -> tuple[Fn, str]:
        columns = {"action": ACTION, "shadow": ACTION, "label": STATE, "first": CONDITION}
        if name in columns:
            return (lambda ctx: ctx[name]), columns[name]
        if name in self.percepts:
            i = self.percepts[name]
            return (lambda ctx: ctx["percepts"][..., i]), NUMBER
        if name in self.actions or name in self.labels:
            return (lambda ctx: None), SYMBOL + ":" + name
        raise _Unsupported(f"'{name}'")

    def _condition(self, n: Node) -> Fn:
        f, t = self._node(n)
        if t == CONDITION:
            return f
        if t == NUMBER:
            return lambda ctx: _truth(f(ctx))
        raise _Unsupported(f"'{n}' as a condition")

    def _number(self, n: Node) -> Fn:
        f, t = self._node(n)
        if t in (NUMBER, CONDITION):
            return f
        raise _Unsupported(f"'{n}' as a number")

    def _equality(self, n: Binary) -> tuple[Fn, str]:
        a, ta = self._node(n.left)
        b, tb = self._node(n.right)
        eq = n.op == "=="

        def member(sym: str, other: str) -> float:
            name = sym.split(":", 1)[1]
            if other == ACTION and name in self.actions:
                return float(self.actions.index(name))
            if other == STATE and name in self.labels:
                return float(self.labels.index(name))
            raise _Unsupported(f"'{name}' compared with {other}")

        if ta.startswith(SYMBOL) or tb.startswith(SYMBOL):
            (f, t), sym = ((a, ta), tb) if tb.startswith(SYMBOL) else ((b, tb), ta)
            k = member(sym, t)
            return (lambda ctx: ((f(ctx) == k) == eq).double()), CONDITION
        return (lambda ctx: ((a(ctx) == b(ctx)) == eq).double()), CONDITION

    def _call(self, n: Call) -> tuple[Fn, str]:
        if n.name == "prev":
            f, t = self._node(n.args[0])
            k = int(n.args[1].value) if len(n.args) == 2 else 1
            return (lambda ctx: _shift(ctx, f(ctx), k, _FILL[t])), t
        if n.name == "becomes":
            c = self._condition(n.args[0])

            def becomes(ctx):
                x = c(ctx)
                return x * (1.0 - _shift(ctx, x, 1, 1.0))

            return becomes, CONDITION
        if n.name == "changed":
            f, t = self._node(n.args[0])

            def changed(ctx):
                x = f(ctx)
                prev = _shift(ctx, x, 1, _FILL[t])
                return (x != prev).double() * (1.0 - ctx["first"])

            return changed, CONDITION
        if n.name == "recently":
            k = int(n.args[0].value)
            c = self._condition(n.args[1])

            def recently(ctx):
                x = c(ctx) * ctx["valid"]
                total = sum(_shift(ctx, x, j, 0.0) for j in range(1, k + 1)) + x
                return (total > 0).double()

            return recently, CONDITION
        if n.name == "in_state" and isinstance(n.args[0], Name):
            path = n.args[0].name
            hits = [
                float(i) for i, lab in enumerate(self.labels) if lab == path or lab.startswith(path + "/")
            ]
            return (lambda ctx: sum((ctx["label"] == h).double() for h in hits)), CONDITION
        raise _Unsupported(f"{n.name}()")

    # -- the check ---------------------------------------------------------------------------------
    def forward(
        self, history: torch.Tensor, percepts: torch.Tensor, shadow: torch.Tensor, label: torch.Tensor
    ) -> torch.Tensor:
        """``(B, A)``: whether taking each action now breaks one of the rules."""
        batch = history.shape[0]
        a = self.n_actions
        valid = torch.cat([history[:, :, 0], torch.ones_like(history[:, :1, 0])], dim=1)  # (B, T)
        first = valid * (1.0 - torch.cat([torch.zeros_like(valid[:, :1]), valid[:, :-1]], dim=1))

        def time(col: torch.Tensor, now: torch.Tensor) -> torch.Tensor:  # (B, T) -> (B, A, T)
            return torch.cat([col, now[:, None]], dim=1)[:, None, :].expand(batch, a, -1)

        candidates = torch.arange(a, dtype=history.dtype)[None, :, None].expand(batch, a, 1)
        ctx = {
            "valid": valid[:, None, :].expand(batch, a, -1),
            "first": first[:, None, :].expand(batch, a, -1),
            "action": torch.cat([history[:, None, :, 1].expand(batch, a, -1), candidates], dim=2),
            "shadow": time(history[:, :, 2], shadow),
            "label": time(history[:, :, 3], label),
            "percepts": torch.cat([history[:, :, 4:], percepts[:, None, :]], dim=1)[:, None].expand(
                batch, a, -1, -1
            ),
        }
        broken = torch.zeros(batch, a, dtype=torch.bool)
        for when, expect in self.checks:
            trig = _truth_any(when[0](ctx), when[1])[..., -1]
            ok = _truth_any(expect[0](ctx), expect[1])[..., -1]
            broken = broken | ((trig > 0) & ~(ok > 0))
        return broken


class _Unsupported(Exception):
    pass


def _truth_any(x: torch.Tensor, type_: str) -> torch.Tensor:
    return x if type_ == CONDITION else _truth(x)


def _shift(ctx: dict[str, torch.Tensor], x: torch.Tensor, k: int, fill: float) -> torch.Tensor:
    """``x`` from ``k`` decisions earlier along the last axis; ``fill`` before the episode began."""
    x = x.expand_as(ctx["valid"]) if x.dim() == ctx["valid"].dim() else x
    pad = torch.full_like(x[..., :k], fill)
    out = torch.cat([pad, x[..., :-k]], dim=-1)
    src_valid = torch.cat([torch.zeros_like(ctx["valid"][..., :k]), ctx["valid"][..., :-k]], dim=-1)
    return torch.where(src_valid > 0, out, torch.full_like(out, fill))


class ShieldedActingPolicy(nn.Module):
    """Policy, behavior and shield in one graph (see the module docstring for what is carried)."""

    def __init__(
        self,
        policy,
        behavior: Behavior,
        rules: list,
        arena: ArenaConfig,
        *,
        void_repeated_reload: bool = False,
    ):
        super().__init__()
        self.policy = policy
        self.void_repeated_reload = void_repeated_reload
        self.percepts = Percepts(arena)
        self.machine = StateMachineStep(behavior)
        self.rules = RuleCheck(rules, behavior, int(policy.action_space.n))
        self.history_length = 1 + self.rules.horizon  # the checker's memory, less the decision itself
        self.n_percepts = len(behavior.vocabulary.percepts)

    def initial_state(self, batch: int = 1) -> dict[str, torch.Tensor]:
        """The carried inputs at an episode's start."""
        return {
            "behavior_state": torch.full((batch,), float(self.machine.initial), dtype=torch.float64),
            "time_in_state": torch.zeros(batch, dtype=torch.float64),
            "pending": torch.full((batch,), self.machine.initial_pending, dtype=torch.float64),
            "history": torch.zeros(batch, self.history_length, 4 + self.n_percepts, dtype=torch.float64),
        }

    def _void(self, obs: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
        """The void actions :class:`~opfor.policies.PolicyAgent` never takes, ``(B, actions)``: a dry
        fire (:func:`opfor.arena.void_actions`) and, where the run voids it, a reload right after the
        reload the history's last decision took (:func:`opfor.arena.repeated_reloads`)."""
        from opfor.arena.killbox import ACTIONS, FIRE, MAGAZINE, RELOAD

        index = torch.arange(int(self.policy.action_space.n))
        if len(index) != len(ACTIONS):
            return torch.zeros(obs.shape[0], len(index), dtype=torch.bool)
        dry = (obs[:, MAGAZINE] <= 0.0)[:, None] & (index == FIRE)
        if not self.void_repeated_reload:
            return dry
        again = ((history[:, -1, 0] > 0) & (history[:, -1, 1] == RELOAD))[:, None] & (index == RELOAD)
        return dry | again

    def forward(self, window, behavior_state, time_in_state, pending, history) -> tuple[Any, ...]:
        """action, probs, value, policy_action, overridden, and the next carried state."""
        percepts = self.percepts(window[:, -1])
        shadow, state, time, pend = self.machine(percepts, behavior_state, time_in_state, pending)
        logits, value = self.policy.logits_and_values(window)
        probs = torch.softmax(logits, dim=-1)
        acted_on = torch.where(self._void(window[:, -1], history), torch.zeros_like(probs), probs)
        proposed = acted_on.argmax(dim=-1)
        breaks = self.rules(history, percepts, shadow, state)
        shadow_i = shadow.long()
        bad = breaks.gather(1, proposed[:, None])[:, 0]
        shadow_ok = ~breaks.gather(1, shadow_i[:, None])[:, 0]
        fallback = torch.where(breaks, torch.full_like(probs, -1.0), acted_on).argmax(dim=-1)
        possible = (~breaks).any(dim=1)
        alternative = torch.where(shadow_ok, shadow_i, torch.where(possible, fallback, shadow_i))
        action = torch.where(bad, alternative, proposed)
        row = torch.cat(
            [
                torch.ones_like(shadow)[:, None],
                action.double()[:, None],
                shadow[:, None],
                state[:, None],
                percepts,
            ],
            dim=1,
        )
        next_history = torch.cat([history[:, 1:], row[:, None]], dim=1)
        return action, probs, value, proposed, bad, state, time, pend, next_history
