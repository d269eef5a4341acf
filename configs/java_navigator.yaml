# The public Java TD-FALCON minefield navigator (cschen1205/java-ann-falcon with
# java-ai-minefield-navigator; the lab's Minefield Simulator Pack, 2008), 1 agent, delayed
# reward, its terminal labels, without its one-step look-ahead oracle, unbounded Q (issue 15;
# docs/results.md section 7, docs/minefield.md "The Java navigator's options").
# Its curve (20 runs, success % per 100-trial block over 2,000 trials):
#   17 43 59 69 74 80 84 87 91 93 94 94 94 95 95 96 95 95 95 95, ~570 nodes at the end.
# The Java's rules and the keys that give them:
#   sonar 1/d ........................................ env.sonar_coding: inverse
#   last step of a timeout pays 0 ...................... env.timeout_reward: zero
#   state = 5 complement-coded sonars + 8-way bearing .. env.obs_parts, agents.complement_parts
#   after a move onto a mine Q = 0, onto the target 1 .. falcon.failure_target / success_target: reward
#   choice over state and action, fuzzy AND, beta 1 ..... falcon.gamma, beta, reward_learning
#   match tracking on the state (+0.001) .............. falcon.match_tracking
#   greedy ties to the lowest action id ................ falcon.tie_break: index
#   epsilon 0.5, -0.0005 per trial, floor 0.005 ........ epsilon
#   a node whose state matches exactly (m = 1) but that fails another channel's
#   vigilance is overwritten whole with (S, A, R) ..... falcon.state_overwrite
# Two rules of the Java this library has no option for (docs/results.md section 7): its
# greedy branch is taken with probability 1 - eps + eps/|feasible| and its random branch
# draws any feasible action (so it explores eps (n - 1) / n), and its Q prediction lets
# only committed nodes compete (initial_q only in an empty network).
algo: falcon
run:
  name: java_navigator
  seed: 0
  trials: 2000
  device: cpu
  threads: 1
env:
  n_agents: 1
  task: navigation
  grid_size: 16
  n_mines: 10
  max_steps: 30
  num_envs: 1
  reward_mode: delayed           # the Java: 1 on success, 0 on a mine, nothing in between
  timeout_reward: zero           # ... and nothing for running out of time
  sonar_coding: inverse          # sonar 1/d (adjacent mine or border reads 1)
  obs_parts: [mine_sonar, target_bearing]   # 5 sonars + 8-way bearing, no range input
agents:
  shared: false
  complement_parts: [mine_sonar] # only the sonars are complement-coded
falcon:
  alpha: [0.1, 0.1, 0.1]         # choice (eq. 1)
  beta: [1.0, 1.0, 1.0]          # learning rate (eq. 5)
  gamma: [0.5, 0.5, 0.0]         # contribution: state and action only
  rho: [0.2, 0.2, 0.5]           # vigilance (eq. 4)
  state_complement: true         # per part: agents.complement_parts
  action_complement: false
  td_rule: q_learning            # eq. 7
  td_alpha: 0.5                  # the Java's QAlpha
  discount: 0.9
  initial_q: 0.5
  q_readout: lower
  reward_learning: fuzzy_and
  predict_vigilance: none
  failure_target: reward         # a mine: Q_new = r = 0
  success_target: reward         # the target: Q_new = r = 1
  success_threshold: null        # q_range's hi: r >= 1 is a success
  state_overwrite: true          # the Java's exact-state overwrite (with match tracking)
  match_tracking: true           # on the state channel
  match_tracking_eps: 0.001
  action_selection: per_action
  tie_break: index
  initial_capacity: 64
  max_nodes: null
  capacity_policy: error
epsilon:
  initial: 0.5
  decay: 0.0005                  # per completed trial
  floor: 0.005
  schedule: linear
td:
  bootstrap_on_truncation: true
logger:
  block_trials: 100
  tensorboard: true
  image_every_trials: 500
checkpoint:
  every_trials: 500
