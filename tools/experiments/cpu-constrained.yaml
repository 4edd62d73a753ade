# The retention constraint (issue 14: constrained PPO, a PID-Lagrangian multiplier per rule) at the
# scale of cpu.yaml, beside the same clone refined without a mechanism, 5 seeds. A file of its own
# because cpu.yaml's finished runs were made before the constraint existed (their settings keys
# predate it); the record, clone, refine and test settings are cpu.yaml's.
#   opfor compare tools/experiments/cpu-constrained.yaml --out runs/compare-cpu-constrained
kind: compare
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
runs: 5
settings:
  record: {steps: 200000, seed: 0}
  clone: {epochs: 3}
  refine:
    steps: 50000
    eval: {every: 25000, episodes: 10, final_episodes: 5, deterministic: false}
test: {episodes: 20, seed: 0, modes: [argmax, sampled]}
# frame_features: 0 is the raw window of the paper's MLP+BC+FS (eq. 9), the one docs/results.md's runs
# were made with; `opfor clone --policy mlp-fs` codes each frame first by default (docs/cloning.md).
methods:
  - {name: FSM, kind: behavior}
  - {name: MLP+BC+FS, kind: bc+ppo, settings: {policy: {kind: mlp-fs, frame_features: 0}}}
  - name: MLP+BC+FS constrained
    kind: bc+ppo
    settings:
      policy: {kind: mlp-fs, frame_features: 0}
      # The tutorial's recipe: reload-on-forward a constraint of PPO, BC at half strength.
      refine:
        bc: {strength: 0.5}
        retain: {rules: [reload-on-forward>=0.95]}
