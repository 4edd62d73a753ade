"""DAPG (Rajeswaran et al., RSS 2018): behavior cloning, then a demonstration-augmented natural gradient.

After BC pre-training of a Gaussian policy (mean-squared error on the demonstrations, as the
authors' ``mjrl`` does), each iteration collects ``n_steps`` on-policy steps and takes one natural
gradient step along the demonstration-augmented gradient

    g = Σ_(s,a)∈ρ_π ∇log π(a|s)·Â(s,a) + Σ_(s,a)∈ρ_D ∇log π(a|s)·w_k,   w_k = λ0·λ1^k·max Â

(Â: the iteration's GAE advantages, normalised), i.e. the step α·F⁻¹g with the Fisher F of the
policy samples (conjugate gradient on KL Hessian-vector products) and α = √(δ / gᵀF⁻¹g), the
normalised step size δ of NPG. The weight of the demonstrations decays geometrically with the
iteration k. It is built on sb3-contrib's TRPO (natural-gradient machinery, value function,
rollouts), with NPG's fixed normalised step in place of TRPO's line search.

Defaults: λ0 = 0.1, λ1 = 0.95 (the paper's section 4), δ = 0.05, γ = 0.995, GAE λ = 0.97,
policy 32-32 tanh, BC 5 epochs of batch 32 at learning rate 1e-3 (``hand_dapg``'s job config).
"""

from __future__ import annotations

import copy
import math
import time
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from sb3_contrib import TRPO
from sb3_contrib.common.utils import conjugate_gradient_solver
from stable_baselines3.common.distributions import kl_divergence
from stable_baselines3.common.type_aliases import GymEnv
from torch.nn import functional as F

if TYPE_CHECKING:
    from opfor.col.demos import Demonstrations


