# TorchRL DQN baseline (algo: dqn, docs/baselines.md) on the task of pursuit_4agents.yaml:
# same env as the tuned FALCON config (tuned_pursuit_4agents.yaml: reward_mode: delayed), same trial budget (1000), same outputs.
algo: dqn
run:
  name: pursuit_4agents_dqn
  seed: 0
  trials: 1000
  device: cpu
  threads: 1                # one thread: much faster than 2 for a small MLP on 2 cores
env:
  n_agents: 4
  task: pursuit
  grid_size: 16
  n_mines: 10
  max_steps: 30
  reward_mode: delayed      # as configs/tuned_pursuit_*.yaml (FALCON): 0 except 1 at the capture
  agent_sonar: null         # on iff n_agents > 1 (paper)
  agent_sonar_range: 1      # as configs/tuned_pursuit_*agents.yaml: the very same env
  move_order: sequential    # as configs/tuned_pursuit_*agents.yaml: the agents take turns
  num_envs: 1               # one field at a time, as FALCON
agents:
  shared: true              # one MLP for all agents (parameter sharing)
dqn:
  lr: 0.001
  hidden: [64, 64]
  activation: relu
  batch_size: 64
  buffer_size: 50000
  learning_starts: 500
  updates_per_step: 1.0
  gamma: 0.9
  loss: smooth_l1
  double_dqn: true
  target_update: soft
  tau: 0.01
  grad_clip: 10.0
  eps_init: 1.0
  eps_end: 0.05
  eps_anneal: 200
  eps_unit: trials
  checkpoint_buffer: true
logger:
  block_trials: 100
  tensorboard: true
  image_every_trials: 500
checkpoint:
  every_trials: 500
