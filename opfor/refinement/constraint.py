"""Retention as a constraint of PPO: a cost per per-decision rule, a cost value head, a PID multiplier.

Each per-decision ``--retain`` rule defines a cost: 1 at a decision that breaks it, 0 elsewhere
(:class:`~opfor.refinement.costs.RuleCosts` reports it in ``info``). Its threshold is the
constraint: the violation rate, counted over the decisions where the rule triggered, must stay
at or below ``1 - threshold``. Once per rollout:

1. each rule's costs get advantages from its own value head (GAE with the cost's discount
   ``constraint.cost_gamma``; with 0 the advantage is the cost minus its expectation, so the
   cost steers only the decisions it is charged to, not the decisions that lead into them).
   A broken rule is charged to the decision where it triggered and to the ``charge_back``
   decisions before it in the same episode: ``reload-on-forward`` is broken at the step forward,
   but the decision that skipped the reload is the one before it, and without a charge there a
   reload with a full magazine (-2) earns nothing for the cost-free step it makes possible;
2. each rule's multiplier takes one step of the PID-Lagrangian update of Stooke, Achiam & Abbeel
   (ICML 2020, "Responsive Safety in RL by PID Lagrangian Methods") on the rollout's violation rate
   (:class:`PIDLagrangian`; a plain SGD-like step, never Adam, whose step on a scalar is about its
   learning rate whatever the error). With ``constraint.hold_in_warmup``, not during the critic
   warm-up: its updates leave the policy as cloned, so the error it measures is one nothing can
   act on yet (the demo's clone has its multiplier at the cap of 5 by 10k decisions, before PPO's
   first update). Measured, neither this nor ``standardize_reward`` (3) changed how often the
   training rollouts break a rule (docs/results.md), so both are off by default;
3. PPO's advantages become ``(A_reward - sum_i lambda_i A_cost_i) / (1 + sum_i lambda_i)``
   (OmniSafe's ``PPOLag`` / ``CPPOPID`` surrogate), and SB3's update runs on them unchanged. With
   ``constraint.standardize_reward`` the reward advantages are standardised over the rollout
   first, as OmniSafe's buffer does (``standardized_rew_adv``): a multiplier then weighs a broken
   rule in standard deviations of the reward advantage, whatever the arena's reward scale;
4. the cost heads are fitted to the rollout's cost returns (during the warm-up too, so that PPO's
   first cost advantages come from a fitted head, like its reward advantages);
5. with ``constraint.correction`` > 0, after PPO's update a **correction step** moves the policy's
   probability, at each decision of the rollout that broke a rule, to the actions that would have
   kept every rule there (``info["retention_allowed"]``): the loss is -log pi(allowed | s), weighted
   by lambda_i / (1 + sum lambda) of the rules broken. PPO's gradient of a cost vanishes where the
   policy is sure of the action that breaks the rule (a softmax's log-probability has no slope at
   1), which is where a clone's slips are: after an off-script turn it steps forward with
   certainty. The correction's cross-entropy has its full slope there;
6. with ``constraint.expected_cost`` K > 0, PPO's own loss gains the rollout's **expected cost**:
   at every decision, ``sum_i w_i P_i(s)``, ``P_i`` the probability the policy gives the actions
   that would break rule ``i`` there (``info["retention_breaking"]``) and ``w_i`` = K lambda_i /
   (1 + sum lambda) divided by the standard deviation of the mixed advantages, the weight a sampled
   break has in PPO's normalised advantage (with cost discount 0, the sampled cost's policy gradient
   is this term's gradient in expectation: K = 1 doubles the cost's pull and removes its sampling
   noise). A sampled break is rare (one or two a rollout of 2,048 decisions); this term sees every
   decision where one was possible. With ``constraint.expected_cost_log`` a rule's term is
   ``-log(1 - P_i)`` instead, whose slope does not vanish where the policy is sure of a breaking
   action. It is clipped as PPO's surrogate is (:func:`clipped_expected_cost`: no gradient once a
   probability fell below ``1 - clip`` of the rollout's) and joins the very loss SB3
   backpropagates (:meth:`RetentionConstraint.expected_cost_in_loss`), so PPO's gradient clip,
   Adam and KL stop bound it with the rest of the update.

The cost heads read the policy's base features *detached*: they learn beside the policy without
moving the features its actions are read from, and they are not part of the saved policy.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from opfor.refinement.config import ConstraintConfig


class PIDLagrangian:
    """One rule's multiplier: lambda = max(0, I + kp * P + kd * D), updated once per rollout.

    The error is e = measured violation rate - allowed rate. The integral I <- max(0, I + ki * e)
    accumulates it, P is its moving average, and D is the positive part of that average's rise
    over ``d_delay`` updates; both I and lambda are clipped to ``lambda_max`` (anti-windup: a
    multiplier at its cap falls at the first rollout that keeps the rule, where OmniSafe's
    unclipped integral would first have to work off what it gathered above the cap). With
    ``kp = kd = 0`` this is the plain Lagrangian step lambda <- max(0, lambda + ki * e).
    """

    def __init__(self, config: ConstraintConfig):
        self.kp, self.ki, self.kd, self.alpha = config.kp, config.ki, config.kd, config.ema
        self.cap = config.lambda_max or float("inf")
        self.integral = config.lambda_init
        self.p = 0.0  # moving average of the error
        self.history: deque[float] = deque([0.0], maxlen=config.d_delay)
        self.value = config.lambda_init

    def update(self, error: float) -> float:
        """One step on this rollout's error; returns the new multiplier."""
        # The integral is clipped too, so that a multiplier at its cap falls as soon as the rule holds.
        self.integral = min(self.cap, max(0.0, self.integral + self.ki * error))
        self.p = self.alpha * self.p + (1.0 - self.alpha) * error
        rise = max(0.0, self.p - self.history[0])
        self.history.append(self.p)
        self.value = min(self.cap, max(0.0, self.integral + self.kp * self.p + self.kd * rise))
        return self.value

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps."""
        return {"integral": self.integral, "p": self.p, "history": list(self.history), "value": self.value}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.integral, self.p, self.value = float(state["integral"]), float(state["p"]), float(state["value"])
        self.history.clear()
        self.history.extend(float(x) for x in state["history"])


def clipped_expected_cost(
    probs: torch.Tensor,
    old_probs: torch.Tensor,
    breaking: torch.Tensor,
    rule_weights: torch.Tensor,
    clip: float,
    log: bool = False,
) -> torch.Tensor:
    """Mean over decisions of ``sum_i w_i * P_i``, ``P_i`` the probability of the actions that break
    rule ``i`` (``breaking``: decisions x actions x rules), clipped pessimistically as PPO's surrogate is.

    Per action ``old * max(r, clip(r, 1 - clip, 1 + clip))`` with ``r = pi / old``, written without
    the division: a probability pushed below ``(1 - clip) * old`` gets no more gradient in this
    update; one above ``(1 + clip) * old`` is pulled back with its full slope. With ``log``, each
    rule's term is ``-log(1 - P_i)`` (minus the log-probability of keeping it): its slope in a
    breaking action's logit is that action's probability, where ``P_i``'s is ``p (1 - p)``, nothing
    where the policy is sure of the break.
    """
    kept = torch.maximum(probs, torch.clamp(probs, (1.0 - clip) * old_probs, (1.0 + clip) * old_probs))
    p_break = torch.einsum("na,nar->nr", kept, breaking)
    if log:
        p_break = -torch.log1p(-p_break.clamp(max=1.0 - 1e-6))
    return (p_break * rule_weights).sum(-1).mean()


class _AddToLoss(torch.autograd.Function):
    """The identity on ``x``; backpropagating any loss computed from it also adds ``extra``'s gradient.

    SB3's update differentiates one loss built from what ``evaluate_actions`` returns: routing a term
    through the values it returns puts that term into the very same backward pass (its gradient 1,
    whatever the value loss's weight), under the same gradient clip and Adam step.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return grad, torch.ones((), dtype=grad.dtype)


class CostHeads(nn.Module):
    """One value head per rule, shaped like the policy's value head, on the base's features."""

    def __init__(self, features: int, hidden: int, layers: int, rules: int):
        super().__init__()

        def head() -> nn.Sequential:
            modules: list[nn.Module] = []
            width = features
            for _ in range(layers):
                modules += [nn.Linear(width, hidden), nn.ReLU()]
                width = hidden
            last = nn.Linear(width, 1)
            # A new head predicts no cost: the first advantages are the costs themselves.
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            return nn.Sequential(*modules, last)

        self.heads = nn.ModuleList(head() for _ in range(rules))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Cost values ``(B, rules)``."""
        return torch.cat([h(features) for h in self.heads], dim=-1)


class RetentionConstraint:
    """The constraint of one refinement: costs of the current rollout, multipliers, cost heads."""

    def __init__(self, rules: list, policy, config: ConstraintConfig, n_steps: int, n_envs: int, ppo):
        self.names = [r.name for r in rules]
        self.allowed = np.array([max(0.0, 1.0 - r.threshold - config.margin) for r in rules])
        self.config = config
        self.gamma, self.lam = config.cost_gamma, config.cost_gae_lambda
        self.batch_size, self.epochs = ppo.batch_size, ppo.n_epochs
        self.pids = [PIDLagrangian(config) for _ in rules]
        pc = policy.policy_config
        self.heads = CostHeads(
            policy.features_extractor.features_dim, pc.head_hidden, pc.head_layers, len(rules)
        )
        self.optimizer = torch.optim.Adam(self.heads.parameters(), lr=config.learning_rate, eps=1e-5)
        shape = (n_steps, n_envs, len(rules))
        self.costs = np.zeros(shape, np.float32)  # 1 where a decision broke the rule
        self.charges = np.zeros(shape, np.float32)  # what each decision is charged: its own and later costs
        self.starts = np.zeros((n_steps, n_envs), bool)  # the decision is an episode's first
        n_actions = int(policy.action_space.n)
        self.allowed_actions = np.ones((n_steps, n_envs, n_actions), bool)  # at decisions that broke a rule
        self.correction = config.correction
        self.corrections: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.correction_optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4, eps=1e-5)
        self.charge_back = config.charge_back
        self.expected_cost = config.expected_cost
        self.normalize_advantage = getattr(ppo, "normalize_advantage", True)
        if self.expected_cost > 0:
            # Which actions would break which rule, at every decision (info["retention_breaking"]).
            self.breaking = np.zeros((n_steps, n_envs, n_actions, len(rules)), bool)
        # Per decision, in SB3's flattened order: the expected cost's weight per action, pi_old.
        self.log_cost = config.expected_cost_log
        # For the next update, in SB3's flattened order: the breaking actions, pi_old, each rule's weight.
        self.priced: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.expected_losses: list[float] = []
        self.triggers = np.zeros(shape, np.float32)
        self.bootstrap = np.zeros(shape, np.float32)  # gamma * V_cost(terminal obs) at truncations
        self.last: dict[str, np.ndarray] = {}  # the last rollout's statistics per rule
        self._since = np.zeros((3, len(rules)))  # triggers, violations, decisions since the last report
        self.fits = 0

    @property
    def lambdas(self) -> np.ndarray:
        """Each rule's multiplier now."""
        return np.array([p.value for p in self.pids])

    @torch.no_grad()
    def _features(self, policy, obs: np.ndarray) -> torch.Tensor:
        out = []
        for i in range(0, len(obs), 1024):
            out.append(policy.extract_features(torch.as_tensor(obs[i : i + 1024], dtype=torch.float32)))
        return torch.cat(out)

    def on_step(
        self, pos: int, infos: list[dict[str, Any]], dones: np.ndarray, policy, starts: np.ndarray
    ) -> None:
        """Record the costs of the step just taken (stored at rollout-buffer position ``pos``).

        ``starts``: whether each arena's decision at ``pos`` was the first of its episode.
        """
        self.starts[pos] = starts
        for i, info in enumerate(infos):
            cost = info["retention_cost"]
            self.costs[pos, i] = cost
            self.charges[pos, i] = cost
            self.triggers[pos, i] = info["retention_trigger"]
            self.allowed_actions[pos, i] = info.get("retention_allowed", True)
            if self.expected_cost > 0:
                self.breaking[pos, i] = info["retention_breaking"]
            self.bootstrap[pos, i] = 0.0
            # The earlier decisions of the same episode in this rollout share the charge.
            back = pos
            while cost.any() and back > pos - self.charge_back and back > 0 and not self.starts[back, i]:
                back -= 1
                self.charges[back, i] += cost
            if self.gamma > 0 and dones[i] and info.get("TimeLimit.truncated", False):
                # As SB3 does for the reward: a cut-off episode is worth what its last state promises.
                terminal = info["terminal_observation"][None]
                with torch.no_grad():
                    v = self.heads(self._features(policy, terminal))[0].numpy()
                self.bootstrap[pos, i] = self.gamma * v

    def end_rollout(self, model) -> dict[str, np.ndarray]:
        """Cost advantages, one multiplier step per rule, the combined advantage, the heads' fit."""
        buf = model.rollout_buffer
        n_steps, n_envs = buf.buffer_size, buf.n_envs
        obs = buf.observations.reshape(n_steps * n_envs, *buf.obs_shape)
        features = self._features(model.policy, obs)
        with torch.no_grad():
            values = self.heads(features).numpy().reshape(n_steps, n_envs, -1)
            last_values = self.heads(self._features(model.policy, model._last_obs)).numpy()
        costs = self.charges + self.bootstrap
        adv = np.zeros_like(costs)
        last_gae = np.zeros_like(costs[0])
        dones = model._last_episode_starts.astype(np.float32)[:, None]
        for t in reversed(range(n_steps)):
            if t == n_steps - 1:
                not_done, next_v = 1.0 - dones, last_values
            else:
                not_done, next_v = 1.0 - buf.episode_starts[t + 1][:, None], values[t + 1]
            delta = costs[t] + self.gamma * next_v * not_done - values[t]
            last_gae = delta + self.gamma * self.lam * not_done * last_gae
            adv[t] = last_gae
        returns = adv + values

        triggers = self.triggers.sum(axis=(0, 1))
        violations = (self.costs * self.triggers).sum(axis=(0, 1))
        rate = np.where(triggers > 0, violations / np.maximum(triggers, 1), 0.0)
        if self.config.hold_in_warmup and model.warming_up:
            # The policy does not learn from this rollout: an error it cannot act on is not integrated.
            lambdas = self.lambdas
        else:
            lambdas = np.array(
                [pid.update(float(e)) for pid, e in zip(self.pids, rate - self.allowed, strict=True)]
            )
        reward_adv = buf.advantages
        reward_std = float(reward_adv.std())
        if self.config.standardize_reward:
            reward_adv = (reward_adv - reward_adv.mean()) / (reward_std + 1e-8)
        mixed = (reward_adv - (adv * lambdas).sum(-1)) / (1.0 + lambdas.sum())
        buf.advantages[:] = mixed.astype(buf.advantages.dtype)

        head_loss = self._fit(features, torch.from_numpy(returns.reshape(n_steps * n_envs, -1)))
        self._keep_corrections(buf, lambdas)
        expected = self._price_actions(model.policy, obs, lambdas, float(mixed.std()))
        self._since += np.stack([triggers, violations, np.full_like(triggers, n_steps * n_envs)])
        self.last = {
            "lambda": lambdas,
            "violation_rate": rate,
            "cost": violations / (n_steps * n_envs),
            "triggers": triggers,
            "head_loss": np.full_like(triggers, head_loss),
            "reward_advantage_std": np.full_like(triggers, reward_std),
        }
        if expected is not None:
            self.last["expected_violations"] = expected
        return self.last

    def _price_actions(
        self, policy, obs: np.ndarray, lambdas: np.ndarray, mixed_std: float
    ) -> np.ndarray | None:
        """What the next update's expected cost needs; per rule, the rollout's expected number of
        breaks (the probability its decisions gave the breaking actions, summed)."""
        self.priced = None
        if self.expected_cost <= 0:
            return None
        n_steps, n_envs, n_actions, n_rules = self.breaking.shape
        with torch.no_grad():
            probs = torch.cat(
                [
                    policy.get_distribution(
                        torch.as_tensor(obs[i : i + 1024], dtype=torch.float32)
                    ).distribution.probs
                    for i in range(0, len(obs), 1024)
                ]
            )
        # SB3's swap_and_flatten order, row env * n_steps + t (obs is in buffer order, t * n_envs + env).
        order = np.arange(n_steps * n_envs).reshape(n_steps, n_envs).T.ravel()
        breaking = torch.from_numpy(self.breaking.reshape(-1, n_actions, n_rules)[order].astype(np.float32))
        scale = self.expected_cost / (1.0 + lambdas.sum())
        if self.normalize_advantage:
            scale /= mixed_std + 1e-8
        self.priced = (breaking, probs[order], torch.from_numpy((scale * lambdas).astype(np.float32)))
        in_buffer_order = torch.from_numpy(self.breaking.reshape(-1, n_actions, n_rules).astype(np.float32))
        return torch.einsum("na,nar->r", probs, in_buffer_order).numpy()

    @contextmanager
    def expected_cost_in_loss(self, model) -> Iterator[None]:
        """While SB3's ``train()`` runs inside, its loss gains the expected cost (module doc, 6).

        The rollout buffer's ``_get_samples`` is watched for the minibatch's rows, and the policy's
        ``evaluate_actions`` returns values that carry the term into SB3's backward pass.
        """
        if self.priced is None:
            yield
            return
        policy, buf = model.policy, model.rollout_buffer
        clip = float(model.clip_range(model._current_progress_remaining))
        breaking, old, rule_weights = self.priced
        rows: list[np.ndarray] = []
        get_samples, evaluate_actions = buf._get_samples, policy.evaluate_actions

        def samples(batch_inds: np.ndarray, env=None):
            rows[:] = [batch_inds]
            return get_samples(batch_inds, env)

        def evaluate(obs: torch.Tensor, actions: torch.Tensor):
            values, log_prob, entropy = evaluate_actions(obs, actions)
            at = torch.as_tensor(rows[0])
            probs = policy.get_distribution(obs).distribution.probs
            extra = clipped_expected_cost(probs, old[at], breaking[at], rule_weights, clip, self.log_cost)
            self.expected_losses.append(extra.item())
            return _AddToLoss.apply(values, extra), log_prob, entropy

        buf._get_samples, policy.evaluate_actions = samples, evaluate
        self.expected_losses = []
        try:
            yield
        finally:
            del buf._get_samples, policy.evaluate_actions

    def _keep_corrections(self, buf, lambdas: np.ndarray) -> None:
        """The rollout's decisions that broke a rule, for :meth:`correct` after PPO's update."""
        self.corrections = None
        weights = (self.costs * lambdas).sum(-1) / (1.0 + lambdas.sum())
        at = weights > 0
        if self.correction <= 0 or not at.any():
            return
        obs = torch.as_tensor(buf.observations[at], dtype=torch.float32)
        self.corrections = (obs, torch.from_numpy(self.allowed_actions[at]), torch.from_numpy(weights[at]))

    def correct(self, policy, learning_rate: float, max_grad_norm: float) -> dict[str, float]:
        """The correction step (module doc, 5) on the last rollout's broken decisions; its statistics."""
        if self.corrections is None:
            return {}
        obs, allowed, weights = self.corrections
        for group in self.correction_optimizer.param_groups:
            group["lr"] = self.correction * learning_rate
        policy.set_training_mode(True)
        losses = []
        for _ in range(self.epochs):
            probs = policy.get_distribution(obs).distribution.probs
            kept = (probs * allowed).sum(-1).clamp_min(1e-8)
            loss = -(weights * kept.log()).sum() / weights.sum()
            self.correction_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), max_grad_norm)
            self.correction_optimizer.step()
            losses.append(loss.item())
        policy.set_training_mode(False)
        return {"decisions": float(len(obs)), "loss_before": losses[0], "loss_after": losses[-1]}

    def _fit(self, features: torch.Tensor, returns: torch.Tensor) -> float:
        losses = []
        self.fits += 1
        rng = torch.Generator().manual_seed(self.fits)
        for _ in range(self.epochs):
            order = torch.randperm(len(features), generator=rng)
            for i in range(0, len(order), self.batch_size):
                idx = order[i : i + self.batch_size]
                loss = F.mse_loss(self.heads(features[idx]), returns[idx])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                losses.append(loss.item())
        return float(np.mean(losses))

    def report(self) -> dict[str, dict[str, float]]:
        """Per rule, since the last report: multiplier now, violation rate and cost per decision."""
        triggers, violations, decisions = self._since
        out = {
            name: {
                "lambda": float(self.pids[i].value),
                "violation_rate": float(violations[i] / triggers[i]) if triggers[i] else None,
                "cost": float(violations[i] / decisions[i]) if decisions[i] else None,
                "triggers": int(triggers[i]),
            }
            for i, name in enumerate(self.names)
        }
        self._since[:] = 0.0
        return out

    def log(self, logger) -> None:
        """The last rollout's figures to SB3's logger (TensorBoard ``constraint/*``)."""
        for i, name in enumerate(self.names):
            for key, values in self.last.items():
                if key not in ("head_loss", "reward_advantage_std"):
                    logger.record(f"constraint/{key}/{name}", float(values[i]))
        if self.expected_losses:
            logger.record("constraint/expected_cost_loss", float(np.mean(self.expected_losses)))
        if self.last:
            logger.record("constraint/head_loss", float(self.last["head_loss"][0]))
            logger.record("constraint/reward_advantage_std", float(self.last["reward_advantage_std"][0]))

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps: multipliers, heads, their optimizer, the unreported counts."""
        return {
            "pids": [p.state_dict() for p in self.pids],
            "heads": self.heads.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "correction_optimizer": self.correction_optimizer.state_dict(),
            "since": torch.from_numpy(self._since.copy()),
            "fits": self.fits,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        for pid, s in zip(self.pids, state["pids"], strict=True):
            pid.load_state_dict(s)
        self.heads.load_state_dict(state["heads"])
        self.optimizer.load_state_dict(state["optimizer"])
        if "correction_optimizer" in state:
            self.correction_optimizer.load_state_dict(state["correction_optimizer"])
        self._since = state["since"].numpy().astype(float)
        self.fits = int(state["fits"])
