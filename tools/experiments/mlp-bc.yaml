# The paper's MLP+BC sweep (its Table 6): clone the state machine into an MLP, refine with PPO.
#   opfor sweep tools/experiments/mlp-bc.yaml --out sweeps/mlp-bc
kind: sweep
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
method: {name: MLP+BC, kind: bc+ppo}
settings:
  record: {steps: 1000000, workers: 2}
  policy: {kind: mlp}
  clone: {epochs: 10}
  refine:
    eval: {every: 25000, episodes: 20, deterministic: false}
space:
  policy.layers: {low: 1, high: 4}                         # base layers
  policy.hidden: {low: 64, high: 512, log: true}           # hidden size
  policy.head_layers: {low: 1, high: 4}                    # pi and v layers
  clone.batch_size: {low: 128, high: 1024, log: true}
  clone.lr: {low: 1.0e-6, high: 1.0e-3, log: true}
  refine.ppo.learning_rate: {low: 1.0e-6, high: 1.0e-3, log: true}
  refine.ppo.batch_size: {low: 128, high: 1024, log: true}
  refine.ppo.n_steps: {low: 128, high: 2048, log: true}
  refine.ppo.n_epochs: {low: 3, high: 10}
  refine.steps: {low: 100000, high: 2000000, log: true}
  arena.process_interval: {low: 1, high: 10}
  arena.episode_steps: {low: 1000, high: 5000, step: 1000}
validation: {episodes: 20, seed: 2000}
trials: 50
sampler: {seed: 0, startup_trials: 10}
