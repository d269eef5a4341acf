# TD-FALCON on CartPole-v1 (+1 per step up to 500; threshold: greedy mean return 195 over
# 20 held-out episodes): the continuous preset (complement-coded boxes in the scaled state
# space, state vigilance 0.9, state-action prediction vigilance, Q-learning, td_alpha 0.1)
# with Q in raw units, q_range [0, 20] (1 / (1 - 0.95)). Same env, budget and eval as cartpole_dqn.yaml.
algo: falcon
run: {name: cartpole_falcon, seed: 0, env_steps: 30000}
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
  initial_q: 0.0
  td_alpha: 0.1
  discount: 0.95
  initial_capacity: 1024
epsilon: {initial: 0.5, decay: 0.005, floor: 0.0, schedule: linear}   # per completed episode
logger: {block_trials: 20, image_every_trials: 0}
checkpoint: {every_trials: 200}
