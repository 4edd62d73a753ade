"""Behavior-tree nodes, one kind at a time, ticked by hand with scripted children.

As py_trees tests its composites: each child returns a scripted status per tick, and after every
tick the test asserts the status of every node (S success, F failure, R running, - invalid) and,
where it matters, how often each child was ticked and interrupted.
"""

from __future__ import annotations

import pytest

from opfor.behavior.tree import nodes as n

CODE = {"S": n.SUCCESS, "F": n.FAILURE, "R": n.RUNNING}
LETTER = {n.INVALID: "-", n.SUCCESS: "S", n.FAILURE: "F", n.RUNNING: "R"}


class Scripted(n.Node):
    """A child that returns the next letter of its script at each tick (the last one forever)."""

    kind = "scripted"

    def __init__(self, script: str, acts: bool = False):
        super().__init__(None)
        self.script, self.ticks, self.halts, self._acts = script, 0, 0, acts

    def tick(self, ctx):
        status = CODE[self.script[min(self.ticks, len(self.script) - 1)]]
        self.ticks += 1
        self.status = status
        return status

    def halt(self):
        self.halts += 1
        super().halt()

    @property
    def acts(self):
        return self._acts


def run(node, *children, ticks, state=None):
    """Tick ``node`` ``ticks`` times; the status letters of node and children after each tick."""
    rows = []
    for t in range(ticks):
        if state is not None:
            state[0] = t
        node.tick([])
        rows.append("".join(LETTER[x.status] for x in (node, *children)))
    return rows


# ------------------------------------------------------------------------------------ sequences


def test_sequence_reactive_rechecks_from_the_first_child():
    a, b = Scripted("S"), Scripted("RRS")
    seq = n.Sequence("s", [a, b])
    assert run(seq, a, b, ticks=3) == ["RSR", "RSR", "SSS"]
    assert (a.ticks, b.ticks) == (3, 3)


def test_sequence_reactive_interrupts_the_running_child_when_an_earlier_one_fails():
    guard, body = Scripted("SSF"), Scripted("R")
    seq = n.Sequence("s", [guard, body])
    assert run(seq, guard, body, ticks=3) == ["RSR", "RSR", "FF-"]
    assert body.halts == 1 and body.ticks == 2


def test_sequence_fails_at_the_first_failure_and_does_not_tick_the_rest():
    a, b, c = Scripted("S"), Scripted("F"), Scripted("S")
    seq = n.Sequence("s", [a, b, c])
    assert run(seq, a, b, c, ticks=1) == ["FSF-"]
    assert c.ticks == 0


def test_sequence_with_memory_resumes_at_the_running_child():
    first, second = Scripted("SF"), Scripted("RRS")
    seq = n.MemorySequence("s", [first, second])
    assert run(seq, first, second, ticks=3) == ["RSR", "RSR", "SSS"]
    assert first.ticks == 1  # never re-checked while the second runs
    # a fresh run starts from the first child again
    assert run(seq, first, second, ticks=1) == ["FFS"]


# ------------------------------------------------------------------------------------ selectors


def test_selector_reactive_lets_a_higher_priority_child_interrupt():
    urgent, patrol = Scripted("FFS"), Scripted("R")
    sel = n.Selector("s", [urgent, patrol])
    assert run(sel, urgent, patrol, ticks=3) == ["RFR", "RFR", "SS-"]
    assert patrol.halts == 1


def test_selector_reactive_switching_from_one_running_child_to_another():
    urgent, patrol = Scripted("FR"), Scripted("R")
    sel = n.Selector("s", [urgent, patrol])
    assert run(sel, urgent, patrol, ticks=2) == ["RFR", "RR-"]
    assert patrol.halts == 1 and patrol.ticks == 1


def test_selector_fails_when_every_child_fails():
    a, b = Scripted("F"), Scripted("F")
    sel = n.Selector("s", [a, b])
    assert run(sel, a, b, ticks=1) == ["FFF"]


def test_selector_with_memory_does_not_recheck_earlier_children():
    first, second, third = Scripted("FS"), Scripted("RRF"), Scripted("S")
    sel = n.MemorySelector("s", [first, second, third])
    assert run(sel, first, second, third, ticks=3) == ["RFR-", "RFR-", "SFFS"]
    assert first.ticks == 1


