# TD-FALCON on Taxi-v4 (-1 per step, -10 for an illegal pick-up/drop-off, +20 for a
# delivery): the tabular preset on the 500 one-hot states with Q in raw units, q_range
# [-30, 20] (an illegal action's -10 plus the discounted value of the state), initial_q 0
# (above every step's -1: untried actions are tried). Same env, budget and eval as taxi_dqn.yaml.
# Budget 30k env steps (was 5k, where neither learner delivered). Screened (seed 0, 50 eval
# episodes, greedy return at 5k / 10k / 15k / 30k steps): -712 / -235 / -200 / -13.0 (54% of the
# held-out episodes at >= 7); with propagation.backward_replay -722 at 2.5k (stopped for time).
algo: falcon
run: {name: taxi_falcon, seed: 0, env_steps: 30000}
env:
  kind: gym
  id: Taxi-v4
  success_return: 7.0
eval: {every: 2500, unit: env_steps, episodes: 50, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: overwrite
  q_range: [-30.0, 20.0]
  initial_q: 0.0
  td_alpha: 0.5
  discount: 0.95
  initial_capacity: 2048
epsilon: {initial: 0.1, decay: 0.001, floor: 0.0, schedule: linear}   # per completed episode
logger: {block_trials: 100, image_every_trials: 0}
checkpoint: {every_trials: 1000}
