# The paper's comparison sized for this 2-core CPU shared with other work: every method 5 times
# (training seeds 0-4), one run at a time on one core, tested on 20 episodes a run in both modes.
# Measured: seed 0 of all six methods took 576 CPU seconds (docs/results.md), so the whole
# comparison about 48 minutes of one idle core, within 3 hours at a quarter of a core.
#   opfor compare tools/experiments/cpu.yaml --out runs/compare-cpu      # rerun the same to continue
# Smaller than docs/results.md's single-seed runs (1M steps, 10 epochs, 300k decisions): a
# 200k-step recording, 3 epochs of cloning (gpt2: 2), 50k PPO decisions (gpt2: 20k).
kind: compare
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
runs: 5
settings:
  record: {steps: 200000, seed: 0}
  clone: {epochs: 3}
  refine:
    steps: 50000
    # Selection on validation seed 1000, sampled actions, as docs/results.md's ungated runs.
    eval: {every: 25000, episodes: 10, final_episodes: 5, deterministic: false}
test: {episodes: 20, seed: 0, modes: [argmax, sampled]}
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
      # docs/results.md's gated recipe: penalty 4 per broken rule, BC at half strength, argmax points.
      refine:
        eval: {deterministic: true}
        bc: {strength: 0.5}
        # constrain: false keeps it the penalty recipe the runs were made with (the constraint, issue
        # 14, came later and is on by default): cpu-constrained.yaml measures the constraint.
        retain: {rules: [reload-on-forward>=0.95], penalty: 4.0, constrain: false}
  - name: Transformer+BC
    kind: bc+ppo
    settings:
      policy: {kind: gpt2}
      clone: {epochs: 2}
      refine: {steps: 20000, eval: {every: 10000, episodes: 5}}
