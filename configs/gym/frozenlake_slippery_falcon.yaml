# TD-FALCON on slippery FrozenLake-v1 (the intended move happens with probability 1/3): the
# tabular preset (torchrl_falcon.presets) with reward vigilance 0, td_alpha 0.1 and the
# reward template as the running mean of the TD targets (reward_learning: mean), so one
# slip does not overwrite a (state, action) value. Same env, budget and eval as
# frozenlake_slippery_dqn.yaml; threshold: greedy mean return 0.70 over 200 held-out episodes.
algo: falcon
run: {name: frozenlake_slippery_falcon, seed: 0, env_steps: 40000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: true}
  success_return: 1.0
eval: {every: 2000, unit: env_steps, episodes: 200, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: mean
  initial_q: 0.0
  td_alpha: 0.1
  discount: 0.99
epsilon: {initial: 1.0, decay: 0.0005, floor: 0.05, schedule: linear}   # per completed episode
logger: {block_trials: 200, image_every_trials: 0}
checkpoint: {every_trials: 2000}
