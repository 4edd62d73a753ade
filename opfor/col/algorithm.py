"""Cycle-of-Learning (Goecks et al., AAMAS 2020) as a stable-baselines3 off-policy algorithm.

The combined loss of the paper, on a batch whose first ``n_e`` rows come from the expert memory:

    L = λ_BC·L_BC + λ_A·L_A + λ_Q·L_Q1 + λ_L2·(L2(actor) + L2(critic))
    L_BC  = mean over the expert rows and action dimensions of (π(s) − a)²
    L_A   = −mean over the batch of Q(s, π(s))
    L_Q1  = mean over the batch of (Q(s, a) − y)²,  y = r + γ·(1 − terminated)·Q'(s', π'(s'))
    L2(θ) = ½·Σ w² over the weight matrices (TensorFlow's l2_loss, as in the authors' code)

With ``n_step`` > 1 the critic also learns n-step returns, as DDPGfD (Vecerik et al. 2017) does:
``+ λ_Qn·L_Qn``, L_Qn = mean of (Q(s, a) − y_n)², y_n = Σ_{j<k} γ^j r_{t+j} + γ^k·(1 − terminated)·
Q'(s_{t+k}, π'(s_{t+k})) over the k ≤ n steps the trajectory has left (``lambda_q = 0``: n-step alone).

The actor descends the terms that depend on it (L_BC, L_A, its L2) and the critic the others
(L_Q1, its L2): L_A's gradient does not reach the critic, as in the authors' DDPG subclass. Both
take one step from the same parameters, then the target networks move by Polyak averaging (τ).

Pre-training runs ``pretrain_steps`` updates of the same loss on expert batches only; online,
every ``train_freq`` environment steps bring ``gradient_steps`` updates on batches of exactly
``expert_fraction·batch_size`` expert rows and the rest from the FIFO agent memory
(:mod:`opfor.col.buffers`). Every default below is the paper's (its appendix and the released
code, ``viniciusguigo/complete_col``); ``docs/col.md`` lists where each comes from.

The same class, with other settings, is each of the paper's ablations and baselines
(:mod:`opfor.col.methods`): ``col-pt`` (no pre-training), ``col-bc`` (λ_BC = 0), ``col+per``
(prioritised replay over both memories instead of the fixed ratio), ``ddpg`` (no demonstrations),
``bc`` and ``bc+ddpg`` (``pretrain_loss="bc"``), and ``td3+bc`` (twin critics, target smoothing,
delayed actor, ``q_normalized_alpha``: the actor's Q term scaled by α / mean|Q|).

An intervener (:class:`opfor.col.intervention.Intervener`) can take over any step of the
agent's rollouts; what it did goes to the expert memory.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.td3.policies import TD3Policy

from opfor.col.base import DemoOffPolicyAlgorithm, ModeSwitchOnce, frozen_forward
from opfor.col.buffers import Batch

if TYPE_CHECKING:
    from opfor.col.demos import Demonstrations

SelfCoL = TypeVar("SelfCoL", bound="CoL")

PretrainLoss = Literal["combined", "bc"]


def weight_matrices(module: th.nn.Module) -> list[th.Tensor]:
    """The module's weight matrices: what L2 regularises (not biases or LayerNorm gains)."""
    return [p for p in module.parameters() if p.dim() > 1]


def l2_of(weights: list[th.Tensor]) -> th.Tensor:
    """½·Σw² over weight matrices (TensorFlow's l2_loss)."""
    return 0.5 * th.stack([(w * w).sum() for w in weights]).sum()


class CoLPolicy(ModeSwitchOnce, TD3Policy):
    """SB3's ``TD3Policy``, switching train/eval mode only when it changes (:class:`ModeSwitchOnce`)."""


def default_policy_kwargs() -> dict[str, Any]:
    """The paper's networks: actor and critic of 3 hidden layers of 128 ELU units, no shared extractor."""
    return {"net_arch": [128, 128, 128], "activation_fn": th.nn.ELU, "share_features_extractor": False}


