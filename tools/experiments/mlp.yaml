# The paper's MLP sweep (PPO from scratch; its Table 5's hyperparameters), at the paper's scale.
#   opfor sweep tools/experiments/mlp.yaml --out sweeps/mlp
#   opfor sweep report sweeps/mlp --out sweeps/mlp/report
# The paper gives this table's parameters but not their ranges: they are the Transformer's
# (Table 3) where it has them. Not swept: curiosity (opfor has none).
kind: sweep
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
method: {name: MLP, kind: ppo}
settings:
  policy: {kind: mlp}
  refine:
    eval: {every: 25000, episodes: 20, deterministic: false}
space:
  policy.layers: {low: 1, high: 4}                         # base layers
  policy.hidden: {low: 64, high: 512, log: true}           # hidden size
  policy.head_layers: {low: 1, high: 4}                    # pi and v layers
  refine.ppo.learning_rate: {low: 1.0e-6, high: 1.0e-3, log: true}
  refine.ppo.batch_size: {low: 128, high: 1024, log: true}
  refine.ppo.n_steps: {low: 128, high: 2048, log: true}    # rollout per arena (batches per update)
  refine.ppo.n_epochs: {low: 3, high: 10}                  # number of updates
  refine.steps: {low: 100000, high: 2000000, log: true}    # training steps
  arena.process_interval: {low: 1, high: 10}
  arena.episode_steps: {low: 1000, high: 5000, step: 1000}
validation: {episodes: 20, seed: 2000}
trials: 50
sampler: {seed: 0, startup_trials: 10}
