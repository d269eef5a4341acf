# TD-FALCON on slippery FrozenLake-v1 (the intended move happens with probability 1/3): the
# tabular preset (torchrl_falcon.presets) with reward vigilance 0 and reward_learning: mean
# (the reward template is the running mean of the node's TD targets, step max(1/n, reward_lr))
# with a full TD step (td_alpha 1): Q-learning whose rate falls as 1/n to the floor 0.05, so it
# averages the stochastic outcomes. Discount 0.99. Screened through scripts/train.py (seed 0,
# 100 eval episodes, greedy success at 5k / 10k / 15k / 20k steps): this config 0.25 / 0.68 /
# 0.78 / 0.78; overwrite with td_alpha 0.05 0.03 / 0.16 at 5k / 10k (too slow for 20k);
# earlier: overwrite td_alpha 0.1 0.68 at 10k (3 seeds 0.51-0.68), mean with td_alpha 0.1 0.02
# (the mean of targets that each move Q by only 0.1 of the TD error), mean with td_alpha 1 and
# reward_lr 0.02 0.53 from 6k to 10k (not tried longer). Epsilon stays high
# (1.0, -0.0005 per episode): Q-learning is off-policy, and a faster decay (0.002) froze the
# greedy policy at 0.24. Same env, budget and eval as frozenlake_slippery_dqn.yaml; threshold:
# greedy mean return 0.70 over 100 held-out episodes.
algo: falcon
run: {name: frozenlake_slippery_falcon, seed: 0, env_steps: 20000}
env:
  kind: gym
  id: FrozenLake-v1
  kwargs: {is_slippery: true}
  success_return: 1.0
eval: {every: 2500, unit: env_steps, episodes: 100, seed: 12345}
falcon:
  state_complement: false
  predict_vigilance: state_action
  td_rule: q_learning
  rho: [0.5, 0.2, 0.0]
  beta: [1.0, 1.0, 1.0]
  reward_learning: mean
  reward_lr: 0.05
  initial_q: 0.0
  td_alpha: 1.0
  discount: 0.99
epsilon: {initial: 1.0, decay: 0.0005, floor: 0.05, schedule: linear}   # per completed episode
logger: {block_trials: 200, image_every_trials: 0}
checkpoint: {every_trials: 2000}
