# The paper's comparison at its scale: every method 50 times (Table 2, Table 4, Figure 3), with
# the single-seed recipe of docs/results.md: a 1M-step recording, 10 epochs of cloning, 300k
# PPO decisions (gpt2: 100k), evaluation points every 25k on the validation seeds.
#   opfor compare tools/experiments/paper.yaml --out runs/compare-paper
# To compare the tuned methods instead, run the sweeps (tools/experiments/{mlp,mlp-bc,mlp-fs,gpt2}.yaml),
# their reports, and give each method its best settings: settings_file: sweeps/gpt2/report/best.yaml
kind: compare
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
runs: 50
settings:
  record: {steps: 1000000, seed: 0, workers: 2}
  clone: {epochs: 10}
  refine:
    steps: 300000
    eval: {every: 25000, episodes: 20, deterministic: false}
test: {episodes: 50, seed: 0, modes: [argmax, sampled]}
# frame_features: 0 is the raw window of the paper's MLP+BC+FS (eq. 9), the one docs/results.md's runs
# were made with; `opfor clone --policy mlp-fs` codes each frame first by default (docs/cloning.md).
methods:
  - {name: FSM, kind: behavior}
  - name: MLP
    kind: ppo
    settings:
      policy: {kind: mlp}
      # SB3's stock PPO settings, as docs/results.md's from-scratch row.
      refine: {ppo: {learning_rate: 3.0e-4, n_steps: 2048, batch_size: 64, n_epochs: 10, clip_range: 0.2, target_kl: 0.0}}
  - {name: MLP+BC, kind: bc+ppo, settings: {policy: {kind: mlp}}}
  - {name: MLP+BC+FS, kind: bc+ppo, settings: {policy: {kind: mlp-fs, frame_features: 0}}}
  - name: MLP+BC+FS gated
    kind: bc+ppo
    settings:
      policy: {kind: mlp-fs, frame_features: 0}
      refine:
        eval: {deterministic: true}
        bc: {strength: 0.5}
        retain: {rules: [reload-on-forward>=0.95], penalty: 4.0}
  - name: Transformer+BC
    kind: bc+ppo
    settings:
      policy: {kind: gpt2}
      refine: {steps: 100000}
