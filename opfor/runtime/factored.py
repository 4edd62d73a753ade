"""A raw-window ``mlp-fs`` window's first layer from what changes in it, the same result as the product.

The first layer of a window graph is ``W1 @ window + b1``: 16 observations of 207 values into
256 units, most of a decision's arithmetic. Of a kill-box observation's ``5 * rays + 2`` values,
``4 * rays`` are each ray's one-hot type (nothing, enemy, friend, wall), and a ray's type changes
in about one frame in ten. So the layer splits, exactly, into

- a dense product of the other values (each ray's distance, the magazine and the fired flag:
  ``rays + 2`` per frame, a fifth of the window), left to onnxruntime in the rest of the
  exported graph (:func:`tail_graph`), and
- the types' share, summed from precomputed columns of ``W1`` (:class:`TypeSums`): a ray whose
  type is ``k`` in slots ``a..b`` of the window adds ``sum(W1[slot s, ray, k] for s in a..b)``,
  so with ``P[b, r, k]`` the sum over slots ``0..b``, the ray adds ``P[last slot, r, k_last]``
  plus, at each slot ``b`` where its type changes from ``ki`` to ``kj``, ``P[b, r, ki] - P[b,
  r, kj]``: one column for the newest frame and one per change, instead of ``16 x 4`` products.

Both parts are the product's own terms, summed in another order (float32 rounding apart, the
same pre-activations; tests check the actions against torch's on 10,000 recorded states). A
frame whose observation is not of that form (a type value other than 0 or 1, two bits set) makes
the runtime take the whole graph for that frame instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

TYPES = 4  # per ray: nothing, enemy, friend, wall (opfor.arena.killbox)
NONE = TYPES  # code of a ray with no type bit set: padding before an episode, or an all-zero row


@dataclass(frozen=True)
class FirstLayer:
    """Where a window graph's first layer is: its weight ``(units, frames * obs_dim)`` and bias."""

    weight: np.ndarray
    bias: np.ndarray
    node: str  # the Gemm node
    reshape: str  # the node flattening the window into it


def find_first_layer(model) -> FirstLayer | None:
    """The ``window -> Reshape -> Gemm(transB=1)`` head of an exported MLP graph, or None."""
    from onnx import numpy_helper

    graph = model.graph
    init = {i.name: i for i in graph.initializer}
    reshape = next((n for n in graph.node if "window" in n.input), None)
    if reshape is None or reshape.op_type != "Reshape":
        return None
    users = [n for n in graph.node if reshape.output[0] in n.input]
    if len(users) != 1 or users[0].op_type != "Gemm":
        return None
    gemm = users[0]
    attrs = {a.name: a for a in gemm.attribute}
    if attrs.get("transB") is None or attrs["transB"].i != 1 or ("transA" in attrs and attrs["transA"].i):
        return None
    if any(name in attrs and attrs[name].f != 1.0 for name in ("alpha", "beta")):
        return None
    bias_name = gemm.input[2] if len(gemm.input) > 2 else ""
    if gemm.input[1] not in init or (bias_name and bias_name not in init):
        return None
    weight = numpy_helper.to_array(init[gemm.input[1]])
    # The exporter leaves out a bias that is all zeros.
    bias = numpy_helper.to_array(init[bias_name]) if bias_name else np.zeros(weight.shape[0], np.float32)
    return FirstLayer(weight.astype(np.float32), bias.astype(np.float32), gemm.name, reshape.name)


def dense_columns(obs_dim: int) -> np.ndarray:
    """The observation's values that are not type bits: each ray's distance, then the rest."""
    rays = (obs_dim - 2) // 5
    return np.array([5 * r for r in range(rays)] + list(range(5 * rays, obs_dim)), np.int64)


