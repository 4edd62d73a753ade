"""The pieces of ``opfor refine`` (:mod:`opfor.refine`): settings, PPO subclass, evaluation points, gate.

- :mod:`opfor.refinement.config`: :class:`RefineConfig` and its YAML loader;
- :mod:`opfor.refinement.ppo`: :class:`RefinePPO` (critic warm-up, interleaved BC) and :class:`BCRegulariser`;
- :mod:`opfor.refinement.evaluation`: :class:`EvalPoint`, :class:`Evaluator`, the gate :func:`choose`;
- :mod:`opfor.refinement.progress`: the progress bar and evaluation lines.
"""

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
    "check_config",
    "choose",
    "load_refine_config",
    "with_overrides",
]
