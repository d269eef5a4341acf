# Quick demo (the README's default run): 1 agent, minefield navigation, 500 trials, a few
# seconds on 2 CPU cores (plus a one-off ~30 s numba compile on a fresh clone). It uses the
# tuned setting of docs/results.md (the paper's parameters, read literally, barely learn: see
# there), so success per 100-trial block rises visibly, to ~90% in the last block.
# Every key: docs/training.md; change any with --set.
algo: falcon
run:
  name: quick
  seed: 0
  trials: 500
  device: cpu
  threads: 1
env:
  n_agents: 1
  task: navigation
  reward_mode: delayed
falcon:
  alpha: [1.0, 1.0, 1.0]
  rho: [0.9, 0.2, 0.8]
  reward_learning: overwrite
  predict_vigilance: action
  failure_target: reward
  discount: 0.99
epsilon: {}       # the paper's decayed epsilon-greedy: 0.6, -0.002 per trial
logger:
  block_trials: 100
  image_every_trials: 100
checkpoint:
  every_trials: 100
