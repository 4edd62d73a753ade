# The kill-box behavior of behaviors/killbox_fsm.yaml written as a behavior tree: the same
# decision at every step (tests/test_tree_equivalence.py rolls both out on the same seeds and
# compares the actions one by one). docs/behavior-trees-tutorial.md builds it step by step.
kind: behavior_tree
name: killbox
description: Reference kill-box behavior from the paper, as a behavior tree.
# A tree's root starts over when it finishes, and a fresh patrol always acts, so this tree
# never ends a decision without an action; a tree still has to say what it would do then.
default_action: noop

root:
  selector: root
  memory: false  # engage is checked first at every decision: it interrupts whatever patrol does
  children:
    - subtree: engage
    - subtree: patrol

subtrees:
  engage:
    sequence:
    memory: false  # the enemy must stay on the line of fire for every shot
    description: Fire down the line while an enemy is on it and there is a round to fire.
    children:
      - condition: enemy_ahead and not magazine_empty
      - action: fire
        duration: forever  # until the condition above fails

  patrol:
    sequence:
    memory: true  # each step runs to its end before the next starts
    description: Reload, advance until something happens, react to it (then the root starts over).
    children:
      - selector:
        memory: false
        children:
          # At the very first decision the state machine, which entered its initial state at
          # reset, checks advance's transitions before its on_enter reload; so does the tree.
          - condition: tick == 0 and (blocked_ahead or enemy_left or enemy_right)
          - action: reload
      - action: forward
        name: advance
        until: blocked_ahead or enemy_left or enemy_right
      - selector:
        memory: true  # the first reaction that applies runs to its end
        children:
          - sequence:
            memory: true
            description: Something is in the way; step back for a fixed time, then turn away.
            children:
              - condition: blocked_ahead
              - action: backward
                name: back_off
                duration: 3
              - action: turn_right
                name: turn_away
                until: elapsed >= 2 and ahead_distance >= 10
          # Turn towards an enemy while it is in sight (it stays in sight up to the line of fire).
          - sequence:
            memory: true
            children:
              - condition: enemy_left
              - action: turn_left
                until: not enemy_left
          - sequence:
            memory: true
            children:
              - condition: enemy_right
              - action: turn_right
                until: not enemy_right

# The same behavior keeps the same rules as the state machine's (docs/retention.md), and the
# tree's rollouts meet them exactly as the machine's do.
retention:
  reload-on-forward:
    description: Whenever it starts moving forward from any other action, it has just reloaded.
    when: becomes(action == forward)
    expect: prev(action) == reload
    threshold: 0.95

  fire-only-at-enemies:
    description: It fires only down a line of fire that an enemy is on.
    when: action == fire
    expect: enemy_ahead
    threshold: 0.95

  no-friendly-fire:
    description: No episode with a friendly soldier shot.
    per_episode: friendly_kills <= 0
    threshold: 0.95
