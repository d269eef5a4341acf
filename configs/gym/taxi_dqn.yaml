# TorchRL DQN on Taxi-v4: 500 states (one-hot), -1 per step, -10 for an illegal pick-up or
# drop-off, +20 for a delivery; the threshold is a greedy mean return >= 7.0 over 50
# held-out episodes (random starts; the registered reward threshold is 8). Same env, budget
# and eval as taxi_falcon.yaml. The 30k budget: see taxi_falcon.yaml. Screened (seed 0): eps annealed
# over 8k frames instead of 4k: -200 at 2.5k (stopped for time).
algo: dqn
run: {name: taxi_dqn, seed: 0, env_steps: 30000}
env:
  kind: gym
  id: Taxi-v4
  success_return: 7.0
eval: {every: 2500, unit: env_steps, episodes: 50, seed: 12345}
dqn:
  hidden: [128]
  lr: 0.001
  batch_size: 64
  buffer_size: 5000
  learning_starts: 500
  updates_per_step: 0.5
  gamma: 0.99
  loss: smooth_l1
  double_dqn: true
  target_update: soft
  tau: 0.01
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 4000
  eps_unit: frames
logger: {block_trials: 100, image_every_trials: 0}
checkpoint: {every_trials: 1000}
