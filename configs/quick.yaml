# Quick demo (the README's default): 1 agent, minefield navigation, a few hundred trials.
# Finishes in about a minute on 2 CPU cores and visibly learns (success per 100-trial block
# rises). Every key is listed in docs/training.md; change any with --set key=value.
algo: falcon
run:
  name: quick
  seed: 0
  trials: 400
  device: cpu
  threads: 1
env:
  n_agents: 1
  task: navigation
falcon: {}        # the paper's TD-FALCON parameters (TDFalconConfig defaults)
epsilon: {}       # the paper's decayed epsilon-greedy: 0.6, -0.002 per trial
logger:
  block_trials: 100
  image_every_trials: 100
checkpoint:
  every_trials: 100