# ------------------------------------------------------------------------------------ parallels


def test_parallel_success_on_all_synchronised_skips_children_that_succeeded():
    monitor, actor = Scripted("SF"), Scripted("RRS", acts=True)
    par = n.Parallel("p", [monitor, actor], n.SUCCESS_ON_ALL)
    assert run(par, monitor, actor, ticks=3) == ["RSR", "RSR", "SSS"]
    assert monitor.ticks == 1


def test_parallel_success_on_all_unsynchronised_ticks_every_child_every_tick():
    monitor, actor = Scripted("SSF"), Scripted("R", acts=True)
    par = n.Parallel("p", [monitor, actor], n.SUCCESS_ON_ALL, synchronise=False)
    assert run(par, monitor, actor, ticks=3) == ["RSR", "RSR", "FF-"]
    # the failing monitor decided the outcome, so the acting branch was not ticked but interrupted
    assert actor.ticks == 2 and actor.halts == 1


def test_parallel_success_on_one_succeeds_with_the_first_success():
    until, actor = Scripted("RRS"), Scripted("R", acts=True)
    par = n.Parallel("p", [until, actor], n.SUCCESS_ON_ONE)
    assert run(par, until, actor, ticks=3) == ["RRR", "RRR", "SS-"]
    assert actor.ticks == 2


def test_parallel_failure_wins_over_success():
    a, b = Scripted("S"), Scripted("F")
    par = n.Parallel("p", [a, b], n.SUCCESS_ON_ONE)
    assert run(par, a, b, ticks=1) == ["FSF"]


def test_parallel_restarts_its_children_on_a_new_run():
    a, b = Scripted("S"), Scripted("S")
    par = n.Parallel("p", [a, b], n.SUCCESS_ON_ALL)
    assert run(par, a, b, ticks=2) == ["SSS", "SSS"]
    assert (a.ticks, b.ticks) == (2, 2)


# ----------------------------------------------------------------------------------- decorators


@pytest.mark.parametrize(
    ("cls", "script", "expected"),
    [
        (n.Inverter, "SFR", ["FS", "SF", "RR"]),
        (n.ForceSuccess, "SFR", ["SS", "SF", "RR"]),
        (n.ForceFailure, "SFR", ["FS", "FF", "RR"]),
    ],
)
def test_status_decorators(cls, script, expected):
    child = Scripted(script)
    assert run(cls("d", child), child, ticks=3) == expected


def test_repeat_restarts_a_finished_run_in_the_same_tick():
    child = Scripted("RSRSRS")
    rep = n.Repeat("r", child, 3)
    # tick 2: the child's first run ends (S) and its second begins at once (R)
    assert run(rep, child, ticks=4) == ["RR", "RR", "RR", "SS"]
    assert child.ticks == 6


def test_repeat_of_a_child_that_finishes_at_once_waits_a_tick_per_run():
    child = Scripted("S")
    rep = n.Repeat("r", child, 3)
    assert run(rep, child, ticks=3) == ["RS", "RS", "SS"]
    assert child.ticks == 3  # a run that did nothing is not repeated within the tick


def test_repeat_forever_and_failure():
    child = Scripted("RSRSF")
    rep = n.Repeat("r", child, None)
    assert run(rep, child, ticks=3) == ["RR", "RR", "FF"]


def test_retry_runs_again_after_failures_until_a_success():
    child = Scripted("RFRFS")
    retry = n.Retry("r", child, 3)
    assert run(retry, child, ticks=3) == ["RR", "RR", "SS"]


def test_retry_gives_up_after_its_count():
    child = Scripted("RF")
    retry = n.Retry("r", child, 2)
    assert run(retry, child, ticks=2) == ["RR", "FF"]
    assert child.ticks == 3


def test_timeout_fails_and_interrupts_a_child_still_running_after_its_steps():
    child = Scripted("R")
    timeout = n.Timeout("t", child, 2)
    assert run(timeout, child, ticks=4) == ["RR", "RR", "F-", "RR"]
    assert child.ticks == 3 and child.halts == 1


def test_timeout_passes_a_finish_within_its_steps():
    child = Scripted("RS")
    assert run(n.Timeout("t", child, 2), child, ticks=2) == ["RR", "SS"]


