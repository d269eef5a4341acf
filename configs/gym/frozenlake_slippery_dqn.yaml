# TorchRL DQN on slippery FrozenLake-v1 (is_slippery: true: the agent moves in the intended
# direction with probability 1/3 only). The best policy's success rate is ~0.74-0.82, so the
# threshold is a greedy mean return of 0.70 over 100 held-out episodes. Same env, budget
# and eval as frozenlake_slippery_falcon.yaml. Measured (seed 0):
# eps annealed over 5k frames, tau 0.02, learning from 500 steps: 0.76 at 8k, 0.49 at 10k;
# re-run with a 20k budget: 0.68 at 5k, 0.49 at 10k (the greedy policy swings: 3 seeds at
# 10k ended 0.49-0.76).
algo: dqn
run: {name: frozenlake_slippery_dqn, seed: 0, env_steps: 20000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: true}
  success_return: 1.0
eval: {every: 2500, unit: env_steps, episodes: 100, seed: 12345}
dqn:
  hidden: [64]
  lr: 0.001
  batch_size: 64
  buffer_size: 10000
  learning_starts: 500
  updates_per_step: 0.5
  gamma: 0.99
  loss: l2
  double_dqn: true
  target_update: soft
  tau: 0.02
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 5000
  eps_unit: frames
logger: {block_trials: 200, image_every_trials: 0}
checkpoint: {every_trials: 2000}
