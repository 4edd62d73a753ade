"""The three policy kinds as one stable-baselines3 ``ActorCriticPolicy``: a base, then policy and value heads.

``mlp`` (eqs. 1-8), ``mlp-fs`` (the same over a stacked window, eq. 9) and ``gpt2`` (eqs. 10-16)
differ only in their base (:mod:`opfor.policies.networks`) and the window length ``frames``.
The base is shared by both heads; each head is ``head_layers`` ReLU layers of ``head_hidden``
units, then a linear layer to the action logits (eq. 7, softmax in the distribution) or to the
value (eq. 8). A :class:`PolicyConfig` says everything needed to rebuild the network, so
``policy.json`` + ``policy.safetensors`` are a complete policy, and ``PPO.load`` rebuilds it
from the ``policy_kwargs`` stored in ``policy.zip``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from opfor.errors import OpforError
from opfor.policies.history import window_space
from opfor.policies.networks import GPT2Base, MlpBase
from opfor.typedconfig import field

KINDS = ("mlp", "mlp-fs", "gpt2")
DEFAULT_FRAMES = {"mlp": 1, "mlp-fs": 16, "gpt2": 16}
"""Window length when none is given: the MLP sees one observation; see docs/cloning.md for the others."""
DEFAULT_FRAME_FEATURES = {"mlp": 0, "mlp-fs": 32, "gpt2": 0}
"""Frame-encoder width when none is given: mlp-fs codes each frame in 32 features (docs/cloning.md)."""
SAVED_BEFORE = {"frame_features": 0}
"""What a saved config that lacks a key meant: runs saved before the frame encoder had none."""


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that shapes a policy network; ``policy.json`` holds it."""

    kind: str = field("mlp", "policy kind: mlp, mlp-fs or gpt2")
    frames: int = field(0, "window length (frames stacked / transformer context); 0: the kind's default")
    hidden: int = field(256, "width of the MLP base's layers (mlp, mlp-fs)", min=1)
    layers: int = field(2, "ReLU layers in the MLP base (mlp, mlp-fs)", min=1)
    frame_features: int = field(
        -1,
        "width of a ReLU layer applied to each frame alone before the window's layers (a runtime "
        "encodes each frame once); 0: the layers see the raw window; -1: the kind's default "
        "(mlp-fs 32, mlp 0)",
        min=-1,
    )
    embed: int = field(128, "transformer embedding size (gpt2)", min=1)
    transformer_layers: int = field(4, "transformer blocks (gpt2)", min=1)
    heads: int = field(4, "attention heads (gpt2); must divide embed", min=1)
    head_hidden: int = field(128, "width of the policy and value heads' hidden layers", min=1)
    head_layers: int = field(1, "hidden layers in each of the policy and value heads", min=0)

    def resolved(self) -> PolicyConfig:
        """This config with ``frames`` filled in and every field checked; OpforError if invalid."""
        if self.kind not in KINDS:
            raise OpforError(f"unknown policy kind '{self.kind}'; kinds are: {', '.join(KINDS)}")
        frames = self.frames or DEFAULT_FRAMES[self.kind]
        for f in dataclasses.fields(self):
            lo, value = f.metadata.get("min"), getattr(self, f.name)
            if lo is not None and value < lo:
                raise OpforError(f"policy option {f.name} must be at least {lo}, got {value}")
        if frames < 1:
            raise OpforError(f"--frames must be at least 1, got {frames}")
        if self.kind == "mlp" and frames != 1:
            raise OpforError(f"policy mlp sees one observation (--frames 1); use mlp-fs for {frames} frames")
        frame_features = (
            DEFAULT_FRAME_FEATURES[self.kind] if self.frame_features == -1 else self.frame_features
        )
        if self.kind == "gpt2" and frame_features:
            raise OpforError("--frame-features is for the MLP kinds; gpt2 embeds each frame already")
        if self.kind == "gpt2" and self.embed % self.heads:
            raise OpforError(f"gpt2 --heads ({self.heads}) must divide --embed ({self.embed})")
        return dataclasses.replace(self, frames=frames, frame_features=frame_features)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Rebuild from ``to_dict`` output, refusing unknown keys; a key missing from an older save
        takes the value it had then (:data:`SAVED_BEFORE`), not today's default."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise OpforError(f"unknown policy config keys {unknown}; known: {sorted(known)}")
        return cls(**(SAVED_BEFORE | data)).resolved()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict."""
        return dataclasses.asdict(self)

    def base(self) -> tuple[type, dict[str, Any]]:
        """The features-extractor class and its keyword arguments."""
        if self.kind == "gpt2":
            return GPT2Base, {
                "embed": self.embed,
                "transformer_layers": self.transformer_layers,
                "heads": self.heads,
            }
        return MlpBase, {"hidden": self.hidden, "layers": self.layers, "frame_features": self.frame_features}


class OpforPolicy(ActorCriticPolicy):
    """An ``ActorCriticPolicy`` built from a :class:`PolicyConfig` (passed as ``policy_config``, a dict).

    ``policy_kwargs={"policy_config": cfg.to_dict()}`` is all SB3 needs to rebuild it, so the
    zip's ``policy_kwargs`` are plain JSON. :meth:`sequence_outputs` is the cloning pass.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule,
        policy_config: dict[str, Any],
        **kwargs: Any,
    ):
        self.policy_config = PolicyConfig.from_dict(policy_config)
        cfg = self.policy_config
        if observation_space.shape[0] != cfg.frames:
            raise OpforError(
                f"observation space {observation_space.shape} is not a window of {cfg.frames} frames"
            )
        base_cls, base_kwargs = cfg.base()
        head = [cfg.head_hidden] * cfg.head_layers
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch={"pi": head, "vf": head},
            activation_fn=nn.ReLU,
            features_extractor_class=base_cls,
            features_extractor_kwargs=base_kwargs,
            share_features_extractor=True,
            normalize_images=False,
            **kwargs,
        )
        if isinstance(self.features_extractor, GPT2Base):
            # SB3's orthogonal init (gain sqrt 2) just overwrote the embedding.
            self.features_extractor.init_embedding()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in (
            "net_arch",
            "activation_fn",
            "features_extractor_class",
            "features_extractor_kwargs",
            "share_features_extractor",
            "normalize_images",
        ):
            data.pop(key, None)
        data["policy_config"] = self.policy_config.to_dict()
        return data

    def sequence_outputs(
        self, windows: torch.Tensor, value_through_base: bool = True, last: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Action logits ``(B, T, A)`` and values ``(B, T)`` at the last ``last`` positions
        (default: every position) of the windows.

        For the MLP kinds T is 1 (the prediction for the window's last step). For gpt2 the input
        may be any run of consecutive steps ``(B, T_in, D)`` (zero rows where there is no step),
        and position t predicts step t from the ``frames`` steps up to it: exactly what the policy
        acts on at that step. Without ``value_through_base`` the value's gradient stops at the
        base's features.
        """
        base = self.features_extractor
        if isinstance(base, GPT2Base):
            features = base.forward_sequence(windows.float(), last=last)
        else:
            features = base.forward_sequence(windows.float())
        latent_pi = self.mlp_extractor.forward_actor(features)
        latent_vf = self.mlp_extractor.forward_critic(features if value_through_base else features.detach())
        return self.action_net(latent_pi), self.value_net(latent_vf).squeeze(-1)

    def logits_and_values(self, windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Action logits ``(B, A)`` and values ``(B,)`` for the current (last) step of each window."""
        features = self.extract_features(windows)
        latent_pi, latent_vf = self.mlp_extractor(features)
        return self.action_net(latent_pi), self.value_net(latent_vf).squeeze(-1)


def build_policy(
    config: PolicyConfig, obs_space: spaces.Box, action_space: spaces.Discrete, lr: float = 3e-4
) -> OpforPolicy:
    """A fresh policy for single observations in ``obs_space`` (the window space is derived)."""
    config = config.resolved()
    return OpforPolicy(
        window_space(obs_space, config.frames),
        action_space,
        lambda _: lr,
        policy_config=config.to_dict(),
    )
