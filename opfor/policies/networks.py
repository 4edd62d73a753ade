"""The policies' bases (the paper's eqs. 1-2, 9, 15-16) as stable-baselines3 features extractors.

A base maps a window ``(B, frames, obs_dim)`` to features ``(B, F)`` for the policy and value
heads. ``forward_sequence`` gives features at every position ``(B, T, F)``: the MLP bases have
one position (the whole window), the transformer one per observation, each position seeing only
the ``frames`` steps up to itself (local causal attention, relative positions), so that one pass
over a long run of steps gives each of them the features of its own window.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class MlpBase(BaseFeaturesExtractor):
    """``layers`` (at least one) ReLU layers of ``hidden`` units over the flattened window (eqs. 1-2, 9).

    With ``frame_features`` > 0, each observation of the window first goes through one ReLU layer
    of that many units, the same for every frame (:attr:`encoder`), and the layers see the
    ``frames x frame_features`` codes instead of the raw window: a frame's code depends on that
    frame alone, so a runtime computes it once, when the frame arrives, and keeps it for the
    window's next ``frames - 1`` decisions (:mod:`opfor.runtime`).
    """

    def __init__(
        self, observation_space: spaces.Box, hidden: int = 256, layers: int = 2, frame_features: int = 0
    ):
        super().__init__(observation_space, features_dim=hidden)
        frames, obs_dim = observation_space.shape
        self.encoder: nn.Module | None = None
        width = _flat_dim(observation_space)
        if frame_features:
            self.encoder = nn.Sequential(nn.Linear(obs_dim, frame_features), nn.ReLU())
            width = frames * frame_features
        modules: list[nn.Module] = [nn.Flatten()]
        for _ in range(layers):
            modules += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.net = nn.Sequential(*modules)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Features of each window."""
        if self.encoder is not None:
            observations = self.encoder(observations)
        return self.net(observations)

    def forward_sequence(self, observations: torch.Tensor) -> torch.Tensor:
        """Features with a position axis of length 1: a stacked window is one input."""
        return self.forward(observations).unsqueeze(1)


def attention_spans(frames: int, layers: int) -> tuple[int, ...]:
    """How far back each transformer layer attends: ``frames - 1`` steps shared out, lower layers first.

    The spans add up to ``frames - 1``, so the last position of a window sees the whole window
    and no position's features ever depend on anything older: a step's features are the same in
    a window of ``frames`` observations and in any longer sequence that holds that window.
    """
    base, extra = divmod(frames - 1, layers)
    return tuple(base + (1 if i < extra else 0) for i in range(layers))


