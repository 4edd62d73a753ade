"""The nodes of a compiled behavior tree: py_trees semantics, adapted to one arena action per tick.

Every node has ``tick(ctx) -> status`` and a ``status`` attribute holding what it returned the
last time it was ticked (``INVALID`` before its first tick and after it is interrupted while
running).
``ctx`` is the decision's percept list, passed down as it is; what the tree itself remembers
between ticks (blackboard values, ``tick``, an action's ``elapsed``) lives in one ``state`` list
that conditions read through :class:`~opfor.behavior.tree.conditions.TreeScope`. A tick
allocates nothing, and the usual tick of a running branch touches as few attributes as it can.

The adaptation to an arena that takes exactly one action per decision:

* An :class:`Action` that acts returns ``RUNNING``; its completion (``SUCCESS``) is seen at the
  next tick, in which it acts no more, so that tick moves on to whatever comes next
  (``duration:`` counts the ticks it acts; ``until:`` is checked before acting).
* Hence a node that acted in this tick returns ``RUNNING``, and so does every ancestor: acting
  ends the tick, and no second action can be chosen in it.
* Where py_trees' Repeat and Retry return ``RUNNING`` and start a finished child again at the
  next tick, these start it again in the same tick, so that no decision is lost.
* A parallel runs at most one acting branch, its last child, beside branches that do not act,
  and skips it in a tick in which the others have already decided the outcome.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from typing import Any, ClassVar

from opfor.errors import Location

INVALID, SUCCESS, FAILURE, RUNNING = 0, 1, 2, 3
STATUS_NAMES = ("INVALID", "SUCCESS", "FAILURE", "RUNNING")
Getter = Callable[[list], Any]
Assign = tuple[int, Getter]  # (state slot, value)


class Node:
    """A node: its name (None when unnamed), children, and the status of its last tick."""

    __slots__ = ("children", "location", "name", "status", "subtree")
    kind: ClassVar[str] = "node"

    def __init__(self, name: str | None, children: Iterable[Node] = (), location: Location | None = None):
        self.name = name
        self.children = tuple(children)
        self.location = location
        self.status = INVALID
        self.subtree: str | None = None  # the subtree's name, on the top node of a referenced subtree

    def tick(self, ctx: list) -> int:
        """Advance one decision; returns SUCCESS, FAILURE or RUNNING."""
        raise NotImplementedError

    def halt(self) -> None:
        """Interrupt a running node (py_trees' ``stop(INVALID)``): it and its running descendants
        become INVALID and start afresh when next ticked. Finished nodes keep their last status."""
        self.status = INVALID
        for child in self.children:
            if child.status == RUNNING:
                child.halt()

    def reset(self) -> None:
        """Forget everything, history included: the start of an episode."""
        self.status = INVALID
        for child in self.children:
            child.reset()

    def walk(self) -> Iterator[Node]:
        """This node and every node below it, depth first, in the order written."""
        yield self
        for child in self.children:
            yield from child.walk()

    @property
    def acts(self) -> bool:
        """Whether an action leaf is in this subtree."""
        return any(child.acts for child in self.children)

    def describe(self, actions: tuple[str, ...]) -> str:
        """One line for diagrams: the kind and its parameters."""
        return self.kind

    def __repr__(self) -> str:
        return f"<{self.kind} {self.name or ''} {STATUS_NAMES[self.status]}>"


# ---------------------------------------------------------------------------------------- leaves


class Condition(Node):
    """SUCCESS when the condition holds, else FAILURE; never RUNNING."""

    __slots__ = ("test", "text")
    kind = "condition"

    def __init__(self, name: str | None, test: Getter, text: str, location: Location | None = None):
        super().__init__(name, (), location)
        self.test, self.text = test, text

    def tick(self, ctx: list) -> int:
        """Evaluate the condition."""
        if self.test(ctx):
            self.status = SUCCESS
            return SUCCESS
        self.status = FAILURE
        return FAILURE

    def describe(self, actions: tuple[str, ...]) -> str:
        """The condition's text."""
        return self.text


class SetValues(Node):
    """Write blackboard values, in the order written (a later one reads an earlier), and succeed."""

    __slots__ = ("assigns", "state", "texts")
    kind = "set"

    def __init__(
        self,
        name: str | None,
        assigns: Iterable[Assign],
        texts: Iterable[str],
        state: list,
        location: Location | None = None,
    ):
        super().__init__(name, (), location)
        self.assigns, self.texts, self.state = tuple(assigns), tuple(texts), state

    def tick(self, ctx: list) -> int:
        """Assign and succeed."""
        state = self.state
        for slot, value in self.assigns:
            state[slot] = value(ctx)
        self.status = SUCCESS
        return SUCCESS

    def describe(self, actions: tuple[str, ...]) -> str:
        """The assignments."""
        return "set " + ", ".join(self.texts)


class Action(Node):
    """One arena action per tick for ``duration`` ticks, or until ``until`` holds, whichever is first.

    A tick in which it acts returns RUNNING and makes its action the decision's (it puts itself
    in ``out[0]``); a tick in which it is done (``elapsed >= duration`` or ``until`` holds, both
    checked before acting) returns SUCCESS without acting. ``elapsed`` counts the ticks it has
    acted since it started; ``until`` and ``set`` read it by that name. ``set`` assignments run
    on every tick it acts. ``duration`` None means no limit (an ``until`` must then end it, or an
    ancestor interrupt it).
    """

    __slots__ = (
        "action",
        "assigns",
        "duration",
        "elapsed",
        "elapsed_slot",
        "guards",
        "label_index",
        "limit",
        "out",
        "path",
        "state",
        "texts",
        "until",
        "until_text",
    )
    kind = "action"

    def __init__(
        self,
        name: str,
        action: int,
        *,
        path: str,
        label_index: int,
        out: list,
        state: list,
        elapsed_slot: int,
        duration: int | None = 1,
        until: Getter | None = None,
        until_text: str = "",
        assigns: Iterable[Assign] = (),
        texts: Iterable[str] = (),
        location: Location | None = None,
    ):
        super().__init__(name, (), location)
        self.action, self.path, self.label_index, self.out = action, path, label_index, out
        self.state, self.elapsed_slot = state, elapsed_slot
        self.until, self.until_text = until, until_text
        self.duration = duration
        self.limit = math.inf if duration is None else duration
        self.assigns, self.texts = tuple(assigns), tuple(texts)
        self.elapsed = 0
        self.guards: tuple[tuple[Callable[[list], int], int], ...] | None = None  # see resume_paths

    def tick(self, ctx: list) -> int:
        """Act (RUNNING) or report that it is done (SUCCESS)."""
        n = self.elapsed if self.status == RUNNING else 0
        state = self.state
        state[self.elapsed_slot] = n
        if n >= self.limit or (self.until is not None and self.until(ctx)):
            self.status = SUCCESS
            return SUCCESS
        for slot, value in self.assigns:
            state[slot] = value(ctx)
        self.elapsed = n + 1
        self.out[0] = self
        self.status = RUNNING
        return RUNNING

    def resume(self, ctx: list) -> bool:
        """Go on acting while RUNNING, as ``tick`` would; False, changing nothing, if it is done."""
        n = self.elapsed
        state = self.state
        state[self.elapsed_slot] = n
        if n >= self.limit or (self.until is not None and self.until(ctx)):
            return False
        for slot, value in self.assigns:
            state[slot] = value(ctx)
        self.elapsed = n + 1
        return True

    def reset(self) -> None:
        """Not started."""
        self.status = INVALID
        self.elapsed = 0

    @property
    def acts(self) -> bool:
        """An action leaf acts."""
        return True

    def describe(self, actions: tuple[str, ...]) -> str:
        """The action and how long it runs."""
        text = actions[self.action]
        if self.until is not None:
            text += f" until {self.until_text}"
            if self.duration is not None:
                text += f", at most {self.duration} ticks"
        elif self.duration is None:
            text += " until interrupted"
        elif self.duration != 1:
            text += f" for {self.duration} ticks"
        if self.texts:
            text += "; set " + ", ".join(self.texts)
        return text


class UntilAction(Action):
    """An action with only an ``until`` (a common case), ticked without the general checks."""

    __slots__ = ()

    def tick(self, ctx: list) -> int:
        """Act until the condition holds."""
        if self.status == RUNNING:
            n = self.elapsed
            self.state[self.elapsed_slot] = n
            if self.until(ctx):
                self.status = SUCCESS
                return SUCCESS
            self.elapsed = n + 1
            self.out[0] = self
            return RUNNING
        self.state[self.elapsed_slot] = 0
        if self.until(ctx):
            self.status = SUCCESS
            return SUCCESS
        self.elapsed = 1
        self.out[0] = self
        self.status = RUNNING
        return RUNNING

    def resume(self, ctx: list) -> bool:
        """Go on acting until the condition holds."""
        n = self.elapsed
        self.state[self.elapsed_slot] = n
        if self.until(ctx):
            return False
        self.elapsed = n + 1
        return True


class TimedAction(Action):
    """An action with only a ``duration`` (the commonest case), ticked without the general checks."""

    __slots__ = ()

    def tick(self, ctx: list) -> int:
        """Act for ``duration`` ticks, then succeed."""
        if self.status == RUNNING:
            n = self.elapsed
            if n >= self.limit:
                self.status = SUCCESS
                return SUCCESS
            self.elapsed = n + 1
            self.out[0] = self
            return RUNNING
        self.elapsed = 1
        self.out[0] = self
        self.status = RUNNING
        return RUNNING

    def resume(self, ctx: list) -> bool:
        """Go on acting for the rest of the duration."""
        n = self.elapsed
        if n >= self.limit:
            return False
        self.elapsed = n + 1
        return True


# ------------------------------------------------------------------------------------ composites


class Composite(Node):
    """A node with an ordered list of children."""

    __slots__ = ("pairs", "running", "ticks")
    memory: ClassVar[bool] = False

    def __init__(self, name: str | None, children: Iterable[Node], location: Location | None = None):
        super().__init__(name, children, location)
        # Bound methods fetched once: a tick then calls them without attribute look-ups.
        self.pairs = tuple((c, c.tick) for c in self.children)
        self.ticks = tuple(c.tick for c in self.children)
        self.running: Node | None = None

    def describe(self, actions: tuple[str, ...]) -> str:
        """Kind and memory."""
        return f"{self.kind}, memory" if self.memory else self.kind


class _ReactiveComposite(Composite):
    """Sequence and selector without memory: every tick from the first child.

    They mirror each other: a sequence moves on past SUCCESS, a selector past FAILURE; the first
    child returning anything else decides, and the child that was running, if another decides
    now, is interrupted (py_trees' priority interrupt).
    """

    __slots__ = ()
    proceed: int

    def tick(self, ctx: list) -> int:
        """Tick children in order until one does not return ``proceed``."""
        proceed = self.proceed
        for child, tick in self.pairs:
            status = tick(ctx)
            if status != proceed:
                running = self.running
                if running is not child:
                    # Another child than last tick's running one decides: interrupt that one.
                    if running is not None and running.status == RUNNING:
                        running.halt()
                    if status == RUNNING:
                        self.running = child
                    elif running is not None:
                        self.running = None
                elif status != RUNNING:
                    self.running = None
                self.status = status
                return status
        self.running = None
        self.status = proceed
        return proceed


class Sequence(_ReactiveComposite):
    """Reactive sequence (``memory: false``): every tick from the first child; all must succeed.

    A child that fails or runs ends the tick's pass; the child that was running, if it is not
    reached (an earlier one failed or runs now), is interrupted.
    """

    __slots__ = ()
    kind = "sequence"
    proceed = SUCCESS


class _MemoryComposite(Composite):
    """Sequence and selector with memory: resume at the running child, finished ones stay done."""

    __slots__ = ("index",)
    memory = True
    proceed: int

    def __init__(self, name: str | None, children: Iterable[Node], location: Location | None = None):
        super().__init__(name, children, location)
        self.index = 0

    def tick(self, ctx: list) -> int:
        """Resume at the running child (the first on a fresh start)."""
        ticks = self.ticks
        proceed = self.proceed
        if self.status == RUNNING:
            i = self.index
            status = ticks[i](ctx)
            if status == RUNNING:  # the usual tick: nothing else changes
                return RUNNING
            if status != proceed:
                self.status = status
                return status
            i += 1
        else:
            i = 0
        n = len(ticks)
        while i < n:
            status = ticks[i](ctx)
            if status != proceed:
                self.index = i
                self.status = status
                return status
            i += 1
        self.status = proceed
        return proceed


class MemorySequence(_MemoryComposite):
    """Sequence with memory (``memory: true``): resumes at the running child; finished ones stay done."""

    __slots__ = ()
    kind = "sequence"
    proceed = SUCCESS


class Selector(_ReactiveComposite):
    """Reactive selector, or fallback (``memory: false``): every tick from the first child.

    The first child that does not fail decides. When it is not the child that was running, that
    lower-priority child is interrupted (py_trees' priority interrupt).
    """

    __slots__ = ()
    kind = "selector"
    proceed = FAILURE


class MemorySelector(_MemoryComposite):
    """Selector with memory (``memory: true``): resumes at the running child, not re-checking earlier ones."""

    __slots__ = ()
    kind = "selector"
    proceed = FAILURE


SUCCESS_ON_ALL, SUCCESS_ON_ONE = "success_on_all", "success_on_one"


class Parallel(Composite):
    """Ticks every child each tick; FAILURE if one fails, SUCCESS by its policy, else RUNNING.

    ``success_on_all``: every child has succeeded (with ``synchronise``, a child that succeeded
    is not ticked again until the parallel finishes); ``success_on_one``: at least one has.
    Failure wins over success. At most one child acts, and it is the last: it is skipped in a
    tick in which the others have already decided the outcome. Children still running when the
    parallel finishes are interrupted.
    """

    __slots__ = ("actor", "done", "one", "policy", "synchronise")
    kind = "parallel"

    def __init__(
        self,
        name: str | None,
        children: Iterable[Node],
        policy: str,
        synchronise: bool = True,
        location: Location | None = None,
    ):
        super().__init__(name, children, location)
        self.policy, self.one = policy, policy == SUCCESS_ON_ONE
        self.synchronise = synchronise and not self.one
        last = self.children[-1] if self.children else None
        self.actor = last if last is not None and last.acts else None
        self.done = [False] * len(self.children)  # succeeded during this run (synchronise)

    def tick(self, ctx: list) -> int:
        """Tick the children, then apply the policy."""
        sync, one, actor, done = self.synchronise, self.one, self.actor, self.done
        if self.status != RUNNING:
            done[:] = [False] * len(done)
        failed = False
        succeeded = 0
        for i, (child, tick) in enumerate(self.pairs):
            if done[i]:
                succeeded += 1
                continue
            if child is actor and (failed or (one and succeeded)):
                break
            status = tick(ctx)
            if status == FAILURE:
                failed = True
            elif status == SUCCESS:
                succeeded += 1
                done[i] = sync
        if failed:
            status = FAILURE
        elif succeeded and (one or succeeded == len(done)):
            status = SUCCESS
        else:
            self.status = RUNNING
            return RUNNING
        for child in self.children:
            if child.status == RUNNING:
                child.halt()
        self.status = status
        return status

    def describe(self, actions: tuple[str, ...]) -> str:
        """Kind and policy."""
        sync = "" if self.one or self.synchronise else ", not synchronised"
        return f"parallel, {self.policy}{sync}"


# ------------------------------------------------------------------------------------ decorators


class Decorator(Node):
    """A node with exactly one child whose status it transforms."""

    __slots__ = ("child", "child_tick")

    def __init__(self, name: str | None, child: Node, location: Location | None = None):
        super().__init__(name, (child,), location)
        self.child, self.child_tick = child, child.tick


class Inverter(Decorator):
    """SUCCESS <-> FAILURE; RUNNING stays RUNNING."""

    __slots__ = ()
    kind = "inverter"

    def tick(self, ctx: list) -> int:
        """Tick the child and swap success and failure."""
        status = self.child_tick(ctx)
        if status == SUCCESS:
            status = FAILURE
        elif status == FAILURE:
            status = SUCCESS
        self.status = status
        return status


class _Force(Decorator):
    """Reports ``forced`` whenever the child finishes; RUNNING stays RUNNING."""

    __slots__ = ()
    forced: int

    def tick(self, ctx: list) -> int:
        """Tick the child; a finished child reports ``forced``."""
        status = self.child_tick(ctx)
        if status != RUNNING:
            status = self.forced
        self.status = status
        return status


class ForceSuccess(_Force):
    """SUCCESS whenever the child finishes; RUNNING stays RUNNING."""

    __slots__ = ()
    kind = "force_success"
    forced = SUCCESS


class ForceFailure(_Force):
    """FAILURE whenever the child finishes; RUNNING stays RUNNING."""

    __slots__ = ()
    kind = "force_failure"
    forced = FAILURE


class _Loop(Decorator):
    """Runs its child again when it finishes with ``again_on``, ``times`` times (None: forever).

    The child starts again in the same tick when its run began in an earlier tick; a run that
    began and finished within this tick (it did nothing) is not repeated before the next tick,
    and the loop reports RUNNING meanwhile, as py_trees' Repeat and Retry do after every run.
    """

    __slots__ = ("count", "times")
    again_on: ClassVar[int]

    def __init__(self, name: str | None, child: Node, times: int | None, location: Location | None = None):
        super().__init__(name, child, location)
        self.times = times
        self.count = 0

    def tick(self, ctx: list) -> int:
        """Tick the child; count and restart it as it finishes."""
        if self.status == RUNNING:
            restart = self.child.status == RUNNING
            status = self.child_tick(ctx)
            if status == RUNNING:  # the usual tick: nothing else changes
                return RUNNING
        else:
            self.count = 0
            restart = False
            status = self.child_tick(ctx)
        again_on = self.again_on
        while status == again_on:
            self.count += 1
            if self.count == self.times:
                break
            if not restart:
                status = RUNNING
                break
            restart = False
            status = self.child_tick(ctx)
        self.status = status
        return status

    def describe(self, actions: tuple[str, ...]) -> str:
        """Kind and count."""
        return f"{self.kind} {'forever' if self.times is None else f'x{self.times}'}"


class Repeat(_Loop):
    """py_trees' Repeat: run the child until it has succeeded ``times`` times; a failure fails."""

    __slots__ = ()
    kind = "repeat"
    again_on = SUCCESS


class Retry(_Loop):
    """py_trees' Retry: run the child until it succeeds, failing after ``times`` failures."""

    __slots__ = ()
    kind = "retry"
    again_on = FAILURE


class Timeout(Decorator):
    """The child gets ``steps`` ticks; at the next, if still running, it is interrupted and this fails."""

    __slots__ = ("elapsed", "steps")
    kind = "timeout"

    def __init__(self, name: str | None, child: Node, steps: int, location: Location | None = None):
        super().__init__(name, child, location)
        self.steps = steps
        self.elapsed = 0

    def tick(self, ctx: list) -> int:
        """Fail without ticking the child once its time is up."""
        n = self.elapsed if self.status == RUNNING else 0
        if n >= self.steps:
            self.child.halt()
            self.status = FAILURE
            return FAILURE
        self.elapsed = n + 1
        status = self.child_tick(ctx)
        self.status = status
        return status

    def describe(self, actions: tuple[str, ...]) -> str:
        """Kind and steps."""
        return f"timeout {self.steps}"


class Cooldown(Decorator):
    """After the child succeeds, fail for ``steps`` ticks without ticking it.

    A failed attempt does not start the cooldown (wrap the child in ``force_success`` for that).
    The cooldown outlives interruptions; it is cleared at the start of an episode.
    """

    __slots__ = ("ready_at", "state", "steps", "tick_slot")
    kind = "cooldown"

    def __init__(
        self,
        name: str | None,
        child: Node,
        steps: int,
        state: list,
        tick_slot: int,
        location: Location | None = None,
    ):
        super().__init__(name, child, location)
        self.steps, self.state, self.tick_slot = steps, state, tick_slot
        self.ready_at = 0

    def tick(self, ctx: list) -> int:
        """Fail while cooling down; otherwise tick the child."""
        now = self.state[self.tick_slot]
        if now < self.ready_at:
            self.status = FAILURE
            return FAILURE
        status = self.child_tick(ctx)
        if status == SUCCESS:
            self.ready_at = now + self.steps + 1
        self.status = status
        return status

    def reset(self) -> None:
        """Ready at once."""
        super().reset()
        self.ready_at = 0

    def describe(self, actions: tuple[str, ...]) -> str:
        """Kind and steps."""
        return f"cooldown {self.steps}"


# ----------------------------------------------------------------------------- the running path

# Nodes that, while their child on the running path keeps running, pass its RUNNING up and
# change nothing of their own in a tick: a memory composite resumes at that child, a loop or a
# status-mapping decorator forwards it, and a cooldown cannot be cooling down (it only starts
# after its child succeeds, and the child runs only once it is over).
_PASS_THROUGH = (
    MemorySequence,
    MemorySelector,
    Repeat,
    Retry,
    Inverter,
    ForceSuccess,
    ForceFailure,
    Cooldown,
)


def _failing_sequence_guard(seq: Composite, first: Condition) -> Callable[[list], int]:
    # A sequence before the running path in a reactive selector, started afresh each tick: when
    # its first child, a condition, fails, the sequence fails with exactly these writes.
    test = first.test
    memory = isinstance(seq, MemorySequence)

    def guard(ctx: list) -> int:
        if test(ctx):
            return SUCCESS
        first.status = FAILURE
        seq.status = FAILURE
        if memory:
            seq.index = 0
        else:
            seq.running = None
        return FAILURE

    return guard


def resume_paths(root: Node) -> None:
    """Give every action leaf the guards that let a tick resume it without descending from the root.

    When the leaf that acted at the last decision is still RUNNING, every node above it is in a
    steady state: a full tick from the root would only re-check, in order, the earlier children
    of the reactive composites on its path (each must fail in a selector, succeed in a
    sequence), tick the leaf, and pass its RUNNING back up unchanged. ``leaf.guards`` lists those
    checks, each a ``(tick, expected status)`` that makes the same writes the full tick would;
    ``BehaviorTree.act`` runs them and ``leaf.resume``, and falls back to the full tick (which
    repeats the same pure checks) at the first that differs. A leaf gets ``None`` (always the
    full tick) when its path holds a node whose steady tick is not one of these: a parallel, a
    timeout, or a reactive composite whose earlier child is not a condition (or, in a selector, a
    sequence starting with one).
    """
    parents: dict[int, Node] = {}
    for node in root.walk():
        for child in node.children:
            parents[id(child)] = node
    for leaf in root.walk():
        if not isinstance(leaf, Action):
            continue
        levels: list[list[tuple[Callable[[list], int], int]]] = []
        child: Node = leaf
        supported = True
        while supported and id(child) in parents:
            parent = parents[id(child)]
            earlier = parent.children[: parent.children.index(child)]
            if isinstance(parent, _PASS_THROUGH):
                pass
            elif isinstance(parent, Sequence) and all(isinstance(c, Condition) for c in earlier):
                levels.append([(c.tick, SUCCESS) for c in earlier])
            elif isinstance(parent, Selector):
                level = []
                for c in earlier:
                    if isinstance(c, Condition):
                        level.append((c.tick, FAILURE))
                    elif isinstance(c, Sequence | MemorySequence) and isinstance(c.children[0], Condition):
                        level.append((_failing_sequence_guard(c, c.children[0]), FAILURE))
                    else:
                        supported = False
                levels.append(level)
            else:
                supported = False
            child = parent
        leaf.guards = tuple(g for level in reversed(levels) for g in level) if supported else None
