"""Safe YAML loading that remembers where every key and value came from.

Mappings load as :class:`YMap` and sequences as :class:`YSeq`, plain ``dict``/``list``
subclasses that also carry the :class:`~opfor.errors.Location` of each key and value, so a
validator can say ``FILE:LINE:COL`` about anything it rejects. Only YAML's safe types are built:
no tag in a user's file can construct a Python object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from opfor.errors import Diagnostic, Location, OpforError


class YMap(dict):
    """A YAML mapping with the location of the mapping, each key and each value."""

    location: Location
    key_locations: dict[Any, Location]
    value_locations: dict[Any, Location]
    value_quoted: dict[Any, bool]

    def key_loc(self, key: Any) -> Location:
        """Where ``key`` is written (the mapping's own location if it is absent)."""
        return self.key_locations.get(key, self.location)

    def value_loc(self, key: Any) -> Location:
        """Where the value of ``key`` starts (the mapping's own location if it is absent)."""
        return self.value_locations.get(key, self.location)

    def text_loc(self, key: Any) -> Location:
        """Where the text of a scalar value starts, past an opening quote."""
        loc = self.value_loc(key)
        return loc.shifted(1) if self.value_quoted.get(key) else loc


class YSeq(list):
    """A YAML sequence with the location of the sequence and of each item."""

    location: Location
    item_locations: list[Location]
    item_quoted: list[bool]

    def item_loc(self, index: int) -> Location:
        """Where item ``index`` starts."""
        return self.item_locations[index] if index < len(self.item_locations) else self.location

    def text_loc(self, index: int) -> Location:
        """Where the text of a scalar item starts, past an opening quote."""
        loc = self.item_loc(index)
        quoted = index < len(self.item_quoted) and self.item_quoted[index]
        return loc.shifted(1) if quoted else loc


def _location(loader: _Loader, node: yaml.Node) -> Location:
    mark = node.start_mark
    return Location(loader.source_path, mark.line + 1, mark.column + 1)


def _quoted(node: yaml.Node) -> bool:
    return isinstance(node, yaml.ScalarNode) and node.style in ("'", '"')


class _Loader(yaml.SafeLoader):
    source_path: str = "<string>"


def _construct_map(loader: _Loader, node: yaml.MappingNode) -> YMap:
    loader.flatten_mapping(node)
    result = YMap()
    result.location = _location(loader, node)
    result.key_locations, result.value_locations, result.value_quoted = {}, {}, {}
    yield result
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, str | int | float | bool) or key is None:
            raise OpforError(Diagnostic(_location(loader, key_node), "mapping keys must be plain names"))
        if key in result:
            raise OpforError(
                Diagnostic(
                    _location(loader, key_node),
                    f"duplicate key '{key}' (first at line {result.key_locations[key].line})",
                )
            )
        result[key] = loader.construct_object(value_node, deep=True)
        result.key_locations[key] = _location(loader, key_node)
        result.value_locations[key] = _location(loader, value_node)
        result.value_quoted[key] = _quoted(value_node)


def _construct_seq(loader: _Loader, node: yaml.SequenceNode) -> YSeq:
    result = YSeq()
    result.location = _location(loader, node)
    result.item_locations = [_location(loader, n) for n in node.value]
    result.item_quoted = [_quoted(n) for n in node.value]
    yield result
    result.extend(loader.construct_object(n, deep=True) for n in node.value)


_Loader.add_constructor("tag:yaml.org,2002:map", _construct_map)
_Loader.add_constructor("tag:yaml.org,2002:seq", _construct_seq)


def load_yaml_text(text: str, path: str) -> Any:
    """Parse YAML text safely; syntax errors become an OpforError at the offending line."""
    loader = _Loader(text)
    loader.source_path = path
    try:
        return loader.get_single_data()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        loc = Location(path, mark.line + 1, mark.column + 1) if mark else Location(path)
        problem = exc.problem or exc.context or "malformed YAML"
        raise OpforError(Diagnostic(loc, f"YAML syntax: {problem}")) from None
    except yaml.YAMLError as exc:
        raise OpforError(Diagnostic(Location(path), f"YAML: {exc}")) from None
    finally:
        loader.dispose()


def read_text(path: str | Path, what: str = "file") -> str:
    """Read a user's file, turning a missing or unreadable file into a clear OpforError."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise OpforError(Diagnostic(Location(str(p)), f"{what} not found; check the path")) from None
    except IsADirectoryError:
        raise OpforError(Diagnostic(Location(str(p)), f"expected a {what}, found a directory")) from None
    except UnicodeDecodeError:
        raise OpforError(Diagnostic(Location(str(p)), f"{what} is not UTF-8 text")) from None
    except OSError as exc:
        raise OpforError(Diagnostic(Location(str(p)), f"cannot read {what}: {exc.strerror}")) from None


def load_yaml_file(path: str | Path, what: str = "YAML file") -> Any:
    """Read and parse a YAML file with locations; the top level must be a mapping."""
    text = read_text(path, what)
    data = load_yaml_text(text, str(path))
    if not isinstance(data, YMap):
        raise OpforError(Diagnostic(Location(str(path), 1, 1), f"{what} must be a YAML mapping at top level"))
    return data