class GPT2Base(BaseFeaturesExtractor):
    """A randomly initialised decoder-only GPT-2 over linear embeddings of each observation (eqs. 15-16).

    GPT-2's own blocks and final layer norm, built from a ``GPT2Config`` by ``transformers``
    (nothing is downloaded), with two changes that make a step's features depend on its window
    alone, wherever that window sits in a sequence:

    - **Relative positions.** No absolute position embedding: each layer adds to its attention
      scores a learned bias per head and distance (query step minus key step), started at
      ALiBi's slopes so that the heads begin with different reaches into the past.
    - **Local attention.** Layer ``l`` attends to the last :func:`attention_spans` ``[l]`` steps
      (and the step itself); the spans add up to ``frames - 1``. Keys that are no observation
      (all-zero rows: the window's padding before an episode's first step) are never attended.

    So one causal pass over a long run of consecutive steps gives every step exactly the
    features of the window ending there (:meth:`forward_sequence`), at one token per step instead
    of ``frames``. Dropout is 0 everywhere because PPO compares the action probabilities of two
    passes over the same data.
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
            # The exact GELU that GPT-2's tanh formula approximates: on CPU torch computes it
            # about 10x faster (erf is vectorised, tanh's approximation is not), 15% of a step.
            activation_function="gelu",
            bos_token_id=None,
            eos_token_id=None,
            use_cache=False,
        )
        gpt2 = GPT2Model(config)  # GPT-2's initialisation of the blocks (scaled residual projections)
        self.blocks = gpt2.h
        self.ln_f = gpt2.ln_f
        self.initializer_range = config.initializer_range
        self.spans = attention_spans(frames, transformer_layers)
        slopes = 2.0 ** (-8.0 * torch.arange(1, heads + 1) / heads)
        self.distance_bias = nn.ParameterList(
            nn.Parameter(-slopes[:, None] * torch.arange(span + 1)[None, :].float()) for span in self.spans
        )
        self.embed = nn.Linear(obs_dim, embed)
        self.init_embedding()
        self._stream: KVCache | None = None

    def init_embedding(self) -> None:
        """GPT-2's own embedding init, N(0, initializer_range), for the observation embedding."""
        nn.init.normal_(self.embed.weight, std=self.initializer_range)
        nn.init.zeros_(self.embed.bias)

    def forward_sequence(
        self,
        observations: torch.Tensor,
        episode_start: torch.Tensor | None = None,
        last: int | None = None,
        cache: list | None = None,
    ) -> torch.Tensor:
        """Hidden states ``(B, last, F)`` at the last ``last`` positions (default: all) of runs of
        consecutive steps ``(B, T, D)``.

        Position t sees steps ``t - frames + 1 .. t`` of its run, skipping all-zero rows; with
        ``episode_start`` (B, T) bool, not across the start of an episode. A window is the run of
        its ``frames`` steps; any step whose window lies inside a run gets the window's features.
        Each layer computes only the positions that the ones asked for read: for the last step of
        a window, 1 in the top layer, ``1 + span`` below it, and so on. A ``cache`` list receives,
        per layer, the keys, values and key mask of the last ``span`` positions (what the next
        step of the run reads: :meth:`forward_step`).
        """
        observations = observations.float()
        t = observations.shape[1]
        need = [t if last is None else last]  # positions each layer's output must hold, top down
        for span in reversed(self.spans):
            need.append(min(t, need[-1] + span))
        need.reverse()  # need[0]: the embeddings; need[i + 1]: the output of block i
        # A real observation, not padding (amax: 3x cheaper than any(x != 0) on this CPU).
        is_key = (observations.abs().amax(-1) > 0)[:, t - need[0] :]
        episode = None
        if episode_start is not None:
            episode = torch.cumsum(episode_start.long(), dim=1)[:, t - need[0] :]
        hidden = self.embed(observations[:, t - need[0] :])
        layers = zip(self.blocks, self.spans, self.distance_bias, strict=True)
        for i, (block, span, bias) in enumerate(layers):
            n_in, n_out = need[i], need[i + 1]
            keys_in = is_key[:, need[0] - n_in :]
            episode_in = None if episode is None else episode[:, need[0] - n_in :]
            attended, k, v = _local_attention(
                block.attn, block.ln_1(hidden), span, bias, keys_in, episode_in, n_out
            )
            if cache is not None:
                cache.append((k[:, n_in - span :], v[:, n_in - span :], keys_in[:, n_in - span :]))
            hidden = hidden[:, n_in - n_out :] + attended
            hidden = hidden + block.mlp(block.ln_2(hidden))
        return self.ln_f(hidden)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Features ``(B, F)`` of windows ``(B, frames, D)``: the last position's hidden state, the
        current step having seen the whole window.

        Also takes runs of consecutive decisions' windows ``(R, C, frames, D)`` (decision c + 1's
        window is decision c's moved on by one step, or a new episode's) and returns their
        features ``(R * C, F)``, the same as window by window, from one pass over each run's
        ``frames - 1 + C`` steps instead of ``C`` passes over ``frames``.
        """
        if observations.dim() == 4:
            steps, starts = runs_of_windows(observations)
            features = self.forward_sequence(steps, starts, last=observations.shape[1])
            return features.reshape(-1, features.shape[-1])
        if self._stream is not None and not torch.is_grad_enabled():
            return self._stream.features(self, observations.float())
        return self.forward_sequence(observations, last=1)[:, 0]

    @contextlib.contextmanager
    def streaming(self, cache: KVCache | None = None) -> Iterator[KVCache]:
        """Inside this block, inference on a batch of windows (one per arena, as a rollout asks for
        them) reuses the previous call's keys and values (a KV cache): an arena whose window is its
        previous one moved on by one step costs one new position per layer, not a window's.

        Each call checks, arena by arena, that the window really continues the previous one, and
        recomputes the ones that do not (a new episode), so the features are the window pass's; a
        batch of another size (say one terminal window) is computed plainly and leaves the cache
        alone. Weights must not change while a cache is in use (a rollout does not train). Pass
        ``cache`` to keep one across blocks (an agent acting decision by decision).
        """
        previous, self._stream = self._stream, cache or KVCache()
        try:
            yield self._stream
        finally:
            self._stream = previous

    def forward_step(self, observations: torch.Tensor, cache: list) -> tuple[torch.Tensor, list]:
        """Features ``(B, F)`` of the next step of B runs, given each run's new observation ``(B, D)``
        and the ``cache`` of its previous steps (:meth:`forward_sequence`); and the cache moved on."""
        hidden = self.embed(observations)[:, None]  # (B, 1, E)
        moved = []
        for block, bias, (k_old, v_old, key_old) in zip(self.blocks, self.distance_bias, cache, strict=True):
            b, _, e = hidden.shape
            attn = block.attn
            q, k, v = (
                part.view(b, 1, attn.num_heads, attn.head_dim)
                for part in attn.c_attn(block.ln_1(hidden)).split(attn.split_size, dim=2)
            )
            keys, values = torch.cat([k_old, k], 1), torch.cat([v_old, v], 1)  # (B, span + 1, H, dim)
            is_key = torch.cat([key_old, torch.ones(b, 1, dtype=torch.bool)], 1)
            scores = torch.einsum("bhd,bwhd->bhw", q[:, 0], keys) * attn.scaling + bias.flip(-1)
            scores = scores.masked_fill(~is_key[:, None, :], torch.finfo(scores.dtype).min)
            out = torch.einsum("bhw,bwhd->bhd", torch.softmax(scores, dim=-1), values)
            hidden = hidden + attn.c_proj(out.reshape(b, 1, e))
            hidden = hidden + block.mlp(block.ln_2(hidden))
            moved.append((keys[:, 1:], values[:, 1:], is_key[:, 1:]))
        return self.ln_f(hidden)[:, 0], moved


def runs_of_windows(windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The steps ``(R, frames - 1 + C, D)`` of runs of consecutive windows ``(R, C, frames, D)``, and
    which of them start an episode: a decision whose window's previous slot is padding (zeros).

    The first window supplies the ``frames - 1`` steps before the run; each window then adds its
    current observation.
    """
    steps = torch.cat([windows[:, 0, :-1], windows[:, :, -1]], dim=1)
    starts = torch.zeros(steps.shape[:2], dtype=torch.bool, device=windows.device)
    context = windows.shape[2] - 1
    starts[:, context:] = ~(windows[:, :, -2] != 0).any(-1) if context else True
    return steps, starts


