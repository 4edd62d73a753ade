"""A compiled behavior tree as a :class:`~opfor.behavior.Behavior`: one tick per decision, one action.

A decision ticks the root once with the decision's percept list and takes the action of the
leaf that acted; its label is that leaf's path (``root/engage/fire``). A tick in
which no leaf acts (the root finished, or is only waiting) takes the tree's ``default_action``
and reports the label ``(default)``; a node name cannot hold parentheses, so no path is that.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

from opfor.behavior.base import Behavior, Vocabulary, dot_text, mermaid_text
from opfor.behavior.tree import nodes as n
from opfor.errors import Location, OpforError

DEFAULT_LABEL = "(default)"


class BehaviorTree(Behavior):
    """A compiled tree: reset it per episode, tick it per decision (``act``)."""

    kind = "behavior_tree"

    def __init__(
        self,
        *,
        name: str,
        source: str,
        text: str,
        vocabulary: Vocabulary,
        root: n.Node,
        leaves: list[n.Action],
        out: list,
        blackboard: dict[str, float | bool],
        state: list,
        default_action: int,
        description: str = "",
        retention: object = None,
        sources: dict[str, str] | None = None,
        rule_files: tuple[tuple[str, str], ...] = (),
        default_location: Location | None = None,
    ):
        self.name, self.source, self.text, self.vocabulary = name, source, text, vocabulary
        self.root, self.leaves, self.default_action = root, leaves, default_action
        self.description, self.retention_spec = description, retention
        self.sources = sources or {source: text}
        self.rule_files = rule_files
        self.default_location = default_location
        self.blackboard_names = tuple(blackboard)
        self.labels = (*(leaf.path for leaf in leaves), DEFAULT_LABEL)
        self._initial = list(blackboard.values())
        # What the tree remembers between ticks, as the nodes and conditions hold it:
        # tick, the scratch slot of an action's elapsed, then the blackboard values.
        self._state = state
        self._bb = slice(2, 2 + len(blackboard))
        self._out = out
        self._root_tick = root.tick
        n.resume_paths(root)
        self.reset()

    def reset(self) -> None:
        """Start an episode: initial blackboard, tick 0, every node not started."""
        self._state[0] = 0
        self._state[self._bb] = self._initial
        self._out[0] = None
        self._label = len(self.labels) - 1
        self.root.reset()

    def act(self, percepts: list[float]) -> int:
        """Tick the tree once; the action of the leaf that acted, or the default action."""
        out = self._out
        leaf = out[0]
        if leaf is not None and leaf.guards is not None:
            # The leaf that acted last is still running: re-check what could take over from it
            # and resume it, without descending from the root (nodes.resume_paths).
            for tick, expected in leaf.guards:
                if tick(percepts) != expected:
                    break
            else:
                if leaf.resume(percepts):
                    self._state[0] += 1
                    return leaf.action
        out[0] = None
        again = self.root.status == n.RUNNING
        status = self._root_tick(percepts)
        leaf = out[0]
        if leaf is None and again and status != n.RUNNING:
            # The root finished a run begun at an earlier decision: it starts over at once.
            self._root_tick(percepts)
            leaf = out[0]
        self._state[0] += 1
        if leaf is None:
            self._label = len(self.labels) - 1
            return self.default_action
        self._label = leaf.label_index
        return leaf.action

    def set_fast_path(self, enabled: bool) -> None:
        """Resume the running leaf directly when nothing above it changes (the default), or always
        tick from the root: both give the same actions, labels and node statuses (a test checks)."""
        if enabled:
            n.resume_paths(self.root)
        else:
            for leaf in self.leaves:
                leaf.guards = None

    @property
    def label_index(self) -> int:
        """Index of the path of the leaf that acted at the last decision (or of ``(default)``)."""
        return self._label

    def label_location(self, index: int) -> Location | None:
        """Where the leaf of label ``index`` is written (``(default)``: the ``default_action:``)."""
        return self.leaves[index].location if index < len(self.leaves) else self.default_location

    @property
    def tick_count(self) -> int:
        """Decisions taken since the last reset."""
        return self._state[0]

    def blackboard(self) -> dict[str, float | bool]:
        """The blackboard's current values by name."""
        return dict(zip(self.blackboard_names, self._state[self._bb], strict=True))

    def nodes(self) -> Iterator[n.Node]:
        """Every node, depth first in the order written."""
        return self.root.walk()

    @property
    def sha256(self) -> str:
        """Hash of the file's text and of every file it includes, in load order."""
        h = hashlib.sha256()
        for text in self.sources.values():
            h.update(text.encode())
        return h.hexdigest()

    def diagram(self, fmt: str = "mermaid") -> str:
        """The tree as a mermaid flowchart or a graphviz digraph, children left to right in order."""
        if fmt not in ("mermaid", "dot"):
            raise OpforError(f"unknown diagram format '{fmt}'; use mermaid or dot")
        nodes = list(self.root.walk())
        ids = {id(node): f"n{i}" for i, node in enumerate(nodes)}
        rows: list[tuple[str, n.Node, list[str]]] = []
        for node in nodes:
            lines = [f"subtree {node.subtree}"] if node.subtree else []
            if isinstance(node, n.Action):
                lines.append(node.path)
            elif node.name:
                lines.append(node.name)
            lines.append(node.describe(self.vocabulary.actions))
            rows.append((ids[id(node)], node, lines))
        edges = [(ids[id(node)], ids[id(child)]) for node in nodes for child in node.children]
        default = f"no action chosen: {self.vocabulary.actions[self.default_action]}"
        if fmt == "dot":
            shapes = {
                "composite": "box",
                "decorator": "hexagon",
                "condition": "ellipse",
                "action": "box",
                "set": "note",
            }
            out = [f'digraph "{dot_text(self.name)}" {{', "  ordering=out;", '  node [fontname="Helvetica"];']
            for ident, node, lines in rows:
                style = ', style="rounded,filled", fillcolor="#e8f0fe"' if isinstance(node, n.Action) else ""
                label = "\\n".join(dot_text(line) for line in lines)
                out.append(f'  {ident} [shape={shapes[_family(node)]}{style}, label="{label}"];')
            out += [f"  {a} -> {b};" for a, b in edges]
            out.append(f'  default [shape=plaintext, label="{dot_text(default)}"];')
            return "\n".join([*out, "}"])
        shapes_md = {
            "composite": ('["', '"]'),
            "decorator": ('{{"', '"}}'),
            "condition": ('(["', '"])'),
            "action": ('("', '")'),
            "set": ('[["', '"]]'),
        }
        out = ["flowchart TD"]
        for ident, node, lines in rows:
            left, right = shapes_md[_family(node)]
            out.append(f"    {ident}{left}{'<br/>'.join(mermaid_text(line) for line in lines)}{right}")
        out += [f"    {a} --> {b}" for a, b in edges]
        out.append(f'    default["{mermaid_text(default)}"]')
        return "\n".join(out)


def _family(node: n.Node) -> str:
    if isinstance(node, n.Composite):
        return "composite"
    if isinstance(node, n.Decorator):
        return "decorator"
    if isinstance(node, n.Condition):
        return "condition"
    return "action" if isinstance(node, n.Action) else "set"
