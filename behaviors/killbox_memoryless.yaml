# The kill-box machine's choices that one observation can make, as a reactive tree: each decision
# is the first row whose condition holds, with no memory of the decisions before it. It never
# backs off (three steps back look like the approach before them, so no policy of one observation
# can time them) and turns right while blocked instead; it starts forward after a turn without
# the reload (a reload there changes nothing it sees). docs/results.md (DAgger, `mlp`) measures
# how close such a policy, and an `mlp` cloned from it, comes to the machine in closed loop.
kind: behavior_tree
name: killbox_memoryless
description: The kill-box machine's choices where one observation can make them.
default_action: forward
root:
  selector: root
  memory: false
  children:
    - sequence:
      memory: false
      children:
        - condition: enemy_ahead and not magazine_empty
        - action: fire
    - sequence:
      memory: false
      children:
        - condition: shots_fired
        - action: reload
    - sequence:
      memory: false
      children:
        - condition: enemy_left
        - action: turn_left
    - sequence:
      memory: false
      children:
        - condition: enemy_right
        - action: turn_right
    - sequence:
      memory: false
      children:
        - condition: blocked_ahead
        - action: turn_right
          name: turn_away
    - action: forward
