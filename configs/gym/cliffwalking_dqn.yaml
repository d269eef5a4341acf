# TorchRL DQN on CliffWalking-v1: 4x12 grid, -1 per step, -100 (and back to the start) for
# stepping into the cliff; the optimal return is -13. The env has no time limit: episodes
# end after 200 steps (env.max_episode_steps). Same env, budget and eval as cliffwalking_falcon.yaml.
algo: dqn
run: {name: cliffwalking_dqn, seed: 0, env_steps: 5000}
env:
  kind: gym
  id: CliffWalking-v1
  max_episode_steps: 200
  success_return: -13.0
eval: {every: 500, unit: env_steps, episodes: 10, seed: 12345}
dqn:
  hidden: [64]
  lr: 0.001
  batch_size: 32
  buffer_size: 10000
  learning_starts: 200
  updates_per_step: 1.0
  gamma: 0.99
  loss: smooth_l1
  double_dqn: true
  target_update: soft
  tau: 0.02
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 5000
  eps_unit: frames
logger: {block_trials: 20, image_every_trials: 0}
checkpoint: {every_trials: 500}
