# TorchRL DQN on slippery FrozenLake-v1 (is_slippery: true: the agent moves in the intended
# direction with probability 1/3 only). The best policy's success rate is ~0.74-0.82, so the
# threshold is a greedy mean return of 0.70 over 200 held-out episodes. Same env, budget
# and eval as frozenlake_slippery_falcon.yaml.
algo: dqn
run: {name: frozenlake_slippery_dqn, seed: 0, env_steps: 40000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: true}
  success_return: 1.0
eval: {every: 2000, unit: env_steps, episodes: 200, seed: 12345}
dqn:
  hidden: [64]
  lr: 0.001
  batch_size: 64
  buffer_size: 40000
  learning_starts: 1000
  updates_per_step: 0.5
  gamma: 0.99
  loss: l2
  double_dqn: true
  target_update: soft
  tau: 0.01
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 20000
  eps_unit: frames
logger: {block_trials: 200, image_every_trials: 0}
checkpoint: {every_trials: 2000}
