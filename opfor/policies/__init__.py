"""Neural policies for the kill-box: mlp, mlp-fs and gpt2 SB3 actor-critic policies, one history rule, runs.

- :class:`PolicyConfig`, :func:`build_policy`, :class:`OpforPolicy` (:mod:`opfor.policies.policy`)
- the window every policy acts on: :class:`History`, :class:`HistoryWrapper`,
  :func:`gather_windows` (:mod:`opfor.policies.history`), and :func:`make_env` for SB3
- run dirs: :func:`load_run`, :func:`save_run`, :class:`Run`; :class:`PolicyAgent` to act
"""

from opfor.policies.agent import PolicyAgent
from opfor.policies.history import History, HistoryWrapper, gather_windows, window_rows, window_space
from opfor.policies.policy import DEFAULT_FRAMES, KINDS, OpforPolicy, PolicyConfig, build_policy
from opfor.policies.run import (
    Run,
    arena_differences,
    check_spaces,
    load_run,
    make_env,
    observation_space,
    save_run,
)

__all__ = [
    "DEFAULT_FRAMES",
    "KINDS",
    "History",
    "HistoryWrapper",
    "OpforPolicy",
    "PolicyAgent",
    "PolicyConfig",
    "Run",
    "arena_differences",
    "build_policy",
    "check_spaces",
    "gather_windows",
    "load_run",
    "make_env",
    "observation_space",
    "save_run",
    "window_rows",
    "window_space",
]
