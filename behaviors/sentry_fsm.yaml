# A sentry that never moves: it sweeps the arena by turning, fires at enemies on its line of
# fire and reloads only when the magazine is empty. The tutorial (docs/tutorial.md) builds it.
kind: state_machine
name: sentry
initial: sweep
states:
  sweep:
    action: turn_left
    transitions:
      - to: fire
        when: enemy_ahead and not magazine_empty
      - to: reload
        when: magazine_empty
  fire:
    action: fire
    transitions:
      - to: sweep
        when: not enemy_ahead or magazine_empty
  reload:
    action: reload
    transitions:
      - to: sweep
        when: time_in_state >= 1
