"""RLPD (Ball, Smith, Kostrikov & Levine, ICML 2023): efficient online RL with offline data.

SAC with three changes that make it learn fast from prior data: every batch is half
demonstrations and half online transitions ("symmetric sampling"), the critics have LayerNorm,
and an ensemble of ``n_critics`` (10) critics whose target is the minimum over ``n_min_qs`` (2)
members drawn at random for each update, trained ``utd_ratio`` (20) times per environment step.
No pre-training. Defaults are those of the authors' code (``ikostrikov/rlpd``, ``configs/rlpd_config.py``
and its README's locomotion command): 256-256 networks, learning rates 3e-4, τ = 0.005, batch 256,
5000 random steps first, target entropy −|A|/2, initial temperature 1, entropy in the backup.

The ensemble is **one stacked network**: each layer's weights are a ``(members, in, out)`` tensor
and a layer is one batched matmul for all members (:class:`EnsembleCritic`), not ten modules.
The target's two members are gathered from the stacked target weights, so the target costs two
members, not ten.
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.sac.policies import SACPolicy
from torch import nn
from torch.nn import functional as F

from opfor.col.base import DemoOffPolicyAlgorithm, ModeSwitchOnce, frozen_forward

if TYPE_CHECKING:
    from opfor.col.demos import Demonstrations


class EnsembleCritic(nn.Module):
    """``members`` Q-networks Q(s, a) evaluated as one: stacked weights, one batched matmul per layer."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        net_arch: list[int],
        members: int,
        layer_norm: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        sizes = [obs_dim + act_dim, *net_arch, 1]
        self.members, self.layer_norm = members, layer_norm
        self.activation = activation_fn()
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.gains = nn.ParameterList()
        self.shifts = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            # Xavier-uniform kernels and zero biases, as flax's Dense in the authors' code.
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            self.weights.append(nn.Parameter(th.empty(members, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.zeros(members, 1, fan_out)))
            if layer_norm and i < len(net_arch):
                self.gains.append(nn.Parameter(th.ones(members, 1, fan_out)))
                self.shifts.append(nn.Parameter(th.zeros(members, 1, fan_out)))

    def forward(self, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """Q-values ``(members, batch, 1)``; ``members`` picks a subset of the ensemble (indices)."""
        x = th.cat([obs, actions], dim=1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:
                w, b = w[members], b[members]
            # Layer 0 broadcasts the shared input over the members; later layers are (E, B, H).
            x = th.baddbmm(b, x.expand(w.shape[0], *x.shape) if x.dim() == 2 else x, w)
            if i < last:
                if self.layer_norm:
                    g, s = self.gains[i], self.shifts[i]
                    if members is not None:
                        g, s = g[members], s[members]
                    x = F.layer_norm(x, x.shape[-1:]) * g + s
                x = self.activation(x)
        return x

    def set_training_mode(self, mode: bool) -> None:
        """SB3's policy interface (no dropout or batch norm here)."""
        self.train(mode)


class RLPDPolicy(ModeSwitchOnce, SACPolicy):
    """SB3's SAC policy whose critic is an :class:`EnsembleCritic` with LayerNorm."""

    def __init__(self, *args: Any, critic_layer_norm: bool = True, **kwargs: Any):
        self.critic_layer_norm = critic_layer_norm
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor=None) -> EnsembleCritic:  # type: ignore[override]
        """The stacked ensemble of ``n_critics`` members."""
        k = self.critic_kwargs
        return EnsembleCritic(
            int(np.prod(self.observation_space.shape)),
            int(np.prod(self.action_space.shape)),  # type: ignore[arg-type]
            list(k["net_arch"]),
            k["n_critics"],
            layer_norm=self.critic_layer_norm,
            activation_fn=k["activation_fn"],
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "critic_layer_norm": self.critic_layer_norm}


class RLPD(DemoOffPolicyAlgorithm):
    """RLPD on SB3's off-policy machinery (see the module docstring for what each default is).

    :param utd_ratio: critic updates per environment step (paper 20); the actor and temperature
        update once per step, on the last of them, as in the authors' code
    :param offline_ratio: share of each batch from the demonstrations (paper 0.5)
    :param n_critics: ensemble size (paper 10)
    :param n_min_qs: members drawn for the target's minimum (paper 2)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": RLPDPolicy}
    policy: RLPDPolicy

    def __init__(
        self,
        policy: str | type[RLPDPolicy],
        env: GymEnv | str | None,
        demonstrations: Demonstrations | None = None,
        *,
        learning_rate: float = 3e-4,
        buffer_size: int = 1_000_000,
        intervention_capacity: int = 100_000,
        learning_starts: int = 5000,
        batch_size: int = 256,
        offline_ratio: float = 0.5,
        tau: float = 0.005,
        gamma: float = 0.99,
        utd_ratio: int = 20,
        n_critics: int = 10,
        n_min_qs: int = 2,
        critic_layer_norm: bool = True,
        init_temperature: float = 1.0,
        target_entropy: float | None = None,
        backup_entropy: bool = True,
        random_warmup: bool = True,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ):
        policy_kwargs = {
            "net_arch": [256, 256],
            "n_critics": n_critics,
            "critic_layer_norm": critic_layer_norm,
            "optimizer_kwargs": {"fused": True},  # one kernel per Adam step (see CoL)
            **(policy_kwargs or {}),
        }
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq=1,
            gradient_steps=utd_ratio,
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
        if n_min_qs > n_critics:
            raise ValueError(f"n_min_qs ({n_min_qs}) cannot exceed n_critics ({n_critics})")
        self.intervention_capacity = intervention_capacity
        self.offline_ratio, self.utd_ratio = offline_ratio, utd_ratio
        self.n_critics, self.n_min_qs = n_critics, n_min_qs
        self.init_temperature, self.target_entropy = init_temperature, target_entropy
        self.backup_entropy, self.random_warmup = backup_entropy, random_warmup
        self._init_memories()
        self._demonstrations = demonstrations
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self.actor, self.critic, self.critic_target = (
            self.policy.actor,
            self.policy.critic,
            self.policy.critic_target,
        )
        if self.target_entropy is None:
            self.target_entropy = -float(np.prod(self.action_space.shape)) / 2.0
        self.log_temperature = th.tensor(math.log(self.init_temperature), requires_grad=True)
        self.temperature_optimizer = th.optim.Adam([self.log_temperature], lr=self.learning_rate, fused=True)  # type: ignore[arg-type]
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())
        self._add_initial_demonstrations()

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "log_temperature",
            "temperature_optimizer",
            "_critic_params",
            "_critic_target_params",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer", "temperature_optimizer"], ["log_temperature"]

    def _critic_update(self, obs, act, rew, next_obs, term, temperature: th.Tensor) -> th.Tensor:
        with th.no_grad():
            next_act, next_logp = self.actor.action_log_prob(next_obs)
            members = th.randperm(self.n_critics)[: self.n_min_qs]
            next_q = self.critic_target(next_obs, next_act, members).min(dim=0).values
            target = rew + (1.0 - term) * self.gamma * next_q
            if self.backup_entropy:
                target = target - (1.0 - term) * self.gamma * temperature * next_logp.unsqueeze(1)
        qs = self.critic(obs, act)
        loss = ((qs - target) ** 2).mean()
        self.critic.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.critic.optimizer.step()
        with th.no_grad():
            th._foreach_lerp_(self._critic_target_params, self._critic_params, self.tau)
        return loss.detach()

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` critic updates on 50/50 minibatches, then one actor and temperature update."""
        self.policy.set_training_mode(True)
        t = self.table
        n_e, n_a = t.split(round(self.offline_ratio * batch_size), batch_size)
        big = self.mixed_batch(n_e, n_a, minibatches=gradient_steps)
        temperature = self.log_temperature.detach().exp()
        critic_loss = th.zeros(())
        for i in range(gradient_steps):
            rows = slice(i * batch_size, (i + 1) * batch_size)
            critic_loss += self._critic_update(
                big.observations[rows],
                big.actions[rows],
                big.rewards[rows],
                big.next_observations[rows],
                big.terminated[rows],
                temperature,
            )
            self._n_updates += 1
        obs = big.observations[rows]
        act, logp = self.actor.action_log_prob(obs)
        q = frozen_forward(self.critic, self._critic_params, obs, act).mean(dim=0).squeeze(1)
        actor_loss = (temperature * logp - q).mean()
        self.actor.optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor.optimizer.step()
        entropy = -logp.detach().mean()
        temp_loss = self.log_temperature.exp() * (entropy - self.target_entropy)
        self.temperature_optimizer.zero_grad(set_to_none=True)
        temp_loss.backward()
        self.temperature_optimizer.step()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", float(critic_loss) / max(gradient_steps, 1))
        self.logger.record("train/actor_loss", float(actor_loss.detach()))
        self.logger.record("train/temperature", float(temperature))
        self.logger.record("train/entropy", float(entropy))
