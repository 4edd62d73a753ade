"""The batched runtime: one onnxruntime call a frame decides for every agent that asked.

The exported graph (:mod:`opfor.export`) is the whole decision, so a frame is: write each deciding
agent's observation into its ring and gather its window into the batch (one compiled loop), run
the graph once on the batch, read the actions. A ``gpt2`` export, and an ``mlp-fs`` one with its
frame encoder (mlp-fs's default), also has a step graph (``NAME.step.onnx``): there each agent's
state is its KV cache, or the codes of its older frames, instead of its window, and a frame feeds
the new observation only. The session runs on one thread by
default (:mod:`opfor.threads`): a game's frame has other work for the other cores, and small
batches gain nothing from more.

``int8=True`` runs the window graph's first matrix product, most of the decision of an ``mlp-fs``
over the raw window (``--frame-features 0``), in 8-bit integers, and checks every decision: one
whose two likeliest actions are closer than ``int8_margin`` (in log-probability) is decided again
by the float graph, so the actions stay the float policy's wherever the int8 error (below 0.1 on
the reference raw-window ``mlp-fs``) cannot reach.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from opfor.errors import Diagnostic, Location, OpforError
from opfor.runtime.factored import TypeSums, find_first_layer, tail_graph
from opfor.runtime.ring import HistoryRing
from opfor.threads import onnx_session


class PolicyRuntime:
    """An exported opfor policy (``opfor export RUN --onnx FILE``) acting for up to ``max_agents`` agents.

    ``add()`` gives an agent id whose history starts empty; ``act(ids, observations)`` is one
    decision for each listed agent, in one batch; ``reset(id)`` starts that agent's next episode
    (zeros before its next observation, as in training); ``remove(id)`` frees the id. Agents not
    listed in a frame keep their history as it was. After ``act``, :attr:`probs` holds the action
    distributions of that batch, row for row, and with ``values=True`` :attr:`values` their value
    estimates (without, the graphs run without the value head, which acting does not need).
    ``cached`` (default: whenever the export has a step graph: ``gpt2``, and ``mlp-fs`` with a frame
    encoder) keeps each agent's KV cache, or the codes of its older frames, instead of its window.
    ``factored`` (default: whenever the window graph allows it, i.e. ``mlp-fs`` over the raw window
    of kill-box observations, ``--frame-features 0``) computes the first layer from the window's
    non-type values and its rays' type changes (:mod:`opfor.runtime.factored`): the same actions,
    faster for that ``mlp-fs``.
    :attr:`factored` says whether it is on, :attr:`full_frames` how many frames needed the whole
    graph (an observation not of the kill-box form in a window). As :class:`opfor.policies.PolicyAgent`
    does, an agent never chooses a void action (:func:`opfor.arena.void_actions`: firing with an
    empty magazine; and where the file's ``opfor.void_repeated_reload`` is ``true``,
    :func:`opfor.arena.repeated_reloads`: a reload right after its own last action, a reload, drawn
    again from the other actions) unless ``dry_fire=True``; :attr:`probs`
    is then the distribution acted on.
    """

    def __init__(
        self,
        path: str | Path,
        max_agents: int = 256,
        threads: int | None = None,
        int8: bool = False,
        int8_margin: float = 0.25,
        cached: bool = True,
        factored: bool = True,
        values: bool = False,
        dry_fire: bool = False,
    ):
        path = Path(path)
        if max_agents < 1:
            raise ValueError(f"max_agents must be at least 1, got {max_agents}")
        window_graph = _session(path, threads, values)
        meta = window_graph.get_modelmeta().custom_metadata_map
        if "opfor.frames" not in meta:
            raise OpforError(
                Diagnostic(Location(str(path)), "not an opfor policy (no opfor.* metadata)"),
                hint="export the run with: opfor export RUN --onnx FILE",
            )
        self.path = path
        self.frames = int(meta["opfor.frames"])
        self.obs_dim = int(meta["opfor.obs_dim"])
        self.action_names: tuple[str, ...] = tuple(json.loads(meta["opfor.actions"]))
        self.policy_kind: str = json.loads(meta["opfor.policy"])["kind"]
        from opfor.arena import ACTIONS

        self._skip_void = not dry_fire and self.action_names == ACTIONS
        self._skip_repeated_reload = self._skip_void and meta.get("opfor.void_repeated_reload") == "true"
        self.cached = bool(cached and meta.get("opfor.step"))
        self._active = np.zeros(max_agents, np.bool_)
        self._previous = np.full(max_agents, -1, np.int64)
        self._free = list(range(max_agents - 1, -1, -1))
        self.probs = np.zeros((0, len(self.action_names)), np.float32)
        self.values = np.zeros(0, np.float32)
        self._heads = 3 if values else 2  # the outputs before a step graph's state: action, probs[, value]
        self.int8_margin = int8_margin
        self.checked = 0
        """How many decisions of the last ``act`` the float graph took again (``int8`` only)."""
        self._int8 = None
        self._sums: TypeSums | None = None
        self._codes: HistoryRing | None = None
        self.full_frames = 0
        if self.cached:
            if int8:
                raise ValueError("int8 is for the window graph: pass cached=False to use it with this policy")
            self.session = _session(path.with_name(meta["opfor.step"]), threads, values)
            step_meta = self.session.get_modelmeta().custom_metadata_map
        if self.cached and "opfor.frame_code" in step_meta:
            # mlp-fs with a frame encoder: each agent keeps the codes of its window's older frames,
            # the slots before its episode holding the code of a zero observation.
            width = json.loads(step_meta["opfor.frame_code"])["features"]
            feeds = {
                "observation": np.zeros((1, self.obs_dim), np.float32),
                "past": np.zeros((1, self.frames - 1, width), np.float32),
            }
            padding = self.session.run(["code"], feeds)[0][0]
            self._codes = HistoryRing(max_agents, self.frames - 1, width, fill=padding)
            self._past = np.zeros((max_agents, self.frames - 1, width), np.float32)
        elif self.cached:
            layout = json.loads(step_meta["opfor.cache"])
            # Per layer: keys, values (agents, span, heads, head_dim) and which of them are real.
            self._cache = [
                (
                    np.zeros((max_agents, c["span"], c["heads"], c["head_dim"]), np.float32),
                    np.zeros((max_agents, c["span"], c["heads"], c["head_dim"]), np.float32),
                    np.zeros((max_agents, c["span"]), np.bool_),
                )
                for c in layout
            ]
        else:
            self.session = window_graph
            self.ring = HistoryRing(max_agents, self.frames, self.obs_dim)
            self._batch = np.zeros((max_agents, self.frames, self.obs_dim), np.float32)
            threads_used = window_graph.get_session_options().intra_op_num_threads
            if int8:
                self._int8 = onnx_session(_outputs(_int8_first_layer(path), values), threads_used)
            elif factored and self.frames > 1 and self.obs_dim > 2 and (self.obs_dim - 2) % 5 == 0:
                # (One frame, mlp: the layer is small already; the table costs more than it saves.)
                import onnx

                model = onnx.load(str(path))
                layer = find_first_layer(model)
                if layer is not None and layer.weight.shape[1] == self.frames * self.obs_dim:
                    self._sums = TypeSums(layer, max_agents, self.frames, self.obs_dim)
                    tail = tail_graph(model, layer, self.frames, self.obs_dim)
                    self._tail = onnx_session(_outputs(tail, values), threads_used)

    @property
    def factored(self) -> bool:
        """Whether the first layer is computed from the windows' type changes (``factored=True``)."""
        return self._sums is not None

    @property
    def max_agents(self) -> int:
        """How many agents can be active at once."""
        return len(self._active)

    @property
    def agents(self) -> np.ndarray:
        """The ids of the active agents."""
        return np.flatnonzero(self._active)

    def add(self) -> int:
        """A new agent: its id, with an empty history."""
        if not self._free:
            raise ValueError(f"all {self.max_agents} agents are in use; remove one or raise max_agents")
        agent = self._free.pop()
        self._active[agent] = True
        self._clear(agent)
        return agent

    def remove(self, agent: int) -> None:
        """Free an agent's id."""
        self._check(agent)
        self._active[agent] = False
        self._free.append(agent)

    def reset(self, agent: int) -> None:
        """Start agent ``agent``'s next episode: its next observation is the first of its history."""
        self._check(agent)
        self._clear(agent)

    def act(
        self,
        agents: Sequence[int] | np.ndarray,
        observations: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """One decision for each of ``agents`` (distinct ids) from its observation ``(n, obs_dim)``.

        Returns int64 action indices (into :attr:`action_names`): the most probable action of
        each, or, with ``rng``, one sampled from its distribution.
        """
        ids = np.asarray(agents, dtype=np.int64).reshape(-1)
        obs = np.ascontiguousarray(observations, dtype=np.float32)
        n = len(ids)
        if obs.shape != (n, self.obs_dim):
            raise ValueError(f"observations must be ({n}, {self.obs_dim}) for {n} agents, got {obs.shape}")
        if n == 0:
            self.probs, self.values = self.probs[:0], self.values[:0]
            return np.zeros(0, np.int64)
        if ids.min() < 0 or ids.max() >= self.max_agents or not self._active[ids].all():
            bad = [int(a) for a in ids if not (0 <= a < self.max_agents and self._active[a])]
            raise ValueError(f"agents {bad[:5]} are not active; add() them first")
        if n > 1 and len(np.unique(ids)) != n:
            raise ValueError("an agent is listed twice in one act(); one decision per agent per call")
        actions = self._step(ids, obs) if self.cached else self._window(ids, obs)
        if self._skip_void:
            from opfor.arena import RELOAD_MASK, repeated_reloads, void_actions, without_void

            void = void_actions(obs)
            if void.any():
                rows = np.flatnonzero(void.any(axis=1))
                self.probs = np.array(self.probs)  # onnxruntime's output may be read-only
                self.probs[rows] = without_void(self.probs[rows], void[rows])
                actions = np.array(actions)
                actions[rows] = self.probs[rows].argmax(axis=1)
        if rng is not None:
            actions = self._sample(self.probs, rng)
        if self._skip_repeated_reload:
            again = np.flatnonzero(repeated_reloads(actions, self._previous[ids]))
            if len(again):
                self.probs = np.array(self.probs)
                self.probs[again] = without_void(self.probs[again], RELOAD_MASK)
                actions = np.array(actions)
                redrawn = self.probs[again]
                actions[again] = redrawn.argmax(axis=1) if rng is None else self._sample(redrawn, rng)
        self._previous[ids] = actions
        return actions

    def _sample(self, probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        # Inverse-CDF sampling of each row's distribution, all rows at once.
        cdf = np.cumsum(probs, axis=1)
        u = rng.random(len(probs)) * cdf[:, -1]
        return np.minimum((cdf <= u[:, None]).sum(axis=1), len(self.action_names) - 1).astype(np.int64)

    def _window(self, ids: np.ndarray, obs: np.ndarray) -> np.ndarray:
        if self._sums is not None:
            if self._sums.write(self.ring, ids, obs):
                dense, partial = self._sums.first_layer(self.ring.head, ids)
                return self._decide(self._tail.run(None, {"dense": dense, "partial": partial}))
            self.full_frames += 1
            windows = self.ring.gather(ids, self._batch)
            return self._decide(self.session.run(None, {"window": windows}))
        windows = self.ring.push(ids, obs, self._batch)
        if self._int8 is None:
            return self._decide(self.session.run(None, {"window": windows}))
        actions = self._decide(self._int8.run(None, {"window": windows}))
        top2 = np.partition(self.probs, -2, axis=1)[:, -2:]
        with np.errstate(divide="ignore"):
            close = np.flatnonzero(np.log(top2[:, 1]) - np.log(top2[:, 0]) < self.int8_margin)
        self.checked = len(close)
        if len(close):
            again = self.session.run(None, {"window": windows[close]})
            for out, fixed in zip((actions, self.probs, self.values), again, strict=False):
                out[close] = fixed
        return actions

    def _decide(self, out: list[np.ndarray]) -> np.ndarray:
        """The actions of a graph's outputs; its distributions (and values) kept in the attributes."""
        self.probs = out[1]
        self.values = out[2] if self._heads == 3 else self.values[:0]
        return out[0]

    def _step(self, ids: np.ndarray, obs: np.ndarray) -> np.ndarray:
        if self._codes is not None:
            past = self._codes.gather(ids, self._past)
            feeds = {"observation": obs, "past": past}
            out = self.session.run(None, feeds)
            self._codes.write(ids, out[self._heads])
            return self._decide(out)
        # Agents 0..n-1 in order (every agent deciding every frame) read and write their caches in
        # place; any other set is gathered and scattered back.
        first = int(ids[0])
        in_order = np.array_equal(ids, first + np.arange(len(ids)))
        rows: Any = slice(first, first + len(ids)) if in_order else ids
        feeds = {"observation": obs}
        for i, layer in enumerate(self._cache):
            for name, part in zip(("past_key", "past_value", "past_mask"), layer, strict=True):
                feeds[f"{name}_{i}"] = part[rows]
        out = self.session.run(None, feeds)
        for i, layer in enumerate(self._cache):
            for j, part in enumerate(layer):
                part[rows] = out[self._heads + 3 * i + j]
        return self._decide(out)

    def _clear(self, agent: int) -> None:
        self._previous[agent] = -1
        if self._codes is not None:
            self._codes.reset(agent)
        elif self.cached:
            for layer in self._cache:
                for part in layer:
                    part[agent] = 0
        else:
            self.ring.reset(agent)
            if self._sums is not None:
                self._sums.reset(agent)

    def _check(self, agent: int) -> None:
        if not (0 <= agent < self.max_agents and self._active[agent]):
            raise ValueError(f"agent {agent} is not active")


def _session(path: Path, threads: int | None, values: bool) -> Any:
    if not path.is_file():
        raise OpforError(
            Diagnostic(Location(str(path)), "no such ONNX file"),
            hint="write one with: opfor export RUN --onnx FILE",
        )
    try:
        return onnx_session(str(path) if values else _outputs(path.read_bytes(), values), threads)
    except Exception as exc:  # onnxruntime (and onnx) raise their own exception types for unreadable files
        raise OpforError(Diagnostic(Location(str(path)), f"onnxruntime cannot load it: {exc}")) from None


def _outputs(model: bytes, values: bool) -> bytes:
    """The graph as it is, or, without ``values``, without its ``value`` output and the nodes only
    that output needs (an opfor policy's value head: a game's agents act on ``probs`` alone)."""
    if values:
        return model
    import onnx

    proto = onnx.load_from_string(model)
    graph = proto.graph
    kept = [o for o in graph.output if o.name != "value"]
    if len(kept) == len(graph.output):
        return model
    needed = {o.name for o in kept}
    for node in reversed(graph.node):
        if needed.intersection(node.output):
            needed.update(node.input)
    nodes = [n for n in graph.node if needed.intersection(n.output)]
    del graph.output[:]
    graph.output.extend(kept)
    del graph.node[:]
    graph.node.extend(nodes)
    inits = [i for i in graph.initializer if i.name in needed]
    del graph.initializer[:]
    graph.initializer.extend(inits)
    return proto.SerializeToString()


def _int8_first_layer(path: Path) -> bytes:
    """The exported graph with its first matrix product in int8: weights per output channel, the
    window in steps of 1/255 (its values lie in [0, 1] and every window holds both, so the scale is
    the same whatever else is in the batch: an agent's decision does not depend on the others')."""
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(path))
    first = next(n for n in model.graph.node if n.op_type in ("Gemm", "MatMul"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "int8.onnx"
        # The quantizer splits a Gemm into MatMul + Add and names the product NAME_MatMul.
        names = [first.name, f"{first.name}_MatMul"]
        logging.disable(logging.WARNING)  # the quantizer's advice to pre-process, on the root logger
        try:
            quantize_dynamic(
                model, out, weight_type=QuantType.QInt8, per_channel=True, nodes_to_quantize=names
            )
        finally:
            logging.disable(logging.NOTSET)
        quantized = onnx.load(str(out))
        if sum(n.op_type == "MatMulInteger" for n in quantized.graph.node) != 1:
            raise OpforError(Diagnostic(Location(str(path)), "could not put its first layer in int8"))
        return out.read_bytes()