class DAPG(TRPO):
    """Demo Augmented Policy Gradient on sb3-contrib's TRPO (see the module docstring).

    :param step_size: NPG's normalised step size δ (the KL of each step, approximately)
    :param lambda0: initial weight of the demonstration term, relative to the largest advantage
    :param lambda1: its decay per iteration
    :param pretrain_epochs: BC epochs over the demonstrations before any rollout
    :param bc_batch_size: BC minibatch size
    :param bc_lr: BC Adam learning rate
    """

    def __init__(
        self,
        policy: str,
        env: GymEnv | str | None,
        demonstrations: Demonstrations | None = None,
        *,
        learning_rate: float = 1e-3,
        n_steps: int = 4096,
        batch_size: int = 128,
        gamma: float = 0.995,
        gae_lambda: float = 0.97,
        step_size: float = 0.05,
        lambda0: float = 0.1,
        lambda1: float = 0.95,
        cg_max_steps: int = 10,
        cg_damping: float = 1e-4,
        n_critic_updates: int = 10,
        pretrain_epochs: int = 5,
        bc_batch_size: int = 32,
        bc_lr: float = 1e-3,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ):
        policy_kwargs = {
            "net_arch": {"pi": [32, 32], "vf": [64, 64]},
            "activation_fn": th.nn.Tanh,
            **(policy_kwargs or {}),
        }
        if isinstance(policy_kwargs["net_arch"], list):  # --set net_arch=... sets the policy's layers
            policy_kwargs["net_arch"] = {"pi": policy_kwargs["net_arch"], "vf": [64, 64]}
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            gamma=gamma,
            gae_lambda=gae_lambda,
            cg_max_steps=cg_max_steps,
            cg_damping=cg_damping,
            n_critic_updates=n_critic_updates,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.step_size, self.lambda0, self.lambda1 = step_size, lambda0, lambda1
        self.pretrain_epochs, self.bc_batch_size, self.bc_lr = pretrain_epochs, bc_batch_size, bc_lr
        self.iterations = 0
        self.pretrain_steps = 0
        self.pretrained_updates = 0
        self._demo_obs: th.Tensor | None = None
        self._demo_act: th.Tensor | None = None
        if _init_setup_model:
            self._setup_model()
            if demonstrations is not None:
                self.add_demonstrations(demonstrations)

    def add_demonstrations(self, demos: Demonstrations) -> None:
        """The demonstrations of BC pre-training and of the augmented gradient."""
        self._demo_obs = th.as_tensor(np.asarray(demos.observations, np.float32))
        self._demo_act = th.as_tensor(np.asarray(demos.actions, np.float32))
        self.pretrain_steps = self.pretrain_epochs * math.ceil(len(demos) / self.bc_batch_size)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_demo_obs", "_demo_act"]

    def pretrain(self, on_update=None) -> int:
        """BC on the demonstrations: the Gaussian's mean regressed on the demonstrated actions."""
        if self._demo_obs is None or self._demo_act is None:
            return 0
        actor = [p for n, p in self.policy.named_parameters() if "value" not in n and "log_std" not in n]
        opt = th.optim.Adam(actor, lr=self.bc_lr)
        rng = np.random.default_rng(self.seed)
        n, done, t0 = len(self._demo_obs), 0, time.perf_counter()
        while self.pretrained_updates < self.pretrain_steps:
            order = rng.permutation(n)
            for start in range(0, n, self.bc_batch_size):
                if self.pretrained_updates >= self.pretrain_steps:
                    break
                rows = th.as_tensor(order[start : start + self.bc_batch_size])
                mean = self.policy.get_distribution(self._demo_obs[rows]).distribution.mean
                loss = F.mse_loss(mean, self._demo_act[rows])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.pretrained_updates += 1
                done += 1
                if on_update is not None:
                    on_update(self.pretrained_updates, self.pretrain_steps)
        if done and getattr(self, "_logger", None) is not None:
            self.logger.record("pretrain/bc_loss", float(loss.detach()))
            self.logger.record("pretrain/seconds", time.perf_counter() - t0)
        return done

    def _setup_learn(self, *args: Any, **kwargs: Any):
        result = super()._setup_learn(*args, **kwargs)
        if self.pretrained_updates < self.pretrain_steps:
            self.pretrain()
        return result

    def train(self) -> None:
        """One NPG step along the demonstration-augmented gradient, then the value function's updates."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        data = next(self.rollout_buffer.get(batch_size=None))
        adv = data.advantages
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        with th.no_grad():
            old_dist = copy.copy(self.policy.get_distribution(data.observations))
        # SB3 reuses one distribution object per policy: keep this one before the demonstrations' call.
        dist = copy.copy(self.policy.get_distribution(data.observations))
        ratio = th.exp(dist.log_prob(data.actions) - data.old_log_prob)
        weighted = (ratio * adv).sum()
        count = len(adv)
        weight = 0.0
        if self._demo_obs is not None and self.lambda0 > 0:
            weight = self.lambda0 * self.lambda1**self.iterations * float(adv.max())
            demo_logp = self.policy.get_distribution(self._demo_obs).log_prob(self._demo_act)
            weighted = weighted + weight * th.exp(demo_logp - demo_logp.detach()).sum()
            count += len(demo_logp)
        objective = weighted / count
        kl = kl_divergence(dist, old_dist).mean()
        self.policy.optimizer.zero_grad()
        params, grad, grad_kl, shapes = self._compute_actor_grad(kl, objective)
        fvp = partial(self.hessian_vector_product, params, grad_kl)
        direction = conjugate_gradient_solver(fvp, grad, max_iter=self.cg_max_steps)
        alpha = math.sqrt(self.step_size / max(float(th.dot(grad, direction)), 1e-12))
        with th.no_grad():
            start = 0
            for p, shape in zip(params, shapes, strict=True):
                k = p.numel()
                p.add_(alpha * direction[start : start + k].view(shape))
                start += k
        value_losses = []
        for _ in range(self.n_critic_updates):
            for batch in self.rollout_buffer.get(self.batch_size):
                loss = F.mse_loss(batch.returns, self.policy.predict_values(batch.observations).flatten())
                self.policy.optimizer.zero_grad()
                loss.backward()
                for p in params:  # the value step must not move the policy
                    p.grad = None
                self.policy.optimizer.step()
                value_losses.append(float(loss.detach()))
        self.iterations += 1
        self._n_updates += 1
        self.logger.record("train/policy_objective", float(objective.detach()))
        self.logger.record("train/demo_weight", weight)
        self.logger.record("train/step", alpha)
        self.logger.record("train/value_loss", float(np.mean(value_losses)))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
