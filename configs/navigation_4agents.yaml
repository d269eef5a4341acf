# 4 agent(s), minefield navigation (paper 4.1, Figures 3-4), with the paper's parameters.
# falcon/epsilon: every key is listed here with the paper's value (TDFalconConfig and
# EpsilonConfig defaults) so that tuning is an edit of this file or a --set override.
algo: falcon
run:
  name: navigation_4agents
  seed: 0
  trials: 2000
  device: cpu
  threads: 1
env:
  n_agents: 4
  task: navigation
  grid_size: 16
  n_mines: 10
  max_steps: 30
  reward_mode: immediate    # utility 1/(1+rd) each step (paper)
  agent_sonar: null         # on iff n_agents > 1 (paper)
  move_order: sequential    # the agents take turns: the paper's simulator runs each AV's sense-act-learn cycle in turn (docs/minefield.md)
  num_envs: 1               # one field at a time: the paper's sequential trials
agents:
  shared: false             # one TD-FALCON per agent (paper)
  complement_parts: null    # null: falcon.state_complement for the whole state
falcon:
  alpha: [0.001, 0.001, 0.001]   # choice (eq. 1)
  beta: [1.0, 1.0, 1.0]          # learning rate (eq. 5)
  gamma: [0.5, 0.5, 0.0]         # contribution (eq. 1)
  rho: [0.5, 0.2, 0.5]           # vigilance (eq. 4)
  state_complement: true
  action_complement: false
  td_rule: bounded_q             # Bounded Q-learning (eq. 8)
  td_alpha: 0.5
  discount: 0.95
  initial_q: 0.0
  q_readout: lower
  reward_learning: fuzzy_and
  predict_vigilance: none
  failure_target: td             # eqs. 6-8 for every transition (paper)
  match_tracking: false
  match_tracking_eps: 0.001
  action_selection: per_action
  tie_break: random
  initial_capacity: 64
  max_nodes: null
  capacity_policy: error
epsilon:
  initial: 0.6
  decay: 0.002              # per completed trial
  floor: 0.0
  schedule: linear
td:
  bootstrap_on_truncation: true
logger:
  block_trials: 100
  tensorboard: true
  image_every_trials: 500
checkpoint:
  every_trials: 500
