# TD-FALCON on FrozenLake-v1, deterministic (is_slippery: false): 4x4 map, reward 1 at the
# goal, 0 elsewhere; the optimal greedy return is 1.0 (6 steps). The tabular preset
# (torchrl_falcon.presets: the cell one-hot without complement coding, state-action
# prediction vigilance, Q-learning eq. 7, reward vigilance 0 with overwrite: a Q table).
# Same env, budget and eval as frozenlake_dqn.yaml. docs/training.md, "Gym envs".
algo: falcon
run: {name: frozenlake_falcon, seed: 0, env_steps: 2000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: false}
  success_return: 1.0
eval: {every: 250, unit: env_steps, episodes: 10, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: overwrite
  initial_q: 0.0
  td_alpha: 0.5
  discount: 0.95
epsilon: {initial: 1.0, decay: 0.01, floor: 0.05, schedule: linear}   # per completed episode
logger: {block_trials: 50, image_every_trials: 0}
checkpoint: {every_trials: 500}
