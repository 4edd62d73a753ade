"""The policies' bases (the paper's eqs. 1-2, 9, 15-16) as stable-baselines3 features extractors.

A base maps a window ``(B, frames, obs_dim)`` to features ``(B, F)`` for the policy and value
heads. ``forward_sequence`` gives features at every position ``(B, T, F)``: the MLP bases have
one position (the whole window), the transformer one per observation, each position seeing only
itself and earlier ones (causal attention), so that cloning can train every position at once.
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class MlpBase(BaseFeaturesExtractor):
    """``layers`` (at least one) ReLU layers of ``hidden`` units over the flattened window (eqs. 1-2, 9)."""

    def __init__(self, observation_space: spaces.Box, hidden: int = 256, layers: int = 2):
        super().__init__(observation_space, features_dim=hidden)
        modules: list[nn.Module] = [nn.Flatten()]
        width = _flat_dim(observation_space)
        for _ in range(layers):
            modules += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.net = nn.Sequential(*modules)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Features of each window."""
        return self.net(observations)

    def forward_sequence(self, observations: torch.Tensor) -> torch.Tensor:
        """Features with a position axis of length 1: a stacked window is one input."""
        return self.net(observations).unsqueeze(1)


class GPT2Base(BaseFeaturesExtractor):
    """A randomly initialised decoder-only GPT-2 over linear embeddings of each observation (eqs. 15-16).

    Built from a ``GPT2Config`` (nothing is downloaded); dropout is 0 everywhere because PPO
    compares the action probabilities of two passes over the same data. Token embeddings are
    unused (``inputs_embeds`` is fed), so the vocabulary has one entry.
    """

    def __init__(
        self, observation_space: spaces.Box, embed: int = 128, transformer_layers: int = 4, heads: int = 4
    ):
        from transformers import GPT2Config, GPT2Model

        frames, obs_dim = observation_space.shape
        super().__init__(observation_space, features_dim=embed)
        config = GPT2Config(
            vocab_size=1,
            n_positions=frames,
            n_embd=embed,
            n_layer=transformer_layers,
            n_head=heads,
            resid_pdrop=0.0,
            embd_pdrop=0.0,
            attn_pdrop=0.0,
            bos_token_id=None,
            eos_token_id=None,
            use_cache=False,
        )
        # Eager attention: as fast as SDPA at these sizes on CPU, deterministic, and it exports to ONNX.
        config._attn_implementation = "eager"
        self.embed = nn.Linear(obs_dim, embed)
        self.transformer = GPT2Model(config)
        self.init_embedding()

    def init_embedding(self) -> None:
        """GPT-2's own embedding init, N(0, initializer_range): observation and position embeddings
        start at one scale, so that attention can tell positions apart (which counting needs)."""
        nn.init.normal_(self.embed.weight, std=self.transformer.config.initializer_range)
        nn.init.zeros_(self.embed.bias)

    def forward_sequence(self, observations: torch.Tensor) -> torch.Tensor:
        """Hidden state at every position of the window (position t attends to 0..t)."""
        return self.transformer(inputs_embeds=self.embed(observations)).last_hidden_state

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """The last position's hidden state: the current step, having seen the whole window."""
        return self.forward_sequence(observations)[:, -1]


def _flat_dim(space: spaces.Box) -> int:
    n = 1
    for d in space.shape:
        n *= d
    return n
