# The kill-box state machine of "A Comparison of Behavior Cloning Methods in Developing
# Interactive Opposing-Force Agents": fire when an enemy is ahead, turn towards an enemy seen to
# the left or right, move forward until blocked, then back off and turn away. Entering the
# forward state always reloads first -- the authored habit the retention report checks for.
kind: state_machine
name: killbox
description: Reference kill-box behavior from the paper.
initial: advance

from_any:
  # An enemy on the line of fire interrupts everything, as long as there is a round to fire.
  - to: engage
    when: enemy_ahead and not magazine_empty

states:
  advance:
    description: Move forward; reload on the way in, so the magazine is full before contact.
    action: forward
    on_enter: reload
    transitions:
      - to: back_off
        when: blocked_ahead
      - to: turn_left
        when: enemy_left
      - to: turn_right
        when: enemy_right

  engage:
    description: Fire down the line while an enemy is on it; an empty magazine goes back to advance, which reloads.
    action: fire
    transitions:
      - to: advance
        when: magazine_empty or not enemy_ahead

  turn_left:
    # The rays are 3 degrees apart, no wider than a soldier at sensor range, so an enemy being
    # turned towards stays in sight until it reaches the line of fire (engage takes over).
    description: Turn towards an enemy seen on the left while it is in sight.
    action: turn_left
    transitions:
      - to: advance
        when: not enemy_left

  turn_right:
    description: Turn towards an enemy seen on the right while it is in sight.
    action: turn_right
    transitions:
      - to: advance
        when: not enemy_right

  back_off:
    # Timed: three steps back look like the approach that came before them, so only an agent
    # that remembers the obstacle knows it is backing off (the paper's example of history).
    description: Something is in the way; step back for a fixed time.
    action: backward
    transitions:
      - to: turn_away
        when: time_in_state >= 3

  turn_away:
    description: Turn away from the obstacle until the line ahead is clear for 10 m, then advance again.
    action: turn_right
    transitions:
      - to: advance
        when: time_in_state >= 2 and ahead_distance >= 10

# What a cloned or refined policy must keep of this behavior: `opfor retention` checks these
# (docs/retention.md). The machine's own rollouts meet every one of them at 100%.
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
