# TD-FALCON on CartPole-v1 (+1 per step up to 500; threshold: greedy mean return 195 over
# 20 held-out episodes): the continuous preset (complement-coded boxes in the scaled state
# space, state vigilance 0.9, state-action prediction vigilance, Q-learning, td_alpha 0.1)
# with Q in raw units, q_range [0, 20] (1 / (1 - 0.95)) and optimistic initial_q 20 (the top of
# the range: an action never tried in a region looks best). Measured (seed 0): with initial_q 0
# and epsilon 0.5 -> 0 over 100 episodes the greedy policy pushes one way (return ~11 at 2k-6k
# steps: the first action tried in a region keeps a positive Q, the untried one reads 0);
# with initial_q 20 and epsilon 0.3 - 0.001 per episode: 37 / 98 / 168 at 2k / 4k / 6k. Same env, budget and eval as cartpole_dqn.yaml.
algo: falcon
run: {name: cartpole_falcon, seed: 0, env_steps: 8000}
env:
  kind: gym
  id: CartPole-v1
  obs_low: [-2.4, -3.0, -0.21, -3.5]
  obs_high: [2.4, 3.0, 0.21, 3.5]
  obs_clamp: true
  success_return: 195.0
eval: {every: 2000, unit: env_steps, episodes: 20, seed: 12345}
falcon:
  state_complement: true
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.9, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: overwrite
  q_range: [0.0, 20.0]
  initial_q: 20.0
  td_alpha: 0.1
  discount: 0.95
  initial_capacity: 1024
epsilon: {initial: 0.3, decay: 0.001, floor: 0.0, schedule: linear}   # per completed episode
logger: {block_trials: 20, image_every_trials: 0}
checkpoint: {every_trials: 200}
