"""Experiments as the paper ran them: Bayesian sweeps over a method's settings, and many-seed comparisons.

- :func:`sweep` (``opfor sweep``): Optuna TPE over a search space written in YAML, each trial a
  clone, a refinement and a validation score; failed trials are recorded and the sweep goes
  on; SQLite by default, PostgreSQL to share one study between machines (:mod:`.sweep`);
- :func:`sweep_report` (``opfor sweep report``): correlations with p-values, importances, the
  best trial's settings file (:mod:`.report`);
- :func:`compare` (``opfor compare``): every method N times, Table 2 and 4, retention, IQM and
  bootstrap intervals, the box plot; resumable (:mod:`.compare`).

The stages run through their own public functions (:mod:`.pipeline`); settings files
(:mod:`.settings`) are what ``opfor clone --config`` and ``opfor refine --config`` read.
"""

from opfor.experiments.compare import compare
from opfor.experiments.config import CompareConfig, SweepConfig, load_experiment
from opfor.experiments.report import sweep_report
from opfor.experiments.settings import Settings, build_settings, load_settings_file
from opfor.experiments.sweep import load_study, sweep

__all__ = [
    "CompareConfig",
    "Settings",
    "SweepConfig",
    "build_settings",
    "compare",
    "load_experiment",
    "load_settings_file",
    "load_study",
    "sweep",
    "sweep_report",
]
