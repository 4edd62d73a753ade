"""The one interface every authored behavior offers downstream, and the vocabulary it is written in."""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path

from opfor.behavior.expr import Call, Getter
from opfor.errors import Diagnostics, Location, OpforError, did_you_mean
from opfor.yamlio import YMap, YSeq, check_mapping, load_yaml_text, read_text

# The kind of a file that holds only retention rules: behaviors include it, `opfor retention
# --rules` and `opfor refine --rules` take it; opfor.retention.rules reads its rules.
RULES_KIND = "retention"


@dataclass(frozen=True)
class Vocabulary:
    """The percept names a condition may read and the action names a behavior may emit.

    The arena supplies it (``opfor.arena.VOCABULARY``): authoring knows nothing of the arena.
    """

    percepts: tuple[str, ...]
    actions: tuple[str, ...]

    def action_index(self, name: str) -> int | None:
        """Index of an action name, or None."""
        try:
            return self.actions.index(name)
        except ValueError:
            return None

    def unknown_action(self, name: object) -> str:
        """The message for an action name that is not in the vocabulary."""
        return (
            f"unknown action '{name}'{did_you_mean(str(name), self.actions)}; "
            f"actions are: {', '.join(self.actions)}"
        )


class ConditionScope:
    """Conditions over percepts plus extra named values, read from one flat list per decision.

    The context a compiled condition receives is ``percepts + extras``: percept ``i`` is item
    ``i``, extra ``k`` is item ``len(percepts) + k``. ``itemgetter`` keeps each read in C.
    """

    def __init__(self, vocabulary: Vocabulary, extras: Sequence[str] = ()):
        self.vocabulary = vocabulary
        self.index = {name: i for i, name in enumerate((*vocabulary.percepts, *extras))}

    def variable(self, name: str) -> Getter | None:
        """A getter for a percept or extra value."""
        i = self.index.get(name)
        return itemgetter(i) if i is not None else None

    def names(self) -> list[str]:
        """Every readable name."""
        return list(self.index)

    def function(self, call: Call, compile_arg) -> Getter | None:
        """Behaviors' conditions have no functions."""
        return None


class Behavior(ABC):
    """An authored behavior: reset it, feed it percepts each decision, read its label.

    ``act`` takes the percept values of one observation as a list in ``vocabulary.percepts``
    order and returns one action index. ``label`` names where the behavior is (a state-machine
    state or a tree's active path); ``labels`` lists every label it can report, so a label is
    also recorded as its index.
    """

    kind: str
    name: str
    source: str
    text: str
    vocabulary: Vocabulary
    labels: tuple[str, ...]
    # The rules files (kind: retention) the behavior includes, as (path, text) read at load time.
    rule_files: tuple[tuple[str, str], ...] = ()

    @abstractmethod
    def reset(self) -> None:
        """Return to the start of an episode."""

    @abstractmethod
    def act(self, percepts: list[float]) -> int:
        """Decide one action from the percept values of the current observation."""

    @property
    @abstractmethod
    def label_index(self) -> int:
        """Index into ``labels`` of where the behavior is now (after the last ``act``)."""

    @property
    def label(self) -> str:
        """Where the behavior is now: a state name or a tree path."""
        return self.labels[self.label_index]

    def label_location(self, index: int) -> Location | None:
        """Where label ``index`` is written in the behavior's file (a state, a leaf), if known."""
        return None

    @abstractmethod
    def diagram(self, fmt: str = "mermaid") -> str:
        """The behavior as a mermaid or graphviz-dot diagram."""

    @property
    def sha256(self) -> str:
        """Hash of the source text, for dataset and run metadata."""
        return hashlib.sha256(self.text.encode()).hexdigest()


def include_list(node: YMap, diags: Diagnostics) -> list[tuple[str, Location]]:
    """The entries of a file's ``include:`` list with their locations (bad entries reported)."""
    items = node.get("include")
    if items is None:
        return []
    if not isinstance(items, YSeq):
        diags.error(
            node.value_loc("include"), "'include' must be a list of files, e.g. include: [common.yaml]"
        )
        return []
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, str) or not item:
            diags.error(items.item_loc(i), f"an include must be a file path, got {item!r}")
        else:
            out.append((item, items.item_loc(i)))
    return out


def read_include(
    item: str, loc: Location, including: str, diags: Diagnostics
) -> tuple[str, str, YMap] | None:
    """Read a file named by ``include:`` (relative to the including file): its path as shown,
    text and top-level mapping; None after reporting why it cannot be read."""
    shown = str(Path(including).parent / item)
    try:
        text = read_text(shown, "included file")
    except OpforError as exc:
        diags.error(loc, f"cannot include '{item}': {exc.diagnostics[0].message} ({shown})")
        return None
    try:
        return shown, text, check_mapping(load_yaml_text(text, shown), shown, "included file")
    except OpforError as exc:
        diags.extend(exc.diagnostics)
        return None


def mermaid_text(text: str) -> str:
    """Text for a mermaid label: ``<``, ``>``, ``&`` and ``"`` as entity codes, so a condition such
    as ``ammo < 3`` is shown, not read as HTML or as the end of the label."""
    return text.replace("&", "#amp;").replace('"', "#quot;").replace("<", "#lt;").replace(">", "#gt;")


def dot_text(text: str) -> str:
    """Text for a graphviz quoted string."""
    return text.replace("\\", "\\\\").replace('"', '\\"')
