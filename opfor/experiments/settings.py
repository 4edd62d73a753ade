"""One settings tree for a whole pipeline run: the arena, the recording, the policy, cloning, refinement.

A *settings file* is YAML with up to five sections, each the keys of one stage's own config::

    arena:   {episode_steps: 2000}          # ArenaConfig fields, over the experiment's arena
    record:  {steps: 200000, seed: 0}       # RecordSettings (opfor record's options)
    policy:  {kind: gpt2, frames: 12}       # PolicyConfig (opfor clone's --policy, --frames, sizes)
    clone:   {epochs: 5, lr: 3.0e-4}        # CloneConfig (opfor clone's training options)
    refine:  {steps: 100000, ppo: {...}}    # RefineConfig (opfor refine --config's keys)

``opfor clone --config FILE`` reads its ``policy`` and ``clone`` sections, ``opfor refine
--config FILE`` its ``refine`` section, so the best trial of a sweep (``opfor sweep report``'s
``best.yaml``) is handed to both as it is. Experiments (:mod:`opfor.experiments`) merge a shared
tree, a method's own and a trial's parameters (dotted keys such as ``refine.ppo.learning_rate``)
into one tree and build the stages' dataclasses from it, with every problem located.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from opfor.arena import ArenaConfig
from opfor.arena.config import check_arena
from opfor.errors import Diagnostic, Diagnostics, Location, OpforError, did_you_mean
from opfor.typedconfig import field, parse_dataclass, to_plain
from opfor.yamlio import YMap, load_yaml_file, load_yaml_text

SECTIONS = ("arena", "record", "policy", "clone", "refine")


@dataclass(frozen=True)
class RecordSettings:
    """How the behavior's dataset is recorded (the options of ``opfor record``)."""

    steps: int = field(1_000_000, "decisions recorded (whole episodes)", min=1)
    seed: int = field(0, "seed of the recording; episode k uses episode_seed(seed, k)")
    workers: int = field(1, "recording processes", min=1)
    test_fraction: float = field(0.1, "share of episodes held out for the test accuracy", min=0.0, max=0.9)


def _stage_types() -> dict[str, type]:
    # Imported here: torch comes with the clone and refine configs, and the CLI imports this lazily.
    from opfor.clone import CloneConfig
    from opfor.policies import PolicyConfig
    from opfor.refinement.config import RefineConfig

    return {
        "arena": ArenaConfig,
        "record": RecordSettings,
        "policy": PolicyConfig,
        "clone": CloneConfig,
        "refine": RefineConfig,
    }


@dataclass(frozen=True)
class Settings:
    """The stages' configs built from one settings tree (``arena`` is the full arena, overrides applied)."""

    arena: ArenaConfig
    record: RecordSettings
    policy: Any  # opfor.policies.PolicyConfig
    clone: Any  # opfor.clone.CloneConfig
    refine: Any  # opfor.refinement.config.RefineConfig

    def key(self, *sections: str) -> str:
        """A short stable hash of these sections (what a cached dataset or clone was made with)."""
        plain = {s: to_plain(getattr(self, s)) for s in sections}
        return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:12]


def field_at(dotted: str) -> tuple[type, dataclasses.Field] | None:
    """The type and dataclass field a dotted settings key names (``refine.ppo.batch_size``), or None."""
    section, *rest = dotted.split(".")
    cls: Any = _stage_types().get(section)
    if cls is None or not rest:
        return None
    for i, part in enumerate(rest):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if part not in fields:
            return None
        tp = typing.get_type_hints(cls)[part]
        if i == len(rest) - 1:
            return (None, fields[part]) if dataclasses.is_dataclass(tp) else (tp, fields[part])
        if not dataclasses.is_dataclass(tp):
            return None
        cls = tp
    return None


def unknown_key_message(dotted: str) -> str:
    """Why a dotted key names no setting, with the closest names at the level where it went wrong."""
    section, *rest = dotted.split(".")
    types = _stage_types()
    if section not in types:
        return (
            f"unknown setting '{dotted}': '{section}' is not a section{did_you_mean(section, SECTIONS)}; "
            f"sections are {', '.join(SECTIONS)}"
        )
    cls: Any = types[section]
    prefix = section
    for part in rest:
        names = [f.name for f in dataclasses.fields(cls)]
        if part not in names:
            return f"unknown setting '{dotted}': {prefix} has no '{part}'{did_you_mean(part, names)}"
        tp = typing.get_type_hints(cls)[part]
        if not dataclasses.is_dataclass(tp):
            break
        cls, prefix = tp, f"{prefix}.{part}"
    return f"'{dotted}' is a group of settings, not one value: name one of its keys"


def merge_trees(base: Any, over: Any) -> Any:
    """``over`` laid over ``base``: mappings merge key by key, anything else replaces (locations kept)."""
    if not (isinstance(base, dict) and isinstance(over, dict)):
        return copy.copy(over)
    out = YMap(base)
    out.location = getattr(over, "location", None) or getattr(base, "location", Location("<settings>"))
    out.key_locations = {**getattr(base, "key_locations", {}), **getattr(over, "key_locations", {})}
    out.value_locations = {**getattr(base, "value_locations", {}), **getattr(over, "value_locations", {})}
    out.value_quoted = {**getattr(base, "value_quoted", {}), **getattr(over, "value_quoted", {})}
    for k, v in over.items():
        out[k] = merge_trees(base[k], v) if k in base else v
    return out


