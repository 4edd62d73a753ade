"""Many NPCs per frame: an exported policy deciding for N agents in one batched onnxruntime call.

A game loop calls :meth:`PolicyRuntime.act` once a frame with the ids and observations of the
agents that decide in it; each agent keeps its own window of the last ``frames`` observations in
a ring buffer (:class:`HistoryRing`; for ``gpt2`` its KV cache, for ``mlp-fs``'s default frame
encoder the codes of its older frames), so a frame writes one observation per agent and never
shifts a window. Needs nothing of opfor's training stack (no torch): numpy, numba and
onnxruntime, and the ``.onnx`` file ``opfor export`` writes. See docs/runtime.md.
"""

from opfor.runtime.ring import HistoryRing
from opfor.runtime.runtime import PolicyRuntime

__all__ = ["HistoryRing", "PolicyRuntime"]