ATTENTION_CHUNK = 16
"""Queries per block of the local attention: each block of 16 positions attends to its 16 + span keys."""


def _local_attention(
    attn,
    x: torch.Tensor,
    span: int,
    bias: torch.Tensor,
    is_key: torch.Tensor,
    episode: torch.Tensor | None,
    n: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GPT-2's attention (``attn``'s projections and scaling) of the last ``n`` positions of ``x``
    (B, T, E) over each one's last ``span`` steps and itself, with the per-head distance ``bias``
    (heads, span + 1) added to the scores.

    A position attends to itself always, and to an earlier key within ``span`` steps when it is a
    real observation (``is_key`` (B, T)) of its own episode (``episode`` (B, T) ids, or None).
    The queries go in blocks of :data:`ATTENTION_CHUNK`, each against its block of keys plus the
    ``span`` before it: small matrix products instead of a ``T x T`` one (whose cost grows with the
    run) or a band of per-position products (elementwise work and copies of every key ``span + 1``
    times). Also returns the keys and values ``(B, T, H, dim)`` of all of ``x``.
    """
    b, t, _ = x.shape
    heads, dim = attn.num_heads, attn.head_dim
    q, k, v = (part.view(b, t, heads, dim) for part in attn.c_attn(x).split(attn.split_size, dim=2))
    c = min(ATTENTION_CHUNK, n)
    blocks = -(-n // c)
    m = blocks * c  # query slots: the last n positions, after m - n slots of padding
    width = c + span

    def key_side(z: torch.Tensor, fill) -> torch.Tensor:
        """Positions t - m - span .. t - 1 of ``z``, ``fill`` before the start."""
        lo = t - m - span
        if lo >= 0:
            return z[:, lo:]
        return torch.cat([z.new_full((b, -lo, *z.shape[2:]), fill), z], dim=1)

    queries = q[:, t - n :]
    if m > n:
        queries = torch.cat([queries.new_zeros(b, m - n, heads, dim), queries], dim=1)
    queries = queries.view(b, blocks, c, heads, dim).transpose(2, 3)  # (B, blocks, H, c, dim)
    keys = key_side(k, 0.0).unfold(1, width, c)  # (B, blocks, H, dim, width)
    values = key_side(v, 0.0).unfold(1, width, c)
    distance, band = _block_distances(c, span)  # (c, width): query slot minus key slot, in steps
    allowed = band & key_side(is_key, False).unfold(1, width, c)[:, :, None, :]  # (B, blocks, c, width)
    if episode is not None:
        ep = key_side(episode, -1)
        allowed = allowed & (ep.unfold(1, width, c)[:, :, None, :] == ep[:, span:].reshape(b, blocks, c, 1))
    allowed = allowed | (distance == 0)
    scores = torch.matmul(queries, keys) * attn.scaling + bias[:, distance.clamp(0, span)]
    scores = scores.masked_fill(~allowed[:, :, None], torch.finfo(scores.dtype).min)
    out = torch.matmul(torch.softmax(scores, dim=-1), values.transpose(-1, -2))  # (B, blocks, H, c, dim)
    out = out.transpose(2, 3).reshape(b, m, heads * dim)[:, m - n :].contiguous()
    return attn.c_proj(out), k, v


_DISTANCES: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}


def _block_distances(c: int, span: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For a block of ``c`` queries and its ``c + span`` keys: each pair's distance in steps, and
    whether it lies in the attended band (0 .. span)."""
    if (c, span) in _DISTANCES and not torch.compiler.is_compiling():
        return _DISTANCES[c, span]
    distance = torch.arange(c)[:, None] + span - torch.arange(c + span)[None, :]
    pair = distance, (distance >= 0) & (distance <= span)
    # Only plain tensors are kept: under the ONNX exporter these are fake tensors, which would
    # turn every later eager result into a tensor subclass.
    if type(distance) is torch.Tensor and not torch.compiler.is_compiling():
        _DISTANCES[c, span] = pair
    return pair


