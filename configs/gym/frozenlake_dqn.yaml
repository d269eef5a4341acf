# TorchRL DQN on FrozenLake-v1, deterministic (is_slippery: false): 4x4 map, reward 1 at the
# goal, 0 elsewhere; the optimal greedy return is 1.0 (6 steps). Same env, budget and eval as
# frozenlake_falcon.yaml. Inputs: the cell one-hot (FalconInputs). docs/training.md, "Gym envs".
algo: dqn
run: {name: frozenlake_dqn, seed: 0, env_steps: 2000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: false}
  success_return: 1.0
eval: {every: 250, unit: env_steps, episodes: 10, seed: 12345}
dqn:
  hidden: [64]
  lr: 0.001
  batch_size: 32
  buffer_size: 10000
  learning_starts: 200
  updates_per_step: 0.5
  gamma: 0.95
  loss: smooth_l1
  double_dqn: true
  target_update: soft
  tau: 0.05
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 2000
  eps_unit: frames
logger: {block_trials: 50, image_every_trials: 0}
checkpoint: {every_trials: 500}
