"""CPU threads of torch and onnxruntime: one by default, the fast choice on a machine shared with other jobs.

Both libraries default to a pool of one thread per core whose threads meet at a barrier after
every operation. When another job holds one of the cores, each barrier waits for a thread the OS
has descheduled, and the small operations of opfor's networks turn into waiting: on the 2-core
development machine beside one other CPU-bound job, the first epoch of ``mlp`` on the 1M-step
dataset took 390 s with torch's default against 25 s on one thread (docs/performance.md,
"Threads"). One thread is never far behind on an idle machine at these sizes, so it is every
command's default; ``--threads N`` asks for more (0: the library's own choice, one per core).
An ``OMP_NUM_THREADS`` set in the environment is taken as the user's choice and kept.
"""

from __future__ import annotations

import os
from typing import Any

DEFAULT_THREADS = 1
"""Threads every opfor command gives torch and onnxruntime unless told otherwise."""


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask: fewer than the machine's under taskset)."""
    return len(os.sched_getaffinity(0))


def resolve_threads(threads: int | None = None) -> int:
    """The thread count: ``threads`` if given, else ``$OMP_NUM_THREADS``, else 1; 0 means every core."""
    if threads is None:
        env = os.environ.get("OMP_NUM_THREADS", "")
        threads = int(env) if env.isdigit() else DEFAULT_THREADS
    if threads < 0:
        raise ValueError(f"threads must be at least 0, got {threads}")
    return threads if threads > 0 else usable_cores()


def use_torch_threads(threads: int | None = None) -> int:
    """Set torch's intra-op thread count (:func:`resolve_threads`); returns it."""
    import torch

    n = resolve_threads(threads)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def onnx_session(model: str | bytes, threads: int | None = None) -> Any:
    """An onnxruntime CPU session of ``model`` (a path, or the bytes of one) on :func:`resolve_threads`
    threads, none spinning idle."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = resolve_threads(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # A pool thread that spins between runs takes a core from the game (or the other job).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(model, sess_options=options, providers=["CPUExecutionProvider"])