def tail_graph(model, layer: FirstLayer, frames: int, obs_dim: int) -> bytes:
    """The exported graph with its first layer fed ``dense`` ``(n, frames * len(dense_columns))``
    (the window's non-type values, oldest frame first) and ``partial`` ``(n, units)`` (bias plus
    the types' share): ``Gemm(dense, W1[:, those columns], partial)`` in place of the window's."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    cols = dense_columns(obs_dim)
    flat = (np.arange(frames)[:, None] * obs_dim + cols[None, :]).reshape(-1)
    graph = model.graph
    gemm = next(n for n in graph.node if n.name == layer.node)
    units = layer.weight.shape[0]
    nodes = [
        helper.make_node("Gemm", ["dense", "dense_weight", "partial"], [gemm.output[0]], transB=1)
        if n.name == layer.node
        else n
        for n in graph.node
        if n.name != layer.reshape
    ]
    used = {i for n in nodes for i in n.input}
    inits = [i for i in graph.initializer if i.name in used]
    inits.append(numpy_helper.from_array(np.ascontiguousarray(layer.weight[:, flat]), "dense_weight"))
    inputs = [
        helper.make_tensor_value_info("dense", TensorProto.FLOAT, ["batch", len(flat)]),
        helper.make_tensor_value_info("partial", TensorProto.FLOAT, ["batch", units]),
    ]
    tail = helper.make_graph(nodes, "opfor_factored", inputs, list(graph.output), inits)
    out = helper.make_model(tail, opset_imports=list(model.opset_import))
    out.ir_version = model.ir_version
    onnx.checker.check_model(out)
    return out.SerializeToString()


class TypeSums:
    """The types' share of the first layer for many agents' windows, kept as compact rings.

    Per agent: each frame's type code per ray (``codes``) and its non-type values (``dense``),
    oldest overwritten first as in :class:`~opfor.runtime.ring.HistoryRing`, whose ``head``
    it shares. ``table`` holds, as rows of ``units`` float32 values, the newest frame's column
    per ray and type, then one per slot, ray and change of type (computed in float64).
    """

    def __init__(self, layer: FirstLayer, capacity: int, frames: int, obs_dim: int):
        units = layer.weight.shape[0]
        rays = (obs_dim - 2) // 5
        self.frames, self.rays, self.units = frames, rays, units
        self.columns = dense_columns(obs_dim)
        w = layer.weight.astype(np.float64).T.reshape(frames, obs_dim, units)
        # direct[s, r, k]: W1's column for slot s, ray r, type k; prefix over slots, none = 0.
        direct = np.stack([w[:, 5 * r + 1 : 5 * r + 1 + TYPES] for r in range(rays)], axis=1)
        prefix = np.concatenate([np.cumsum(direct, axis=0), np.zeros((frames, rays, 1, units))], axis=2)
        newest = prefix[frames - 1].reshape(rays * (TYPES + 1), units)
        # change[b, r, ki, kj] = prefix[b, r, ki] - prefix[b, r, kj], for each ki != kj
        pairs = [(i, j) for i in range(TYPES + 1) for j in range(TYPES + 1) if i != j]
        change = np.stack([prefix[: frames - 1, :, i] - prefix[: frames - 1, :, j] for i, j in pairs], 2)
        self.table = np.concatenate([newest, change.reshape(-1, units)]).astype(np.float32)
        pair_index = np.full((TYPES + 1, TYPES + 1), -1, np.int64)
        for p, (i, j) in enumerate(pairs):
            pair_index[i, j] = p
        self.pair_index = pair_index
        self.bias = layer.bias
        self.codes = np.full((capacity, frames, rays), NONE, np.int8)
        # Frames left before a row not of the factored form leaves an agent's window (0: none).
        self.tainted = np.zeros(capacity, np.int64)
        self.dense = np.zeros((capacity, frames, len(self.columns)), np.float32)
        self._batch_dense = np.zeros((capacity, frames * len(self.columns)), np.float32)
        self._partial = np.zeros((capacity, units), np.float32)
        most = capacity * rays * frames
        self._ops = np.zeros((3, most), np.int64)  # row, agent, then the agents sorted by row
        self._starts = np.zeros(len(self.table) + 1, np.int64)

    def reset(self, agent: int) -> None:
        """Agent ``agent``'s window is all padding again."""
        self.codes[agent] = NONE
        self.dense[agent] = 0.0
        self.tainted[agent] = 0

    def write(self, ring, agents: np.ndarray, observations: np.ndarray) -> bool:
        """Write each agent's observation (into ``ring`` too, moving its head on); False if the
        window of one of them holds a row not of the factored form (then the frame needs the whole
        graph)."""
        return _write(
            ring.ring,
            ring.head,
            self.codes,
            self.dense,
            self.tainted,
            self.columns,
            agents,
            observations,
            self.rays,
        )

    def first_layer(self, head: np.ndarray, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``dense`` and ``partial`` inputs of the tail graph for these agents' windows."""
        n = len(agents)
        _first_layer(
            self.codes,
            self.dense,
            head,
            agents,
            self.table,
            self.pair_index,
            self.bias,
            self._batch_dense,
            self._partial,
            self._ops,
            self._starts,
        )
        return self._batch_dense[:n], self._partial[:n]


@njit(cache=True)
def _write(ring, head, codes, dense, tainted, columns, agents, observations, rays):  # pragma: no cover
    frames = ring.shape[1]
    ok = True
    for j in range(agents.shape[0]):
        a = agents[j]
        h = head[a]
        obs = observations[j]
        ring[a, h] = obs
        bad = False
        for r in range(rays):
            code = NONE
            for k in range(TYPES):
                v = obs[5 * r + 1 + k]
                if v == 1.0 and code == NONE:
                    code = k
                elif v != 0.0:
                    bad = True
            codes[a, h, r] = code
        if bad:
            tainted[a] = frames
        elif tainted[a] > 0:
            tainted[a] -= 1
        if tainted[a] > 0:
            ok = False
        for c in range(columns.shape[0]):
            dense[a, h, c] = obs[columns[c]]
        h += 1
        head[a] = 0 if h == frames else h
    return ok


@njit(cache=True, fastmath=True)
def _first_layer(
    codes, dense, head, agents, table, pair_index, bias, batch_dense, partial, ops, starts
):  # pragma: no cover - compiled
    frames, rays = codes.shape[1], codes.shape[2]
    width = dense.shape[2]
    units = table.shape[1]
    pairs = (TYPES + 1) * TYPES
    newest_rows = rays * (TYPES + 1)
    n = agents.shape[0]
    count = 0
    for j in range(n):
        a = agents[j]
        h = head[a]  # the oldest slot: the next one to be overwritten
        for s in range(frames):
            slot = h + s
            if slot >= frames:
                slot -= frames
            batch_dense[j, s * width : (s + 1) * width] = dense[a, slot]
        for u in range(units):
            partial[j, u] = bias[u]
        last = h - 1 if h > 0 else frames - 1
        for r in range(rays):
            k = np.int64(codes[a, last, r])
            if k != NONE:
                ops[0, count] = r * (TYPES + 1) + k
                ops[1, count] = j
                count += 1
        prev = h
        for b in range(frames - 1):
            cur = prev + 1
            if cur == frames:
                cur = 0
            for r in range(rays):
                ki = np.int64(codes[a, prev, r])
                kj = np.int64(codes[a, cur, r])
                if ki != kj:
                    ops[0, count] = newest_rows + (b * rays + r) * pairs + pair_index[ki, kj]
                    ops[1, count] = j
                    count += 1
            prev = cur
    # Row by row over the table (counting sort), so that each row is read from memory once a frame.
    starts[:] = 0
    for o in range(count):
        starts[ops[0, o] + 1] += 1
    for t in range(1, starts.shape[0]):
        starts[t] += starts[t - 1]
    for o in range(count):
        t = ops[0, o]
        ops[2, starts[t]] = ops[1, o]
        starts[t] += 1
    begin = 0
    for t in range(table.shape[0]):
        end = starts[t]
        for q in range(begin, end):
            j = ops[2, q]
            for u in range(units):
                partial[j, u] += table[t, u]
        begin = end
