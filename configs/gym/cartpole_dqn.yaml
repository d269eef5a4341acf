# TorchRL DQN on CartPole-v1: +1 per step up to 500; the threshold is a greedy mean return
# >= 195 over 20 held-out episodes. Inputs scaled to [0, 1] with the bounds below (the
# velocities are unbounded in the space; values beyond the bounds are clipped:
# env.obs_clamp). Same env, budget and eval as cartpole_falcon.yaml.
# Measured (seed 0, eps annealed over 5k frames): 9 / 125 / 150 / 191 / 304 at 2k / 4k / 6k / 8k / 10k.
algo: dqn
run: {name: cartpole_dqn, seed: 0, env_steps: 8000}
env:
  kind: gym
  id: CartPole-v1
  obs_low: [-2.4, -3.0, -0.21, -3.5]
  obs_high: [2.4, 3.0, 0.21, 3.5]
  obs_clamp: true
  success_return: 195.0
eval: {every: 2000, unit: env_steps, episodes: 20, seed: 12345}
dqn:
  hidden: [64, 64]
  lr: 0.0005
  batch_size: 64
  buffer_size: 10000
  learning_starts: 1000
  updates_per_step: 0.5
  gamma: 0.99
  loss: smooth_l1
  double_dqn: true
  target_update: hard
  hard_update_every: 250
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 5000
  eps_unit: frames
logger: {block_trials: 20, image_every_trials: 0}
checkpoint: {every_trials: 200}
