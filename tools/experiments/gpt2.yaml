# The paper's Transformer+BC sweep (its Table 3's ranges), as an opfor sweep at the paper's scale.
#   opfor sweep tools/experiments/gpt2.yaml --out sweeps/gpt2          (add --trials N, --workers N)
#   opfor sweep report sweeps/gpt2 --out sweeps/gpt2/report
# A trial records a 1M-step dataset for each new arena (episode length, process interval), clones
# a GPT-2 for 10 epochs and refines it with PPO: hours per trial on a 2-core CPU. Not swept:
# the paper's "curiosity" (opfor has no curiosity bonus). "Batches per update" (4-100) is the
# rollout (8 arenas x n_steps) over the batch size; here the rollout length is swept beside it.
kind: sweep
behavior: behaviors/killbox_fsm.yaml
arena: arenas/killbox.yaml
method: {name: Transformer+BC, kind: bc+ppo}
settings:
  record: {steps: 1000000, workers: 2}
  policy: {kind: gpt2}
  clone: {epochs: 10}
  refine:
    eval: {every: 25000, episodes: 20, deterministic: false}
space:
  policy.frames: {low: 1, high: 20}                        # context length 1-20
  policy.heads: {choices: [2, 4, 8]}                       # attention heads 2-8 (they must divide embed 128)
  policy.transformer_layers: {low: 4, high: 8}             # transformer layers 4-8
  policy.head_layers: {low: 1, high: 4}                    # pi and v layers 1-4
  clone.batch_size: {low: 128, high: 1024, log: true}      # BC batch size 128-1024
  clone.lr: {low: 1.0e-6, high: 1.0e-3, log: true}         # BC learning rate 1e-6 - 1e-3
  refine.ppo.batch_size: {low: 128, high: 1024, log: true} # PPO batch size 128-1024
  refine.ppo.learning_rate: {low: 1.0e-6, high: 1.0e-3, log: true}
  refine.ppo.n_steps: {low: 128, high: 2048, log: true}    # rollout per arena (batches per update)
  refine.ppo.n_epochs: {low: 3, high: 10}                  # number of updates 3-10
  refine.steps: {low: 100000, high: 2000000, log: true}    # training steps 0.1M-2M
  arena.episode_steps: {low: 1000, high: 5000, step: 1000} # episode length 1k-5k
  arena.process_interval: {low: 1, high: 10}               # process interval 1-10
validation: {episodes: 20, seed: 2000}
trials: 50
sampler: {seed: 0, startup_trials: 10}
