# The paper's comparison sized for a 2-core CPU shared with other work: every method 5 times
# (training seeds 0-4), one run at a time on one core, in at most 3 hours (measured figures in
# docs/experiments.md and docs/results.md).
#   opfor compare tools/experiments/cpu.yaml --out runs/compare-cpu      # rerun to continue
kind: compare
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
runs: 5
settings:
  record: {steps: 200000, seed: 0}
  clone: {epochs: 4}
  refine:
    steps: 60000
    eval: {every: 20000, episodes: 10, final_episodes: 5, deterministic: false}
test: {episodes: 30, seed: 0, modes: [argmax, sampled]}
methods:
  - {name: FSM, kind: behavior}
  - name: MLP
    kind: ppo
    settings:
      policy: {kind: mlp}
      refine: {ppo: {learning_rate: 3.0e-4, n_steps: 2048, batch_size: 64, n_epochs: 10, clip_range: 0.2, target_kl: 0.0}}
  - {name: MLP+BC, kind: bc+ppo, settings: {policy: {kind: mlp}}}
  - {name: MLP+BC+FS, kind: bc+ppo, settings: {policy: {kind: mlp-fs}}}
  - name: MLP+BC+FS gated
    kind: bc+ppo
    settings:
      policy: {kind: mlp-fs}
      refine:
        eval: {deterministic: true}
        bc: {strength: 0.5}
        retain: {rules: [reload-on-forward>=0.95], penalty: 4.0}
  - name: Transformer+BC
    kind: bc+ppo
    settings:
      policy: {kind: gpt2}
      refine: {steps: 30000}
