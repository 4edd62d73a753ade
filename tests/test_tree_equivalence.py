"""The tree equals the state machine it was written from, and the tree's fast path changes nothing.

1. ``behaviors/killbox_bt.yaml`` and ``behaviors/killbox_fsm.yaml`` are rolled out separately on
   the same seeds for full 1000-step episodes: the same action at every step.
2. ``BehaviorTree.act`` resumes the running leaf without descending from the root when nothing
   above it can change; with that off (every tick from the root) every action, label, node
   status and blackboard value must be the same, tick after tick, on trees that use every node
   kind and on percept streams that make them switch branches often.
"""

from __future__ import annotations

import random
from collections import defaultdict
from pathlib import Path

import pytest

from opfor.arena import PERCEPTS, VOCABULARY, ArenaConfig
from opfor.behavior import load_behavior
from opfor.evaluate import BehaviorAgent, rollout

ROOT = Path(__file__).resolve().parents[1]
FSM = ROOT / "behaviors" / "killbox_fsm.yaml"
BT = ROOT / "behaviors" / "killbox_bt.yaml"


def trace(path, seed, episodes):
    """Actions and labels of every step of a rollout, and the per-episode results."""
    behavior = load_behavior(path, VOCABULARY)
    steps = []
    results = rollout(
        BehaviorAgent(behavior),
        ArenaConfig(),
        episodes,
        seed,
        on_step=lambda env, obs, action, reward: steps.append((action, behavior.label)),
    )
    return steps, results


# Seed 7's episodes start both ways: with a turn at once (an enemy in view, as in most episodes)
# and, in its sixth episode, with the reload.
@pytest.mark.parametrize(("seed", "episodes", "both_starts"), [(7, 6, True), (0, 4, False)])
def test_tree_and_state_machine_take_the_same_action_at_every_step(seed, episodes, both_starts):
    fsm_steps, fsm_results = trace(FSM, seed, episodes)
    bt_steps, bt_results = trace(BT, seed, episodes)
    assert [r.steps for r in fsm_results] == [1000] * episodes  # full episodes
    assert len(bt_steps) == len(fsm_steps)
    for i, ((a, state), (b, label)) in enumerate(zip(fsm_steps, bt_steps, strict=True)):
        assert a == b, f"step {i}: state machine {a} in {state}, tree {b} at {label}"
    assert fsm_results == bt_results
    # each tree label stands for one state (the reload leaf for advance's on_enter) ...
    states_of = defaultdict(set)
    for (_, state), (_, label) in zip(fsm_steps, bt_steps, strict=True):
        states_of[label].add(state)
    assert {label: states.pop() for label, states in states_of.items() if len(states) == 1} == {
        "root/engage/fire": "engage",
        "root/patrol/reload": "advance",
        "root/patrol/advance": "advance",
        "root/patrol/back_off": "back_off",
        "root/patrol/turn_away": "turn_away",
        "root/patrol/turn_left": "turn_left",
        "root/patrol/turn_right": "turn_right",
    }
    # ... and the episodes went through every one of them (the dict above is complete), and
    # through both cases of the first decision, where the machine's initial on_enter is skipped
    # when a transition fires at once
    if both_starts:
        assert {bt_steps[k * 1000][1] == "root/patrol/reload" for k in range(episodes)} == {True, False}


MIX = """
kind: behavior_tree
name: mix
default_action: noop
blackboard: {shots: 0}
root:
  selector: root
  memory: false
  children:
    - sequence: flee
      memory: true
      children:
        - condition: friendly_ahead and enemy_left
        - action: backward
          duration: 3
    - sequence: guarded
      memory: false
      children:
        - condition: not wall_ahead
        - condition: ammo > 2 or shots_fired
        - selector: pick
          memory: true
          children:
            - sequence:
              memory: true
              children:
                - condition: enemy_ahead
                - action: fire
                  until: not enemy_ahead
                  set: {shots: shots + 1}
            - cooldown: cool
              steps: 4
              child:
                repeat: twice
                times: 2
                child:
                  action: turn_left
                  duration: 2
            - inverter:
              child:
                force_failure:
                child:
                  action: forward
                  until: blocked_ahead or elapsed >= 6
    - parallel: watch
      policy: success_on_one
      children:
        - retry: wait  # RUNNING (idle) until the condition holds
          child:
            condition: shots >= 3 and friendly_right
        - timeout: limit
          steps: 5
          child:
            retry: again
            times: 2
            child:
              sequence:
              memory: false
              children:
                - condition: not magazine_full
                - action: reload
                  duration: 2
    - parallel: all
      policy: success_on_all
      synchronise: false
      children:
        - force_success:
          child:
            set: {shots: 0}
        - action: turn_right
          duration: forever
"""


def percept_stream(seed, n):
    """Percepts that persist a few ticks and then flip, so that branches start, run and switch."""
    rng = random.Random(seed)
    values = [0.0] * len(PERCEPTS)
    out = []
    for _ in range(n):
        for i, p in enumerate(PERCEPTS):
            if rng.random() < 0.15:
                values[i] = float(rng.random() < 0.4) if p.kind == "bool" else float(rng.randint(0, 10))
        out.append(list(values))
    return out


def snapshot(bt):
    return [node.status for node in bt.nodes()], bt.label, bt.blackboard()


@pytest.mark.parametrize("which", ["mix", "killbox"])
def test_fast_path_changes_nothing(tmp_path, which):
    if which == "mix":
        path = tmp_path / "mix.yaml"
        path.write_text(MIX)
    else:
        path = BT
    fast, full = load_behavior(path, VOCABULARY), load_behavior(path, VOCABULARY)
    full.set_fast_path(False)
    guarded = [leaf.path for leaf in fast.leaves if leaf.guards is not None]
    if which == "mix":  # the leaves under the parallels and the timeout always take the full tick
        assert guarded == [
            "root/flee/backward",
            "root/guarded/pick/fire",
            "root/guarded/pick/cool/twice/turn_left",
            "root/guarded/pick/forward",
        ]
    else:
        assert len(guarded) == len(fast.leaves)
    labels = set()
    resumed = 0
    for seed in range(4):
        fast.reset()
        full.reset()
        for t, p in enumerate(percept_stream(seed, 1500)):
            before = fast._out[0]
            assert fast.act(p) == full.act(p), (seed, t)
            assert snapshot(fast) == snapshot(full), (seed, t)
            resumed += before is not None and before.guards is not None and fast._out[0] is before
            labels.add(fast.label)
    assert resumed > 1000  # the fast path was taken, often
    assert labels >= set(fast.labels[:-1])  # and every branch ran