class KVCache:
    """The KV cache of :meth:`GPT2Base.streaming`: the last windows, and each layer's keys, values and
    key mask of their last ``span`` steps."""

    def __init__(self):
        self.windows: torch.Tensor | None = None
        self.cache: list = []

    def features(self, base: GPT2Base, windows: torch.Tensor) -> torch.Tensor:
        """The last position's features of ``windows`` (B, frames, D), reusing the cache where it holds."""
        cont = torch.zeros(len(windows), dtype=torch.bool)
        if self.windows is not None:
            if self.windows.shape != windows.shape:
                return base.forward_sequence(windows, last=1)[:, 0]
            cont = (windows[:, :-1] == self.windows[:, 1:]).flatten(1).all(1)
        features = torch.empty(len(windows), base.features_dim)
        cache = [[None] * 3 for _ in base.spans]
        for rows, fresh in ((~cont).nonzero()[:, 0], True), (cont.nonzero()[:, 0], False):
            if len(rows) == 0:
                continue
            if fresh:
                part: list = []
                features[rows] = base.forward_sequence(windows[rows], last=1, cache=part)[:, 0]
            else:
                old = [tuple(t[rows] for t in layer) for layer in self.cache]
                features[rows], part = base.forward_step(windows[rows, -1], old)
            for layer, new in zip(cache, part, strict=True):
                for i, t in enumerate(new):
                    if layer[i] is None:
                        layer[i] = torch.empty((len(windows), *t.shape[1:]), dtype=t.dtype)
                    layer[i][rows] = t
        self.windows, self.cache = windows.clone(), [tuple(layer) for layer in cache]
        return features


def _flat_dim(space: spaces.Box) -> int:
    n = 1
    for d in space.shape:
        n *= d
    return n
