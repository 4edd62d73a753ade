"""The refinement stage, ``opfor refine``: PPO from a cloned run to a refined run, keeping what was authored.

One module per idea:

- :mod:`~opfor.refinement.loop`: :func:`refine` and the training loop (evaluation points, checkpoints);
- :mod:`~opfor.refinement.plan`: what a run works with (source, arena, dataset, behavior, rules);
- :mod:`~opfor.refinement.model`: the PPO model built for it (arenas, costs, clone weights, BC, constraint);
- :mod:`~opfor.refinement.ppo`: :class:`RefinePPO` (critic warm-up, interleaved BC), :class:`BCRegulariser`;
- :mod:`~opfor.refinement.online`: per-decision rules checked as an episode runs;
- :mod:`~opfor.refinement.costs`: the rules' costs during training, and the retention penalty;
- :mod:`~opfor.refinement.constraint`: retention as a constraint (PID-Lagrangian multipliers);
- :mod:`~opfor.refinement.evaluation`: :class:`EvalPoint`, :class:`Evaluator`, the gate :func:`choose`, tests;
- :mod:`~opfor.refinement.checkpoints`: resumable checkpoints and what resuming requires;
- :mod:`~opfor.refinement.config`: :class:`RefineConfig` and its YAML loader;
- :mod:`~opfor.refinement.progress`: the progress bar and evaluation lines;
- :mod:`~opfor.refinement.average`: :func:`average_runs`, one policy from several refinements of one start;
- :mod:`~opfor.refinement.cli`: the ``opfor refine`` and ``opfor average`` commands.
"""

from opfor.refinement.average import average_runs
from opfor.refinement.checkpoints import resume_config
from opfor.refinement.config import (
    BCConfig,
    CriticWarmupConfig,
    EvalConfig,
    PPOConfig,
    RefineConfig,
    RetainConfig,
    check_config,
    load_refine_config,
    with_overrides,
)
from opfor.refinement.evaluation import EvalPoint, Evaluator, Selection, choose
from opfor.refinement.loop import refine

__all__ = [
    "BCConfig",
    "CriticWarmupConfig",
    "EvalConfig",
    "EvalPoint",
    "Evaluator",
    "PPOConfig",
    "RefineConfig",
    "RetainConfig",
    "Selection",
    "average_runs",
    "check_config",
    "choose",
    "load_refine_config",
    "refine",
    "resume_config",
    "with_overrides",
]