def set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """A copy of the plain tree with ``dotted`` set to ``value`` (intermediate mappings created)."""
    out = copy.deepcopy(_plain(tree))
    node = out
    *parents, last = dotted.split(".")
    for part in parents:
        node = node.setdefault(part, {})
    node[last] = value
    return out


def _plain(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _plain(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_plain(v) for v in tree]
    return tree


def check_sections(node: YMap, diags: Diagnostics, allowed: tuple[str, ...] = SECTIONS) -> None:
    """Every top-level key of a settings tree is a known section holding a mapping."""
    for key in node:
        if key not in allowed:
            diags.error(
                node.key_loc(key),
                f"unknown section '{key}'{did_you_mean(str(key), allowed)}; "
                f"sections are {', '.join(allowed)}",
            )
        elif not isinstance(node[key], dict):
            diags.error(node.value_loc(key), f"'{key}' must be a mapping of its stage's settings")


def build_settings(tree: Any, base_arena: YMap | None = None, source: str = "<settings>") -> Settings:
    """The stages' configs from a settings tree; every problem is an OpforError at its line and column.

    ``tree`` is a YMap (errors point into the user's file) or a plain dict (it is dumped and
    re-read, errors then name ``source``). ``base_arena`` is the experiment's arena file, which
    the tree's ``arena`` section overrides field by field.
    """
    from opfor.refinement.config import check_config

    if not isinstance(tree, YMap):
        tree = load_yaml_text(yaml.safe_dump(_plain(tree or {}), sort_keys=False) or "{}", source)
        if not isinstance(tree, YMap):
            tree = _empty(source)
    diags = Diagnostics()
    check_sections(tree, diags)
    diags.raise_if_errors()
    types = _stage_types()
    built: dict[str, Any] = {}
    for name, cls in types.items():
        node = tree.get(name)
        if name == "arena" and base_arena is not None:
            node = merge_trees(base_arena, node) if node is not None else base_arena
        if node is None:
            built[name] = cls()
            continue
        built[name] = parse_dataclass(cls, node, diags, prefix=f"{name}.")
        if name == "arena":
            check_arena(built[name], diags, node.location)
    diags.raise_if_errors()
    where = tree.value_loc("refine") if "refine" in tree else tree.location
    built["refine"] = check_config(built["refine"], where)
    if "policy" in tree:
        _resolve_policy(built, tree)
    return Settings(**built)


def _resolve_policy(built: dict[str, Any], tree: YMap) -> None:
    try:
        built["policy"] = built["policy"].resolved()
    except OpforError as exc:
        loc = tree.value_loc("policy")
        raise OpforError(
            [dataclasses.replace(d, location=d.location or loc) for d in exc.diagnostics]
        ) from None


def _empty(source: str) -> YMap:
    node = YMap()
    node.location = Location(source)
    node.key_locations, node.value_locations, node.value_quoted = {}, {}, {}
    return node


def load_arena_node(path: str | Path | None) -> YMap | None:
    """An arena file as a YAML tree (``kind: arena`` dropped), to lay settings over; None for the built-in."""
    if path is None:
        return None
    node = load_yaml_file(path, "arena file")
    if "kind" in node:
        if node["kind"] != "arena":
            raise OpforError(
                Diagnostic(node.value_loc("kind"), f"an arena file has 'kind: arena', got '{node['kind']}'")
            )
        del node["kind"]
    return node


def load_settings_file(path: str | Path, what: str = "settings file") -> YMap:
    """A settings file (sections arena, record, policy, clone, refine) as a located YAML tree."""
    node = load_yaml_file(path, what)
    diags = Diagnostics()
    check_sections(node, diags)
    diags.raise_if_errors()
    return node


def load_clone_settings(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A settings file's ``policy`` and ``clone`` sections as checked field values (``opfor clone``)."""
    from opfor.clone import CloneConfig
    from opfor.policies import PolicyConfig

    node = load_settings_file(path)
    diags = Diagnostics()
    out = []
    for name, cls in (("policy", PolicyConfig), ("clone", CloneConfig)):
        section = node.get(name)
        if section is None:
            out.append({})
            continue
        parse_dataclass(cls, section, diags, prefix=f"{name}.")
        out.append({k: _plain(v) for k, v in section.items()})
    diags.raise_if_errors()
    return out[0], out[1]


def settings_tree(settings: Settings, sections: tuple[str, ...], base_arena: ArenaConfig | None) -> dict:
    """A plain settings tree of ``sections``; its ``arena`` holds only what differs from ``base_arena``."""
    tree: dict[str, Any] = {}
    for name in sections:
        plain = to_plain(getattr(settings, name))
        if name == "arena":
            plain = _diff(plain, to_plain(base_arena or ArenaConfig()))
            if not plain:
                continue
        tree[name] = plain
    return tree


def _diff(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in a.items():
        if isinstance(v, dict) and isinstance(b.get(k), dict):
            if d := _diff(v, b[k]):
                out[k] = d
        elif b.get(k) != v:
            out[k] = v
    return out