def test_cooldown_blocks_its_child_after_a_success():
    state = [0, 0]
    child = Scripted("S")
    cool = n.Cooldown("c", child, 2, state, 0)
    assert run(cool, child, ticks=5, state=state) == ["SS", "FS", "FS", "SS", "FS"]
    assert child.ticks == 2


def test_cooldown_ignores_failures_and_is_cleared_by_reset():
    state = [0, 0]
    child = Scripted("FS")
    cool = n.Cooldown("c", child, 5, state, 0)
    assert run(cool, child, ticks=3, state=state) == ["FF", "SS", "FS"]
    cool.reset()
    state[0] = 3
    assert cool.tick([]) == n.SUCCESS


# --------------------------------------------------------------------------------------- leaves


def leaf(cls=n.TimedAction, **kw):
    out, state = [None], [0, 0, 0]
    action = cls("a", 4, path="a", label_index=0, out=out, state=state, elapsed_slot=1, **kw)
    return action, out, state


def test_action_acts_for_its_duration_then_succeeds_without_acting():
    action, out, _ = leaf(duration=2)
    seen = []
    for _ in range(3):
        out[0] = None
        seen.append((LETTER[action.tick([])], out[0] is action))
    assert seen == [("R", True), ("R", True), ("S", False)]
    assert action.tick([]) == n.RUNNING  # a finished action starts again


def test_action_until_is_checked_before_acting_and_reads_elapsed():
    action, _out, state = leaf(n.UntilAction, duration=None, until=lambda ctx: ctx[0] or state[1] >= 3)
    assert [action.tick([0]) for _ in range(4)] == [n.RUNNING] * 3 + [n.SUCCESS]
    assert action.tick([1]) == n.SUCCESS  # holds at once: succeeds without acting


def test_action_with_duration_and_until_stops_at_whichever_comes_first():
    action, _, _ = leaf(n.Action, duration=2, until=lambda ctx: ctx[0])
    assert [action.tick([0]) for _ in range(3)] == [n.RUNNING, n.RUNNING, n.SUCCESS]
    assert [action.tick(c) for c in ([0], [1])] == [n.RUNNING, n.SUCCESS]


def test_action_set_runs_on_every_tick_it_acts():
    action, _, state = leaf(n.Action, duration=2, assigns=[(2, lambda ctx: state[2] + 10)])
    statuses = [action.tick([]) for _ in range(3)]
    assert statuses == [n.RUNNING, n.RUNNING, n.SUCCESS] and state[2] == 20


@pytest.mark.parametrize(
    ("cls", "kw"),
    [
        (n.TimedAction, {"duration": 3}),
        (n.UntilAction, {"duration": None, "until": lambda ctx: ctx[0]}),
        (n.Action, {"duration": 3, "until": lambda ctx: ctx[0]}),
    ],
)
def test_resume_is_the_running_tick(cls, kw):
    """``resume`` (the fast path's) acts exactly when ``tick`` on a running action would."""
    a, _, _ = leaf(cls, **kw)
    b, _, _ = leaf(cls, **kw)
    a.tick([0])
    b.tick([0])
    for ctx in ([0], [0], [1]):
        acted = b.resume(ctx)
        assert acted == (a.tick(ctx) == n.RUNNING)
        if not acted:
            assert b.status == n.RUNNING and b.elapsed == a.elapsed  # resume changed nothing
            break
        assert a.elapsed == b.elapsed
    else:
        pytest.fail("the action never finished")


def test_condition_and_set_nodes():
    state = [0, 0, 5]
    cond = n.Condition("c", lambda ctx: ctx[0], "x")
    assert (cond.tick([1]), cond.tick([0])) == (n.SUCCESS, n.FAILURE)
    setter = n.SetValues(
        "s", [(2, lambda ctx: state[2] * 2), (2, lambda ctx: state[2] + 1)], ["a", "b"], state
    )
    assert setter.tick([]) == n.SUCCESS and state[2] == 11  # in order: the second reads the first


def test_halt_invalidates_the_running_path_only():
    done, running = Scripted("S"), Scripted("R")
    seq = n.MemorySequence("s", [done, running])
    seq.tick([])
    seq.halt()
    assert [LETTER[x.status] for x in (seq, done, running)] == ["-", "S", "-"]
