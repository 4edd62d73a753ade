"""Behavior retention: did a policy keep what the designer authored?

Three kinds of evidence, all from seeded rollouts in which the authored behavior runs as a
*shadow* beside the source (fed the same percepts, its state evolving on the source's trajectory):

- **rules** the designer writes under ``retention:`` in the behavior file
  (:mod:`opfor.retention.rules`, language in :mod:`opfor.retention.lang`), each with a threshold;
- **shadow agreement**: how often the source does what the behavior would, overall and per state;
- **fingerprints**: action-transition matrices and state occupancy, and their divergence from the
  behavior's own rollouts (:mod:`opfor.retention.measures`).

``evaluate_retention(source, behavior, arena, episodes, seed, thresholds)`` is the call a training
loop makes at each evaluation point; ``build_report`` + ``write_report`` make the report of
``opfor retention``. Reference: ``docs/retention.md``.
"""

from opfor.retention.check import (
    RetentionResult,
    Source,
    evaluate_retention,
    load_reference,
    load_source,
)
from opfor.retention.rules import (
    Rule,
    RuleResult,
    apply_thresholds,
    evaluate_rules,
    load_rules,
    parse_retain,
    parse_rules,
)
from opfor.retention.trace import Trace, TraceRecorder, record_trace

__all__ = [
    "RetentionResult",
    "Rule",
    "RuleResult",
    "Source",
    "Trace",
    "TraceRecorder",
    "apply_thresholds",
    "evaluate_retention",
    "evaluate_rules",
    "load_reference",
    "load_rules",
    "load_source",
    "parse_retain",
    "parse_rules",
    "record_trace",
]
