# 4 agent(s), minefield pursuit (paper 4.2, Figure 5), with the documented changes of docs/results.md (section 2) on top of the paper's parameters.
# falcon/epsilon: every key is listed here with the paper's value (TDFalconConfig and
# EpsilonConfig defaults) so that tuning is an edit of this file or a --set override.
algo: falcon
run:
  name: tuned_pursuit_4agents
  seed: 0
  trials: 1000
  device: cpu
  threads: 1
env:
  n_agents: 4
  task: pursuit
  grid_size: 16
  n_mines: 10
  max_steps: 30
  reward_mode: delayed      # CHANGED: 0 except 1 at the target (bounded Q saturates under the utility reward)
  agent_sonar: null         # on iff n_agents > 1 (paper)
  agent_sonar_range: 1      # CHANGED (paper: the whole ray): agent sonars see the adjacent cells only (docs/results.md, section 5)
  move_order: sequential    # the agents take turns, as the paper's simulator runs each AV's sense-act-learn cycle in turn (docs/minefield.md)
  num_envs: 1               # one field at a time: the paper's sequential trials
agents:
  shared: true              # CHANGED (paper: one TD-FALCON per agent): one network learns from all agents (docs/results.md, section 4)
  complement_parts: null    # every part complement-coded (falcon.state_complement), the agent sonars too
falcon:
  alpha: [1.0, 1.0, 1.0]         # CHANGED (paper 0.001): specific nodes can win near their input
  beta: [1.0, 1.0, 1.0]          # learning rate (eq. 5)
  gamma: [0.5, 0.5, 0.0]         # contribution (eq. 1)
  rho: [0.89, 0.2, 0.8]          # CHANGED (paper 0.5, 0.2, 0.5): exceptions get own nodes; with discount 0.99 coarser than navigation's 0.925 (docs/results.md, section 5)
  state_complement: true
  action_complement: false
  td_rule: bounded_q             # Bounded Q-learning (eq. 8)
  td_alpha: 0.5
  discount: 0.99                 # CHANGED (paper 0.95): the long chases of pursuit (docs/results.md, section 5)
  initial_q: 0.0
  q_readout: lower
  reward_learning: overwrite     # CHANGED: the node holds its latest TD target
  predict_vigilance: action      # CHANGED: other actions' nodes do not answer Q(s, a)
  failure_target: reward         # CHANGED: a terminal failure (mine, collision) is learned as Q = 0 at once (docs/results.md, section 4)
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
