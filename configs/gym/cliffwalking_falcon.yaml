# TD-FALCON on CliffWalking-v1 (-1 per step, -100 for the cliff; optimal return -13): the
# tabular preset (one-hot cells, no complement coding, state-action prediction vigilance,
# Q-learning) with Q in raw reward units, q_range [-100, 0], and initial_q 0 (the top of
# the range: an untried move looks best, which explores systematically). Same env, budget
# and eval as cliffwalking_dqn.yaml.
algo: falcon
run: {name: cliffwalking_falcon, seed: 0, env_steps: 5000}
env:
  kind: gym
  id: CliffWalking-v1
  max_episode_steps: 200
  success_return: -13.0
eval: {every: 500, unit: env_steps, episodes: 10, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: overwrite
  q_range: [-100.0, 0.0]
  initial_q: 0.0
  td_alpha: 0.5
  discount: 0.99
epsilon: {initial: 0.1, decay: 0.002, floor: 0.0, schedule: linear}   # per completed episode
logger: {block_trials: 20, image_every_trials: 0}
checkpoint: {every_trials: 500}