class CoL(DemoOffPolicyAlgorithm):
    """Cycle-of-Learning: a DDPG actor-critic trained on the combined BC + Q-learning loss.

    :param policy: ``"MlpPolicy"`` (:class:`CoLPolicy`, SB3's ``TD3Policy``) or a ``TD3Policy`` subclass
    :param env: the environment (a Box action space)
    :param demonstrations: the expert memory's first contents (:class:`~opfor.col.demos.Demonstrations`)
    :param actor_lr: Adam learning rate of the actor (paper 1e-3)
    :param online_actor_lr: the actor's learning rate after pre-training (None: ``actor_lr``)
    :param critic_lr: Adam learning rate of the critic (paper 1e-4)
    :param buffer_size: capacity of the FIFO agent memory (paper 5e5)
    :param intervention_capacity: expert-memory rows kept for interventions beside the demonstrations
    :param learning_starts: agent steps before the first online update
    :param batch_size: rows per update (paper 512)
    :param expert_fraction: share of each online batch from the expert memory (paper 0.25: 128 of 512)
    :param tau: Polyak coefficient of the target networks (paper 1e-3)
    :param gamma: discount (paper 0.99)
    :param train_freq: environment steps between bursts of updates (paper 100)
    :param gradient_steps: updates per burst (paper 50: 50 per 100 steps)
    :param action_noise_sigma: std of the Gaussian exploration noise on the [-1, 1] actions (paper 0.25)
    :param lambda_bc: weight of the BC loss (paper 1)
    :param lambda_a: weight of the actor's Q loss (paper 1)
    :param lambda_q: weight of the critic's 1-step TD loss (paper 1)
    :param n_step: steps of the critic's n-step return (DDPGfD's L_Qn; 1: the paper's 1-step loss only)
    :param lambda_qn: weight of the n-step TD loss when ``n_step`` > 1 (DDPGfD weighs it as the 1-step one)
    :param lambda_l2: weight of the L2 regularisation of both networks (paper 1e-5)
    :param pretrain_steps: updates on expert data before any rollout (paper 2e4)
    :param pretrain_loss: ``"combined"`` (the paper's) or ``"bc"`` (only L_BC, at weight 1: the BC baselines)
    :param n_critics: 1 (DDPG, CoL) or 2 (TD3's clipped double Q)
    :param policy_delay: critic updates per actor and target update (1; TD3 2)
    :param target_policy_noise: std of TD3's target smoothing noise (0: none)
    :param target_noise_clip: clip of that noise
    :param q_normalized_alpha: TD3+BC's α: the Q term is scaled by α / mean|Q| (None: unscaled)
    :param bc_all_rows: the BC loss over every row of the batch (TD3+BC) instead of the expert rows
    :param prioritized: prioritised replay over both memories instead of the fixed ratio
    :param per_alpha: priority exponent (0.6)
    :param per_beta0: initial importance-sampling exponent, annealed to 1 over the run (0.4)
    :param per_eps: priority added to |TD error| (1e-6)
    :param per_expert_bonus: extra priority of expert rows (DDPGfD's ε_D; 0: none)
    :param random_warmup: act uniformly at random for the first ``learning_starts`` steps (SB3's warm-up)
    :param q_filter: online, the BC loss keeps only the expert rows where the critic rates the
        expert's action above the actor's, Q(s, a) > Q(s, π(s)) (Nair et al. 2018's Q-filter)
    :param q_filter_warmup: environment steps after pre-training over which the filtered rows'
        BC weight falls linearly from 1 to 0 (0: the filter acts at once); it starts after ``critic_warmup``
    :param q_filter_independent: judge the filter with the last critic, which the actor's Q term
        does not climb (needs ``n_critics`` ≥ 2), instead of the first, which it does
    :param q_filter_margin: the actor's action must beat the expert's by this share of the rows'
        mean |Q(s, a)| before the BC loss lets go of a row (0: any margin, Nair et al.'s filter)
    :param q_filter_margin_decay: environment steps over which that margin falls linearly to 0,
        from the step at which the filter is fully on (0: the margin stays for the whole run)
    :param critic_warmup: environment steps after pre-training in which only the critic learns: the
        actor stays the pre-trained one until the critic has seen its own states (0: none)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": CoLPolicy}
    policy: TD3Policy

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str | None,
        demonstrations: Demonstrations | None = None,
        *,
        actor_lr: float = 1e-3,
        online_actor_lr: float | None = None,
        critic_lr: float = 1e-4,
        buffer_size: int = 500_000,
        intervention_capacity: int = 100_000,
        learning_starts: int = 100,
        batch_size: int = 512,
        expert_fraction: float = 0.25,
        tau: float = 1e-3,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 100,
        gradient_steps: int = 50,
        action_noise_sigma: float = 0.25,
        lambda_bc: float = 1.0,
        lambda_a: float = 1.0,
        lambda_q: float = 1.0,
        lambda_l2: float = 1e-5,
        n_step: int = 1,
        lambda_qn: float = 1.0,
        pretrain_steps: int = 20_000,
        pretrain_loss: PretrainLoss = "combined",
        n_critics: int = 1,
        policy_delay: int = 1,
        target_policy_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        q_normalized_alpha: float | None = None,
        bc_all_rows: bool = False,
        prioritized: bool = False,
        per_alpha: float = 0.6,
        per_beta0: float = 0.4,
        per_eps: float = 1e-6,
        per_expert_bonus: float = 0.0,
        random_warmup: bool = False,
        q_filter: bool = False,
        q_filter_warmup: int = 0,
        q_filter_independent: bool = False,
        q_filter_margin: float = 0.0,
        q_filter_margin_decay: int = 0,
        critic_warmup: int = 0,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ):
        policy_kwargs = {**default_policy_kwargs(), "n_critics": n_critics, **(policy_kwargs or {})}
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            actor_lr,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise=None,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=False,
        )
        self.actor_lr, self.critic_lr = actor_lr, critic_lr
        self.online_actor_lr = online_actor_lr
        self.intervention_capacity = intervention_capacity
        self.expert_fraction = expert_fraction
        self.action_noise_sigma = action_noise_sigma
        self.lambda_bc, self.lambda_a, self.lambda_q, self.lambda_l2 = (
            lambda_bc,
            lambda_a,
            lambda_q,
            lambda_l2,
        )
        self.n_step, self.lambda_qn = n_step, lambda_qn
        self.pretrain_steps, self.pretrain_loss = pretrain_steps, pretrain_loss
        self.n_critics, self.policy_delay = n_critics, policy_delay
        self.target_policy_noise, self.target_noise_clip = target_policy_noise, target_noise_clip
        self.q_normalized_alpha, self.bc_all_rows = q_normalized_alpha, bc_all_rows
        self.prioritized = prioritized
        self.per_alpha, self.per_beta0, self.per_eps = per_alpha, per_beta0, per_eps
        self.per_expert_bonus = per_expert_bonus
        self.random_warmup = random_warmup
        self.q_filter, self.q_filter_warmup = q_filter, q_filter_warmup
        self.q_filter_independent, self.q_filter_margin = q_filter_independent, q_filter_margin
        self.q_filter_margin_decay = q_filter_margin_decay
        self.critic_warmup = critic_warmup
        self.pretrained_updates = 0  # pre-training updates done (a resumed run does not redo them)
        self._init_memories()
        self._demonstrations = demonstrations
        if _init_setup_model:
            self._setup_model()

    # -- setup ------------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        if not 0.0 <= self.expert_fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1], got {self.expert_fraction}")
        if self.n_step < 1:
            raise ValueError(f"n_step must be at least 1, got {self.n_step}")
        if self.q_filter_independent and self.n_critics < 2:
            raise ValueError("q_filter_independent judges with a second critic: it needs n_critics >= 2")
        super()._setup_model()
        self.actor = self.policy.actor
        self.actor_target = self.policy.actor_target
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        # Separate learning rates (the paper's 1e-3 and 1e-4): TD3Policy builds both with one.
        # The fused Adam is one kernel per step instead of a Python loop over the tensors (3x here).
        self.actor.optimizer = th.optim.Adam(self.actor.parameters(), lr=self.actor_lr, fused=True)
        self.critic.optimizer = th.optim.Adam(self.critic.parameters(), lr=self.critic_lr, fused=True)
        self._online = list(self.actor.parameters()) + list(self.critic.parameters())
        self._targets = list(self.actor_target.parameters()) + list(self.critic_target.parameters())
        self._critic_params = list(self.critic.parameters())
        self._actor_weights, self._critic_weights = weight_matrices(self.actor), weight_matrices(self.critic)
        if self.action_noise_sigma > 0:
            n = int(np.prod(self.action_space.shape))
            self.action_noise = NormalActionNoise(np.zeros(n), self.action_noise_sigma * np.ones(n))
        self._add_initial_demonstrations()

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "actor_target",
            "critic_target",
            "_online",
            "_targets",
            "_critic_params",
            "_actor_weights",
            "_critic_weights",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []

    # -- the loss ---------------------------------------------------------------------------------
    def losses(
        self, batch: Batch, update_actor: bool = True, bc_only: bool = False, online: bool = False
    ) -> dict[str, th.Tensor]:
        """Every term of the combined loss on ``batch``, weighted sums as ``actor`` and ``critic``.

        ``bc_only`` keeps only L_BC at weight 1 (and the actor's L2): the pre-training of the BC
        baselines, whatever ``lambda_bc`` (which weighs the online phase; ``bc+ddpg`` sets it to 0).
        ``online`` marks an update after pre-training, where ``q_filter`` applies.
        """
        obs, act = batch.observations, batch.actions
        out: dict[str, th.Tensor] = {}
        zero = obs.new_zeros(())
        if bc_only:
            out["q"] = out["l2_critic"] = zero
            critic_loss = zero
        else:
            ns = batch.nstep
            with th.no_grad():
                # One pass of the target networks for the 1-step and the n-step bootstrap states.
                nxt = (
                    batch.next_observations
                    if ns is None
                    else th.cat([batch.next_observations, ns.next_observations])
                )
                next_q = self._target_q(nxt)
                target = batch.rewards + (1.0 - batch.terminated) * self.gamma * next_q[: len(obs)]
                if ns is not None:
                    target_n = ns.rewards + (1.0 - ns.terminated) * ns.discounts * next_q[len(obs) :]
            qs = self.critic(obs, act)
            out["q"], tds = self._td_loss(qs, target, batch.weights)
            out["td"] = tds[0].detach()
            out["l2_critic"] = l2_of(self._critic_weights)
            critic_loss = self.lambda_q * out["q"] + self.lambda_l2 * out["l2_critic"]
            if ns is not None:
                out["qn"] = self._td_loss(qs, target_n, batch.weights)[0]
                critic_loss = critic_loss + self.lambda_qn * out["qn"]
        actor_loss = zero
        if update_actor:
            pi = self.actor(obs)
            # The actor term must not move the critic: its parameters stop recording here.
            q_pi = None if bc_only else frozen_forward(self.critic.q1_forward, self._critic_params, obs, pi)
            rows = slice(None) if self.bc_all_rows else slice(0, batch.n_expert)
            if self.bc_all_rows or batch.n_expert:
                sq = (pi[rows] - act[rows]) ** 2
                if self.q_filter and online and q_pi is not None:
                    # Imitate the expert only where the critic rates its action above the actor's.
                    judge = -1 if self.q_filter_independent else 0
                    q_expert = qs[judge][rows].detach()
                    if self.q_filter_independent:
                        # The actor climbs the first critic, so it rates pi(s) high by construction.
                        with th.no_grad():
                            q_actor = self.critic(obs[rows], pi[rows])[-1]
                    else:
                        q_actor = q_pi[rows].detach()
                    # A critic fresh from pre-training has seen only expert actions: ease the filter in.
                    eased = self.num_timesteps - self.critic_warmup
                    margin = self._filter_margin(eased - self.q_filter_warmup) * q_expert.abs().mean()
                    keep = (q_expert + margin > q_actor).to(sq.dtype)
                    out["q_filter_kept"] = keep.mean()
                    rest = 1.0 - eased / self.q_filter_warmup if self.q_filter_warmup else 0.0
                    if rest > 0:
                        keep = keep + (1.0 - keep) * rest
                    sq = sq * keep
                out["bc"] = sq.mean()
            else:
                out["bc"] = zero
            out["l2_actor"] = l2_of(self._actor_weights)
            # BC pre-training clones at full weight: lambda_bc weighs the online phase (bc+ddpg: 0).
            bc_weight = 1.0 if bc_only else self.lambda_bc
            actor_loss = bc_weight * out["bc"] + self.lambda_l2 * out["l2_actor"]
            if q_pi is not None:
                out["a"] = -q_pi.mean()
                if self.q_normalized_alpha is not None:
                    out["a"] = out["a"] * (
                        self.q_normalized_alpha / q_pi.abs().mean().detach().clamp_min(1e-6)
                    )
                actor_loss = actor_loss + self.lambda_a * out["a"]
            else:
                out["a"] = zero
        out["actor"], out["critic"] = actor_loss, critic_loss
        return out

    def _filter_margin(self, since_full: int) -> float:
        """The Q-filter's margin ``since_full`` environment steps after the filter is fully on."""
        if not self.q_filter_margin_decay:
            return self.q_filter_margin
        left = 1.0 - max(since_full, 0) / self.q_filter_margin_decay
        return self.q_filter_margin * max(left, 0.0)

    def _target_q(self, next_obs: th.Tensor) -> th.Tensor:
        """Q'(s', π'(s')) (TD3's smoothing noise on π'(s') if set; the minimum over the critics)."""
        next_act = self.actor_target(next_obs)
        if self.target_policy_noise > 0:
            noise = th.randn_like(next_act) * self.target_policy_noise
            next_act = (next_act + noise.clamp(-self.target_noise_clip, self.target_noise_clip)).clamp(-1, 1)
        next_qs = self.critic_target(next_obs, next_act)
        return next_qs[0] if len(next_qs) == 1 else th.min(th.cat(next_qs, dim=1), dim=1, keepdim=True)[0]

    @staticmethod
    def _td_loss(
        qs: tuple[th.Tensor, ...], target: th.Tensor, weights: th.Tensor | None
    ) -> tuple[th.Tensor, list[th.Tensor]]:
        """Σ over the critics of the (importance-weighted) mean squared TD error, and the errors."""
        tds = [q - target for q in qs]
        if weights is None:
            return sum((td * td).mean() for td in tds), tds  # type: ignore[return-value]
        return sum((weights * td * td).mean() for td in tds), tds  # type: ignore[return-value]

    def _update(
        self,
        batch: Batch,
        update_actor: bool,
        bc_only: bool = False,
        online: bool = False,
        update_targets: bool | None = None,
    ) -> dict[str, th.Tensor]:
        """One step of both optimisers; the targets follow if ``update_targets`` (default: with the actor)."""
        terms = self.losses(batch, update_actor, bc_only, online)
        self.actor.optimizer.zero_grad(set_to_none=True)
        self.critic.optimizer.zero_grad(set_to_none=True)
        (terms["actor"] + terms["critic"]).backward()
        if not bc_only:
            self.critic.optimizer.step()
        if update_actor:
            self.actor.optimizer.step()
        if (update_actor if update_targets is None else update_targets) and not bc_only:
            with th.no_grad():
                th._foreach_lerp_(self._targets, self._online, self.tau)
        return terms

    def _next_batch(self, batch_size: int, expert_only: bool) -> Batch:
        t = self.table
        if self.prioritized and not expert_only:
            progress = 1.0 - self._current_progress_remaining
            beta = self.per_beta0 + (1.0 - self.per_beta0) * progress
            idx, w = t.sample_prioritized(self._rng, batch_size, beta)
            batch = t.batch(idx, w)
        elif expert_only:
            batch = self.mixed_batch(batch_size, 0)
        else:
            batch = self.mixed_batch(*t.split(round(self.expert_fraction * batch_size), batch_size))
        if self.n_step > 1:
            assert batch.indices is not None
            batch = batch._replace(nstep=t.nstep(batch.indices, self.n_step, self.gamma))
        return batch

    def _record(self, sums: th.Tensor, n: int, prefix: str) -> None:
        values = (sums / max(n, 1)).tolist()
        for name, v in zip(
            ("actor_loss", "critic_loss", "bc_loss", "q_loss", "actor_q_loss", "q_n_loss"),
            values,
            strict=True,
        ):
            self.logger.record(f"{prefix}/{name}", v)

    def _accumulate(self, sums: th.Tensor, terms: dict[str, th.Tensor]) -> None:
        keys = ("actor", "critic", "bc", "q", "a", "qn")
        sums += th.stack([terms[k].detach() if k in terms else sums.new_zeros(()) for k in keys])

    def train(self, gradient_steps: int, batch_size: int = 512) -> None:
        """``gradient_steps`` online updates on mixed batches."""
        self.policy.set_training_mode(True)
        if self.online_actor_lr is not None:
            for group in self.actor.optimizer.param_groups:
                group["lr"] = self.online_actor_lr
        sums = th.zeros(6)
        for _ in range(gradient_steps):
            self._n_updates += 1
            batch = self._next_batch(batch_size, expert_only=False)
            # The targets move on the actor's schedule (TD3's delay) also while the actor waits.
            tick = self._n_updates % self.policy_delay == 0
            learn_actor = tick and self.num_timesteps > self.critic_warmup
            terms = self._update(batch, update_actor=learn_actor, online=True, update_targets=tick)
            if self.prioritized:
                self._update_priorities(batch, terms["td"])
            self._accumulate(sums, terms)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self._record(sums, gradient_steps, "train")

    def _update_priorities(self, batch: Batch, td: th.Tensor) -> None:
        assert batch.indices is not None
        pr = np.abs(td.numpy().ravel()) + self.per_eps
        pr[: batch.n_expert] += self.per_expert_bonus
        self.table.update_priorities(batch.indices, pr**self.per_alpha)

    def pretrain(self, steps: int | None = None, on_update=None, log_every: int = 1000) -> int:
        """Pre-train on the expert memory alone; returns the updates done (resumes a partial one).

        Every ``log_every`` updates the mean losses go to the logger (TensorBoard's x-axis counts
        pre-training updates for the ``pretrain/`` tags).
        """
        total = self.pretrain_steps if steps is None else steps
        if self.table.n_expert == 0:
            if total:
                raise ValueError("pre-training needs demonstrations in the expert memory")
            return 0
        if getattr(self, "_logger", None) is None:
            from stable_baselines3.common.logger import configure

            self.set_logger(configure(None, [""]))
        self.policy.set_training_mode(True)
        bc_only = self.pretrain_loss == "bc"
        sums, n, logged, t0 = th.zeros(6), 0, 0, time.perf_counter()
        while self.pretrained_updates < total:
            batch = self._next_batch(self.batch_size, expert_only=True)
            terms = self._update(batch, update_actor=True, bc_only=bc_only)
            self._accumulate(sums, terms)
            self.pretrained_updates += 1
            n += 1
            if on_update is not None:
                on_update(self.pretrained_updates, total)
            if self.pretrained_updates % log_every == 0 or self.pretrained_updates == total:
                self._record(sums, n - logged, "pretrain")
                self.logger.record("pretrain/seconds", time.perf_counter() - t0)
                self.logger.dump(step=self.pretrained_updates)
                sums.zero_()
                logged = n
        if n and bc_only:
            # Only the actor learned: its targets start from it, not from the random initial actor.
            self.actor_target.load_state_dict(self.actor.state_dict())
        return n

    def learn(
        self: SelfCoL,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "CoL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCoL:
        """Pre-train (unless done), then interact for ``total_timesteps`` steps with online updates."""
        return super().learn(
            total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )

    def _before_rollouts(self) -> None:
        # Pre-training happens here, once the logger exists and before the callbacks' training start
        # (an evaluation callback then scores the pre-trained policy at step 0).
        if self.pretrained_updates < self.pretrain_steps and self.table.n_expert:
            self.pretrain()
