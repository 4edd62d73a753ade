# The reference kill-box arena (the paper's Figure 2). Every field is documented in
# docs/reference.md; these values are also the defaults of opfor.arena.ArenaConfig.
kind: arena
name: killbox
size: 100.0              # m, side of the square; four walls close it
soldiers:
  count: 100             # half enemy, half friendly
  enemy_fraction: 0.5
  radius: 0.75           # m
  min_spacing: 3.0       # m between soldiers
  spawn_clearance: 8.0   # m kept clear around the agent's spawn at the centre
  wall_margin: 2.0       # m kept clear along the walls
agent:
  radius: 0.5            # m
  forward_speed: 3.0     # m/s
  backward_speed: 1.5    # m/s
  turn_rate: 30.0        # degrees/s
weapon:
  magazine: 10           # rounds
  range: 150.0           # m
sensor:
  rays: 41               # 3 degrees apart: no wider than a soldier seen at sensor range
  fov: 120.0             # degrees
  range: 30.0            # m
  block_distance: 3.0    # m
  block_angle: 6.0       # degrees either side of the heading that blocked_ahead looks at
rewards:                 # the paper's Table 1
  enemy_kill: 1.0
  friendly_kill: -4.0
  miss: -2.0
  reload_with_shots: 1.0
  reload_without_shots: -2.0
  wall_hit: -10.0
dt: 0.05                 # s per physics substep
process_interval: 2      # substeps per decision
episode_steps: 1000      # decisions per episode
