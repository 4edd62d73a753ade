"""A sweep's search space, written in YAML: one entry per setting, each an Optuna distribution.

::

    space:
      policy.frames: {low: 1, high: 20}                     # an integer range
      policy.heads: {choices: [2, 4, 8]}                    # a categorical
      clone.lr: {low: 1.0e-6, high: 1.0e-3, log: true}      # a float range, log-uniform
      arena.episode_steps: {low: 1000, high: 5000, step: 500}

A key is a dotted settings key (:mod:`opfor.experiments.settings`); its field's type decides the
distribution (an int field gives an ``IntDistribution``, a float field a ``FloatDistribution``,
``choices`` a ``CategoricalDistribution``). Unknown keys, low > high, bounds of the wrong type or
outside the field's own bounds, and keys of a stage the method does not run are errors at their
line and column.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from opfor.errors import Diagnostics
from opfor.experiments.settings import field_at, unknown_key_message
from opfor.yamlio import YMap, YSeq

_KEYS = ("low", "high", "log", "step", "choices")


@dataclass(frozen=True)
class Param:
    """One swept setting and its range."""

    key: str  # dotted settings key
    kind: str  # "int", "float" or "categorical"
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self):
        """The Optuna distribution of this parameter."""
        import optuna.distributions as d

        if self.kind == "categorical":
            return d.CategoricalDistribution(self.choices)
        if self.kind == "int":
            return d.IntDistribution(int(self.low), int(self.high), log=self.log, step=int(self.step or 1))
        return d.FloatDistribution(float(self.low), float(self.high), log=self.log, step=self.step)

    def describe(self) -> str:
        """The range as a table cell: ``1-20``, ``1e-06-0.001 (log)``, ``2, 4, 8``."""
        if self.kind == "categorical":
            return ", ".join(str(c) for c in self.choices)
        text = f"{self.low:g}-{self.high:g}"
        if self.step:
            text += f" step {self.step:g}"
        return text + (" (log)" if self.log else "")

    @property
    def numeric(self) -> bool:
        """Whether values can be correlated with the objective (ranges, and numeric choices)."""
        return self.kind != "categorical" or all(
            isinstance(c, int | float) and not isinstance(c, bool) for c in self.choices
        )


def parse_space(node: Any, diags: Diagnostics, stages: tuple[str, ...], method: str) -> list[Param]:
    """The parameters of a ``space:`` mapping; problems go to ``diags`` at their line and column.

    ``stages`` are the settings sections the method uses (a key in another is refused).
    """
    if node is None:
        return []
    if not isinstance(node, YMap):
        diags.error(getattr(node, "location", None), "'space' must map settings keys to ranges")
        return []
    params = []
    for key in node:
        loc = node.key_loc(key)
        dotted = str(key)
        found = field_at(dotted)
        if found is None:
            diags.error(loc, unknown_key_message(dotted))
            continue
        tp, f = found
        if tp is None:
            diags.error(loc, f"'{dotted}' is a group of settings, not one value: name one of its keys")
            continue
        if tp not in (int, float, bool, str):
            diags.error(
                loc, f"'{dotted}' holds a list or mapping; only numbers, flags and names can be swept"
            )
            continue
        section = dotted.split(".")[0]
        if section not in stages:
            diags.error(
                loc,
                f"method '{method}' has no {section} stage, so '{dotted}' would change nothing; "
                f"its stages are {', '.join(stages)}",
            )
            continue
        if param := _parse_param(dotted, node[key], node.value_loc(key), tp, f, diags):
            params.append(param)
    return params


def _parse_param(key: str, spec: Any, loc, tp: type, f, diags: Diagnostics) -> Param | None:
    if not isinstance(spec, YMap):
        diags.error(loc, f"'{key}': give a range {{low: A, high: B}} or {{choices: [...]}}, got {spec!r}")
        return None
    errors = len(diags.errors)
    for k in spec:
        if k not in _KEYS:
            diags.error(spec.key_loc(k), f"'{key}': unknown key '{k}'; a range has {', '.join(_KEYS)}")
    if "choices" in spec:
        return _parse_choices(key, spec, tp, f, diags, errors)
    if tp not in (int, float):
        diags.error(loc, f"'{key}' is {_type_name(tp)}: sweep it with {{choices: [...]}}")
        return None
    for k in ("low", "high"):
        if k not in spec:
            diags.error(loc, f"'{key}': the range has no '{k}'")
    values = {}
    for k in ("low", "high", "step"):
        if k not in spec:
            continue
        v = spec[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or (tp is int and not isinstance(v, int)):
            diags.error(
                spec.value_loc(k), f"'{key}.{k}' must be {_type_name(tp)} like the setting, got {v!r}"
            )
            continue
        values[k] = v
    log = spec.get("log", False)
    if not isinstance(log, bool):
        diags.error(spec.value_loc("log"), f"'{key}.log' must be true or false, got {log!r}")
        log = False
    low, high = values.get("low"), values.get("high")
    if low is not None and high is not None and low > high:
        diags.error(spec.value_loc("low"), f"'{key}': low ({low}) is above high ({high})")
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    for k, v in (("low", low), ("high", high)):
        if v is None:
            continue
        if lo is not None and v < lo:
            diags.error(spec.value_loc(k), f"'{key}.{k}' ({v}) is below the setting's minimum {lo}")
        if hi is not None and v > hi:
            diags.error(spec.value_loc(k), f"'{key}.{k}' ({v}) is above the setting's maximum {hi}")
    if log and low is not None and low <= 0:
        diags.error(spec.value_loc("low"), f"'{key}': a log range needs low above 0, got {low}")
    step = values.get("step")
    if step is not None and step <= 0:
        diags.error(spec.value_loc("step"), f"'{key}.step' must be above 0, got {step}")
    if log and step is not None and (tp is float or step != 1):
        diags.error(spec.value_loc("step"), f"'{key}': a log range cannot have a step")
    if len(diags.errors) > errors:
        return None
    return Param(key, "int" if tp is int else "float", low, high, log, step)


def _parse_choices(key: str, spec: YMap, tp: type, f, diags: Diagnostics, errors: int) -> Param | None:
    choices = spec["choices"]
    for k in ("low", "high", "step", "log"):
        if k in spec:
            diags.error(spec.key_loc(k), f"'{key}': give either choices or a range, not both")
    if not isinstance(choices, YSeq) or not choices:
        diags.error(spec.value_loc("choices"), f"'{key}.choices' must be a non-empty list")
        return None
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    values = []
    for i, c in enumerate(choices):
        ok = isinstance(c, tp) and not (tp is not bool and isinstance(c, bool))
        if tp is float and isinstance(c, int) and not isinstance(c, bool):
            c, ok = float(c), True
        if not ok:
            diags.error(choices.item_loc(i), f"'{key}' choice {c!r} is not {_type_name(tp)}")
            continue
        numeric = isinstance(c, int | float) and not isinstance(c, bool)
        if numeric and ((lo is not None and c < lo) or (hi is not None and c > hi)):
            diags.error(choices.item_loc(i), f"'{key}' choice {c} is outside the setting's bounds")
            continue
        values.append(c)
    if len(set(map(repr, values))) != len(values):
        diags.error(spec.value_loc("choices"), f"'{key}.choices' lists a value twice")
    if len(diags.errors) > errors:
        return None
    return Param(key, "categorical", choices=tuple(values))


def _type_name(tp: type) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))
