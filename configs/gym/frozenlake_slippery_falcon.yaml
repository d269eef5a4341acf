# TD-FALCON on slippery FrozenLake-v1 (the intended move happens with probability 1/3): the
# tabular preset (torchrl_falcon.presets) with reward vigilance 0, overwrite (a Q table),
# td_alpha 0.1 and discount 0.99. Measured (seed 0, 100 eval episodes): this reaches 0.68 at
# 10k steps; reward_learning: mean with td_alpha 0.1 stays at 0.02 (the mean of targets that
# each move Q by only 0.1 of the TD error: the step is 0.1 / n), and mean with td_alpha 1.0,
# reward_lr 0.02 plateaus at 0.53 from 6k steps. Epsilon stays high (1.0, -0.0005 per
# episode): Q-learning is off-policy, and a faster decay (0.002) froze the greedy policy at
# 0.24. Same env, budget and eval as frozenlake_slippery_dqn.yaml; threshold: greedy mean
# return 0.70 over 100 held-out episodes.
algo: falcon
run: {name: frozenlake_slippery_falcon, seed: 0, env_steps: 10000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: true}
  success_return: 1.0
eval: {every: 2000, unit: env_steps, episodes: 100, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: overwrite
  initial_q: 0.0
  td_alpha: 0.1
  discount: 0.99
epsilon: {initial: 1.0, decay: 0.0005, floor: 0.05, schedule: linear}   # per completed episode
logger: {block_trials: 200, image_every_trials: 0}
checkpoint: {every_trials: 2000}
