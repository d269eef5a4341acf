"""The TorchRL DQN baseline (algo: dqn): config, masks, dead agents, end-to-end run, resume."""

from __future__ import annotations

import math
import sys

import pytest
import torch
from helpers import ROOT, load_script, read_rows, strip_timing, tiny_minefield
from tensordict import TensorDict

from torchrl_falcon.config import ConfigError
from torchrl_falcon.dqn import DQNTrainer, make_dqn_loss, make_dqn_policy
from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.trainer import (
    CHECKPOINT_NAME,
    METRICS_COLUMNS,
    load_train_config,
    make_env,
    make_trainer,
)

TINY_DQN = [
    "algo=dqn",
    *tiny_minefield(
        "agents.shared=true", "dqn.hidden=[16]", "dqn.batch_size=8", "dqn.buffer_size=500",
        "dqn.learning_starts=16", "dqn.eps_anneal=20", name="tinydqn",
    ),
]


def tiny(*extra: str):
    return load_train_config(None, [*TINY_DQN, *extra])


def _train_script():
    return load_script("train_script_dqn")


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        (["dqn.eps_init=0.1", "dqn.eps_end=0.5"], "dqn.eps_end=0.5"),
        (["dqn.hidden=[]"], "dqn.hidden=[]"),
        (["dqn.buffer_size=100", "dqn.learning_starts=200"], "dqn.learning_starts=200"),
        (["dqn.lr=0"], "dqn.lr"),
        (["dqn.loss=huber"], "dqn.loss"),
        (["dqn.eps_unit=steps"], "dqn.eps_unit"),
        (["dqn.batchsize=32"], "did you mean 'dqn.batch_size'"),
        (["algo=dqnn"], "algo"),
    ],
)
def test_dqn_config_errors(overrides, expect) -> None:
    with pytest.raises(ConfigError, match=r"dqn|algo") as info:
        load_train_config(None, overrides)
    assert expect in str(info.value)


def test_shipped_dqn_configs_validate() -> None:
    names = {p.name for p in (ROOT / "configs").glob("*_dqn.yaml")}
    assert {f"navigation_{n}agents_dqn.yaml" for n in (1, 2, 4, 8)} | {"pursuit_1agent_dqn.yaml"} <= names
    for name in names:
        cfg = load_train_config(ROOT / "configs" / name)
        assert cfg.algo == "dqn"
        twin = ROOT / "configs" / f"tuned_{cfg.env.task}_{cfg.env.n_agents}agents.yaml"
        if not twin.is_file():
            twin = ROOT / "configs" / f"{cfg.env.task}_{cfg.env.n_agents}agents.yaml"
        falcon_twin = load_train_config(twin)
        # the same task, reward and trial budget as the FALCON config it is compared with
        assert cfg.env == falcon_twin.env
        assert cfg.run.trials == falcon_twin.run.trials


# --------------------------------------------------------------------------- masks
def test_masked_actions_never_chosen() -> None:
    """Greedy (Q of masked actions made the largest) and fully random (eps=1) choices."""
    cfg = tiny("env.num_envs=64", "env.n_agents=3", "env.grid_size=4", "env.n_mines=0", "env.max_steps=4")
    env = make_env(cfg)
    qnet, policy, egreedy = make_dqn_policy(cfg, env)
    td = env.reset()
    mask = td.get(("agents", "action_mask"))
    assert (~mask).any()  # a 4x4 grid: many border moves are masked
    # greedy: bias the last layer so masked actions would win without the mask
    net = qnet[0]
    with torch.no_grad():
        out = net(td.clone())
    assert out.get(("agents", "action_value")).shape == (64, 3, 5)
    big = torch.where(mask, 0.0, 1e6)
    td_q = td.clone().set(("agents", "action_value"), big)
    chosen = qnet[1](td_q).get(("agents", "action"))
    assert mask.gather(-1, chosen.unsqueeze(-1)).all()
    # random: every choice is an allowed one, over many steps of the real env
    egreedy.eps.fill_(1.0)
    for _ in range(30):
        td = policy(td)
        a = td.get(("agents", "action"))
        active = td.get(("agents", "mask"))
        ok = td.get(("agents", "action_mask")).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        assert ok[active].all()
        td = env.step_and_maybe_reset(td)[1]  # masked_action='error' would raise on a masked move


def test_dead_agents_are_masked_in_the_loss() -> None:
    cfg = tiny("env.n_agents=2", "dqn.loss=l2")
    env = make_env(cfg)
    qnet, _, _ = make_dqn_policy(cfg, env)
    loss, _ = make_dqn_loss(cfg, qnet)
    m, n, d = 6, 2, env.obs_dim
    g = torch.Generator().manual_seed(0)

    def batch(reward_dead: float) -> TensorDict:
        mask = torch.tensor([[True, False]] * m)
        reward = torch.rand(m, n, 1, generator=g)
        reward[:, 1] = reward_dead
        return TensorDict(
            {
                "agents": {
                    "observation": torch.rand(m, n, d, generator=g),
                    "action_mask": torch.ones(m, n, 5, dtype=torch.bool),
                    "mask": mask,
                    "action": torch.randint(0, 5, (m, n), generator=g),
                },
                "next": {
                    "agents": {
                        "observation": torch.rand(m, n, d, generator=g),
                        "action_mask": torch.ones(m, n, 5, dtype=torch.bool),
                        "reward": reward,
                        "done": torch.zeros(m, n, 1, dtype=torch.bool),
                        "terminated": torch.zeros(m, n, 1, dtype=torch.bool),
                    }
                },
            },
            batch_size=[m],
        )

    g.manual_seed(0)
    a = loss(batch(0.0))["loss"]
    g.manual_seed(0)
    b = loss(batch(1e6))["loss"]  # a dead agent's (absorbing) transition must not count
    assert torch.isfinite(a) and torch.equal(a, b)
    # and without the mask it would count
    loss.loss_mask_key = None
    g.manual_seed(0)
    assert float(loss(batch(1e6))["loss"]) > 1e6


