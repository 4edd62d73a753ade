"""Safe YAML loading that remembers where every key and value came from.

Mappings load as :class:`YMap` and sequences as :class:`YSeq`, plain ``dict``/``list``
subclasses that also carry the :class:`~opfor.errors.Location` of each key and value, so a
validator can say ``FILE:LINE:COL`` about anything it rejects. Only YAML's safe types are built:
no tag in a user's file can construct a Python object. A file is read within limits (its size,
its number of values with aliases expanded, its nesting), each refused with a located message
that names the limit, so a huge file or an alias bomb costs milliseconds, not minutes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from opfor.errors import Diagnostic, Location, OpforError

# Limits on what one file may hold, so that no input can exhaust time or memory: bytes read,
# YAML values (scalars, lists, mappings; aliases expanded), and how deep lists and mappings nest.
MAX_FILE_BYTES = 2**20
MAX_NODES = 100_000
MAX_DEPTH = 100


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


def _mark_location(path: str, mark: yaml.Mark) -> Location:
    return Location(path, mark.line + 1, mark.column + 1)


def _quoted(node: yaml.Node) -> bool:
    return isinstance(node, yaml.ScalarNode) and node.style in ("'", '"')


def _too_deep(path: str, mark: yaml.Mark) -> OpforError:
    return OpforError(
        Diagnostic(
            _mark_location(path, mark),
            f"lists and mappings nest more than {MAX_DEPTH} deep here (the limit): flatten the file",
        )
    )


def _size_text(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 2**10:.1f} KiB" if n >= 2**10 else f"{n} bytes"


if yaml.__with_libyaml__:
    from yaml._yaml import CParser

    class _Parser(yaml.composer.Composer, CParser, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
        """libyaml scans and parses (about 6x faster than PyYAML's Python scanner); the composer
        stays Python so that it can enforce the limits below."""

        def __init__(self, stream: str):
            CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)

else:  # pragma: no cover - PyYAML without its C extension
    _Parser = yaml.SafeLoader


class _Loader(_Parser):
    """The safe loader, composing under the limits: nesting depth, node count, alias expansion."""

    source_path: str = "<string>"

    def __init__(self, stream: str):
        super().__init__(stream)
        self.length = len(stream)
        self.depth = 0
        self.nodes = 0
        self.aliases: list[tuple[yaml.Mark, str, yaml.Node]] = []

    def fetch_flow_collection_start(self, token_class: type) -> None:
        # The scanner's work per token grows with the flow nesting ('[[[[...'): stop it early.
        if self.flow_level >= MAX_DEPTH:
            raise _too_deep(self.source_path, self.get_mark())
        super().fetch_flow_collection_start(token_class)

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            node = super().compose_node(parent, index)
            self.aliases.append((event.start_mark, event.anchor, node))
            return node
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise OpforError(
                Diagnostic(
                    _mark_location(self.source_path, event.start_mark),
                    f"this file has more than {MAX_NODES:,} YAML values (the limit; this is value "
                    f"{self.nodes:,}, line {event.start_mark.line + 1} of a {_size_text(self.length)} "
                    "file): split it into smaller files",
                )
            )
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise _too_deep(self.source_path, event.start_mark)
        try:
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1

    def check_expansion(self, root: yaml.Node) -> None:
        """Refuse aliases that make the document recursive or expand it past MAX_NODES values.

        An alias shares its anchor's node, so a few lines can stand for billions of values
        ("billion laughs"); anything that walks the loaded data would then run out of time and
        memory. Sizes are computed once per distinct node, iteratively.
        """
        if not self.aliases:
            return
        size: dict[int, int] = {}
        expanding: set[int] = set()
        stack: list[tuple[yaml.Node, bool]] = [(root, False)]
        while stack:
            node, done = stack.pop()
            key = id(node)
            children = _children(node)
            if done:
                expanding.discard(key)
                size[key] = min(MAX_NODES + 1, 1 + sum(size[id(c)] for c in children))
                continue
            if key in size:
                continue
            if key in expanding:
                mark, anchor, _ = next((a for a in self.aliases if a[2] is node), self.aliases[0])
                raise OpforError(
                    Diagnostic(
                        _mark_location(self.source_path, mark),
                        f"alias *{anchor} is inside the value it refers to (a recursive structure): "
                        "an alias may only repeat a value defined before it",
                    )
                )
            expanding.add(key)
            stack.append((node, True))
            stack.extend((c, False) for c in children)
        if size[id(root)] > MAX_NODES:
            mark, anchor, node = max(self.aliases, key=lambda a: size[id(a[2])])
            repeats = f"{size[id(node)]:,}{'+' if size[id(node)] > MAX_NODES else ''}"
            raise OpforError(
                Diagnostic(
                    _mark_location(self.source_path, mark),
                    f"through its aliases this file stands for more than {MAX_NODES:,} YAML values (the "
                    f"limit; *{anchor} here repeats {repeats}"
                    f" of them, in a {_size_text(self.length)} file): an alias may repeat a part of a "
                    "file, not multiply it",
                )
            )


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return node.value
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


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


def _text_location(path: str, text: str, index: int) -> Location:
    line_start = text.rfind("\n", 0, index) + 1
    return Location(path, text.count("\n", 0, index) + 1, index - line_start + 1)


def load_yaml_text(text: str, path: str) -> Any:
    """Parse YAML text safely, within the limits; syntax errors become an OpforError at the offending line."""
    if len(text) > MAX_FILE_BYTES:
        raise OpforError(
            Diagnostic(
                Location(path, 1, 1),
                f"this text is {_size_text(len(text))}, more than the limit of {_size_text(MAX_FILE_BYTES)}",
            )
        )
    loader = None
    try:
        loader = _Loader(text)
        loader.source_path = path
        node = loader.get_single_node()
        if node is None:
            return None
        loader.check_expansion(node)
        return loader.construct_document(node)
    except yaml.reader.ReaderError as exc:
        character = exc.character if isinstance(exc.character, int) else ord(exc.character)
        raise OpforError(
            Diagnostic(
                _text_location(path, text, exc.position),
                f"character U+{character:04X} cannot appear in YAML text (is this a binary file?)",
            )
        ) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        if mark and exc.problem == "exceeded maximum nesting depth":  # libyaml's own limit, past ours
            raise _too_deep(path, mark) from None
        loc = _mark_location(path, mark) if mark else Location(path, 1, 1)
        problem = exc.problem or exc.context or "malformed YAML"
        raise OpforError(Diagnostic(loc, f"YAML syntax: {problem}")) from None
    except yaml.YAMLError as exc:
        raise OpforError(Diagnostic(Location(path, 1, 1), f"YAML: {exc}")) from None
    finally:
        if loader is not None:
            loader.dispose()


def read_text(path: str | Path, what: str = "file") -> str:
    """Read a user's file (at most MAX_FILE_BYTES), turning a missing, huge, unreadable or
    non-UTF-8 file into a clear, located OpforError."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
            if len(data) > MAX_FILE_BYTES:
                size = os.fstat(f.fileno()).st_size
                shown = (
                    _size_text(size) if size > MAX_FILE_BYTES else f"more than {_size_text(MAX_FILE_BYTES)}"
                )
                raise OpforError(
                    Diagnostic(
                        Location(str(p), 1, 1),
                        f"this {what} is {shown}, more than the limit of {_size_text(MAX_FILE_BYTES)} "
                        "for a file opfor reads as YAML: split it into smaller files",
                    )
                )
    except FileNotFoundError:
        raise OpforError(Diagnostic(Location(str(p)), f"{what} not found; check the path")) from None
    except IsADirectoryError:
        raise OpforError(Diagnostic(Location(str(p)), f"expected a {what}, found a directory")) from None
    except OSError as exc:
        raise OpforError(Diagnostic(Location(str(p)), f"cannot read {what}: {exc.strerror}")) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line_start = data.rfind(b"\n", 0, exc.start) + 1
        loc = Location(
            str(p), data.count(b"\n", 0, exc.start) + 1, len(data[line_start : exc.start].decode("utf-8")) + 1
        )
        raise OpforError(
            Diagnostic(
                loc,
                f"this {what} is not UTF-8 text: byte 0x{data[exc.start]:02x} here is not part of a UTF-8 "
                "character (a binary file, or text saved in another encoding?)",
            )
        ) from None


def check_mapping(data: Any, path: str | Path, what: str = "YAML file") -> YMap:
    """``data`` if it is a YAML mapping, else an OpforError at 1:1 saying what the file holds instead."""
    if isinstance(data, YMap):
        return data
    if data is None:
        found = "it is empty (or only comments)"
    elif isinstance(data, YSeq):
        found = "it is a list ('- ' items) at top level"
    else:
        found = f"it holds a single {type(data).__name__} value"
    where = getattr(data, "location", None) or Location(str(path), 1, 1)
    raise OpforError(
        Diagnostic(where, f"a {what} must be a YAML mapping of 'key: value' lines at top level; {found}")
    )


def load_yaml_file(path: str | Path, what: str = "YAML file") -> YMap:
    """Read and parse a YAML file with locations; the top level must be a mapping."""
    return check_mapping(load_yaml_text(read_text(path, what), str(path)), path, what)
