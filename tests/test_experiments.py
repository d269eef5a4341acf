"""torchrl_falcon.experiments: several seeds as independent fields with their own networks."""

from torchrl_falcon.envs.dynamics import Outcome
from torchrl_falcon.experiments import run_seeds
from torchrl_falcon.trainer import load_train_config

TINY = ["env.grid_size=8", "env.n_mines=3", "env.max_steps=10", "epsilon.decay=0.05", "falcon.rho=[0.8,0.2,0.8]"]


def test_seeds_are_independent_and_runs_repeat():
    cfg = load_train_config(None, [*TINY, "env.n_agents=2"])
    a = run_seeds(cfg, 3, trials=20, block=10)
    b = run_seeds(cfg, 3, trials=20, block=10)
    assert a.success == b.success and a.nodes == b.nodes  # seeded: the same run twice
    assert len(a.success) == 3 and all(len(s) == 20 for s in a.success)
    assert len(set(map(tuple, a.success))) > 1  # different fields per seed, not copies
    assert all(0.0 <= v <= 1.0 for s in a.success for v in s)
    codes = {c for seed in a.outcomes for trial in seed for c in trial}
    assert codes <= {o.value for o in Outcome} - {Outcome.RUNNING.value, Outcome.TEAM_CAPTURE.value}
    assert tuple(a.block_means().shape) == (3, 2)


def test_shared_network_and_pursuit_paths():
    cfg = load_train_config(None, [*TINY, "env.n_agents=2", "agents.shared=true", "env.task=pursuit"])
    runs = run_seeds(cfg, 2, trials=10, block=5)
    assert len(runs.nodes) == 2 and all(n > 0 for n in runs.nodes)
    assert all(v in (0.0, 1.0) for s in runs.success for v in s)  # pursuit: the team succeeds or not
