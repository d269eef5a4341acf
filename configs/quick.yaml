# Quick demo (the README's default): 1 agent, minefield navigation, 300 trials.
# About a minute on 2 CPU cores. PROVISIONAL parameters: the paper's values (see
# configs/navigation_1agents.yaml) learn slowly here; Q-learning with state match
# tracking rose fastest in a short comparison (success per 100-trial block ~12% -> ~36%).
# Every key is listed in docs/training.md; change any with --set key=value.
algo: falcon
run:
  name: quick
  seed: 0
  trials: 300
  device: cpu
  threads: 1
env:
  n_agents: 1
  task: navigation
falcon:
  td_rule: q_learning
  match_tracking: true
epsilon: {}       # the paper's decayed epsilon-greedy: 0.6, -0.002 per trial
logger:
  block_trials: 100
  image_every_trials: 100
checkpoint:
  every_trials: 100
