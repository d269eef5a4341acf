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


def test_on_step_hook_sees_every_step_and_diagnose_failures_counts_every_agent():
    import importlib.util
    from pathlib import Path

    cfg = load_train_config(None, [*TINY, "env.n_agents=2"])
    seen: list = []
    plain = run_seeds(cfg, 2, trials=12, block=6)
    hooked = run_seeds(cfg, 2, trials=12, block=6, on_step=lambda st: seen.append(
        (tuple(st.obs.shape), tuple(st.action.shape), int(st.active.sum()), tuple(st.pos_before.shape), min(st.done_trials))))
    assert hooked.success == plain.success  # the hook does not change the run
    assert len(seen) > 12 and all(s[:2] == ((4, cfg.env.obs_dim), (4,)) and s[3] == (2, 2, 2) for s in seen)
    assert sum(s[2] for s in seen) == hooked.decisions  # active agents before each step

    path = Path(__file__).resolve().parents[1] / "scripts" / "diagnose_failures.py"
    spec = importlib.util.spec_from_file_location("diagnose_failures", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    args = ["--seeds", "2", "--trials", "12", "--last", "6"]
    for o in [*TINY, "env.n_agents=3", "env.n_mines=6"]:
        args += ["--set", o]
    out = mod.main(["--config", "configs/quick.yaml", *args])
    counts = out["counts"]
    assert out["agent_trials"] == 2 * 6 * 3  # every agent of the last 6 trials of both seeds, once
    assert counts.get("mine: chosen ray read adjacent", 0) <= counts.get("MINE", 0)
    collisions = counts.get("COLLISION", 0)
    assert counts.get("collision: same cell", 0) + counts.get("collision: swap", 0) == collisions
    on_rays = sum(counts.get(f"collision: {k}", 0) for k in ("an agent on the chosen ray", "agents seen, none on the chosen ray", "no agent on any ray"))
    assert on_rays == collisions