# --------------------------------------------------------------------------- end to end
def test_tiny_dqn_run_writes_outputs(tmp_path, capsys) -> None:
    train_script = _train_script()
    cfg_path = tmp_path / "tiny.yaml"
    cfg_path.write_text("algo: dqn\nrun:\n  name: tinydqn\n")
    args = ["--config", str(cfg_path), "--logdir", str(tmp_path / "runs"), "--quiet"]
    for o in TINY_DQN[2:]:
        args += ["--set", o]
    assert train_script.main(args) == train_script.EXIT_OK
    (run_dir,) = (tmp_path / "runs" / "tinydqn").iterdir()
    assert load_train_config(run_dir / "config.yaml").algo == "dqn"
    rows = read_rows(run_dir / "metrics.csv")
    assert list(rows[0]) == list(METRICS_COLUMNS)  # the same columns as FALCON
    assert [int(r["trials"]) for r in rows] == [10, 20, 30]
    assert all(r["nodes"] == "nan" for r in rows)
    eps = [float(r["epsilon"]) for r in rows]
    assert eps[0] < 1.0 and eps == sorted(eps, reverse=True) and eps[-1] == pytest.approx(0.05)
    assert (run_dir / CHECKPOINT_NAME).is_file()
    assert "done: 30 trials" in capsys.readouterr().err

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("train/success_rate", "train/hit_mine_rate", "train/collision_rate", "train/timeout_rate",
                "policy/epsilon", "perf/decisions_per_s", "dqn/loss", "dqn/q", "dqn/num_params", "dqn/updates"):
        assert tag in tags, tag
    assert not any(t.startswith("falcon/") for t in tags)
    assert [e.step for e in acc.Scalars("train/success_rate")] == [10, 20, 30]
    assert "field/trails" in acc.Tags()["images"]


def test_dqn_learns_weights_and_reports_size(tmp_path) -> None:
    tr = make_trainer(tiny("run.trials=10", "logger.tensorboard=false"), tmp_path / "r", quiet=True, stream=sys.stdout)
    assert isinstance(tr, DQNTrainer)
    before = [p.detach().clone() for p in tr.qnet.parameters()]
    tr.train()
    assert tr.updates > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.qnet.parameters(), strict=True))  # the acting net learned
    size = tr.model_size()
    assert size["kind"] == "parameters" and size["value"] == sum(p.numel() for p in tr.qnet.parameters())


def test_dqn_resume_gives_the_same_run(tmp_path) -> None:
    full = DQNTrainer(tiny("logger.tensorboard=false"), tmp_path / "full", quiet=True, stream=sys.stdout)
    assert full.train().status == "completed"

    def stop(tr) -> None:
        if tr.env_steps == 23:
            tr.request_stop("test stop")

    run_dir = tmp_path / "part"
    part = DQNTrainer(tiny("logger.tensorboard=false"), run_dir, quiet=True, callbacks=[stop], stream=sys.stdout)
    assert part.train().status == "interrupted"
    resumed = DQNTrainer(tiny("logger.tensorboard=false"), run_dir, resume=True, quiet=True, stream=sys.stdout)
    assert resumed.env_steps == 23 and len(resumed.buffer) == len(part.buffer)
    assert resumed.train().status == "completed"
    assert strip_timing(read_rows(run_dir / "metrics.csv")) == strip_timing(read_rows(tmp_path / "full" / "metrics.csv"))
    assert resumed.updates == full.updates
    for a, b in zip(resumed.qnet.parameters(), full.qnet.parameters(), strict=True):
        assert torch.equal(a, b)


def test_dqn_with_torchrl_collector_and_hard_update(tmp_path) -> None:
    cfg = tiny("collector.kind=torchrl", "dqn.target_update=hard", "dqn.hard_update_every=5",
               "dqn.double_dqn=false", "dqn.eps_unit=frames", "dqn.eps_anneal=100", "agents.shared=false",
               "logger.tensorboard=false", "run.trials=20")
    tr = DQNTrainer(cfg, tmp_path / "t", quiet=True, stream=sys.stdout)
    assert tr.train().status == "completed"
    rows = read_rows(tmp_path / "t" / "metrics.csv")
    assert [int(r["trials"]) for r in rows] == [10, 20]
    assert float(rows[-1]["epsilon"]) < 1.0 and not math.isnan(float(rows[-1]["success"]))


def test_falcon_checkpoint_does_not_resume_as_dqn(tmp_path) -> None:
    from torchrl_falcon.checkpoint import CheckpointError

    falcon = [o for o in TINY_DQN if not o.startswith(("algo", "dqn.", "agents."))]
    make_trainer(load_train_config(None, [*falcon, "run.trials=10", "logger.tensorboard=false"]), tmp_path / "f",
                 quiet=True, stream=sys.stdout).train()
    with pytest.raises(CheckpointError):
        DQNTrainer(tiny("logger.tensorboard=false"), tmp_path / "f", resume=True, quiet=True)


def test_env_is_the_falcon_env() -> None:
    cfg = tiny()
    assert isinstance(make_env(cfg), MinefieldEnv)
