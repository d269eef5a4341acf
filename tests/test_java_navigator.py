"""configs/java_navigator.yaml: the public Java TD-FALCON navigator's rules (issue 15).

docs/results.md section 7: with every rule, 5 seeds x 2,000 trials track the Java's curve
(17 43 59 ... 95% per 100-trial block, ~570 nodes) within 5 points from trial 500 on.
"""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch
from helpers import train_curve

from torchrl_falcon.envs.dynamics import MinefieldConfig
from torchrl_falcon.td_falcon import TDFalcon
from torchrl_falcon.trainer import complement_mask, load_train_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "java_navigator.yaml"


def _env_config(cfg) -> MinefieldConfig:
    env = replace(cfg.env, num_envs=1)
    return MinefieldConfig(**{f.name: getattr(env, f.name) for f in fields(MinefieldConfig)})


def test_the_config_sets_every_java_rule():
    cfg = load_train_config(CONFIG, [])
    env, f, eps = cfg.env, cfg.falcon, cfg.epsilon
    # the Java's field and its reward: 1 on the target, 0 on a mine, 0 otherwise (timeouts too)
    assert (env.n_agents, env.grid_size, env.n_mines, env.max_steps) == (1, 16, 10, 30)
    assert (env.reward_mode, env.timeout_reward, env.sonar_coding) == ("delayed", "zero", "inverse")
    # its state: 5 complement-coded sonars and an 8-way one-hot bearing, no range
    assert list(env.obs_parts) == ["mine_sonar", "target_bearing"]
    env_cfg = _env_config(cfg)
    assert env_cfg.obs_dim == 13
    assert complement_mask(cfg, env_cfg) == [True] * 5 + [False] * 8
    # its TD-FALCON
    assert f.alpha == (0.1, 0.1, 0.1) and f.beta == (1.0, 1.0, 1.0)
    assert f.gamma == (0.5, 0.5, 0.0) and f.rho == (0.2, 0.2, 0.5)
    assert (f.td_rule, f.td_alpha, f.discount, f.initial_q) == ("q_learning", 0.5, 0.9, 0.5)
    assert (f.failure_target, f.success_target, f.success_threshold) == ("reward", "reward", None)
    assert f.match_tracking and f.match_tracking_eps == 0.001 and f.state_overwrite
    assert (f.reward_learning, f.q_readout, f.tie_break, f.predict_vigilance) == ("fuzzy_and", "lower", "index", "none")
    assert (eps.initial, eps.decay, eps.floor, eps.schedule) == (0.5, 0.0005, 0.005, "linear")
    assert [eps.value(t) for t in (0, 100, 990, 5000)] == pytest.approx([0.5, 0.45, 0.005, 0.005])


def test_the_config_labels_terminal_moves_like_the_java():
    # Hand-computed: an empty network reads initial_q = 0.5. A move onto the target (r = 1,
    # terminal) learns Q = 1, where the TD rule would give 0.5 + 0.5 (1 - 0.5) = 0.75; a move
    # onto a mine (r = 0, terminal) learns Q = 0, not the TD rule's Q / 2.
    cfg = load_train_config(CONFIG, [])
    env_cfg = _env_config(cfg)
    net = TDFalcon(env_cfg.obs_dim, 5, cfg.falcon, state_complement_mask=complement_mask(cfg, env_cfg), seed=0)
    s = torch.zeros(1, 13)
    s[0, :5] = torch.tensor([1.0, 0.5, 0.25, 0.125, 0.0625])
    s[0, 5 + 2] = 1.0  # target straight ahead
    s2 = s.clone()
    s2[0, :5] = torch.tensor([0.0625, 0.125, 0.25, 0.5, 1.0])
    one, yes = torch.ones(1), torch.ones(1, dtype=torch.bool)
    first = net.update(s, torch.tensor([2]), one, s2, yes)
    assert float(first.q[0]) == 0.5 and float(first.target[0]) == 1.0
    second = net.update(s2, torch.tensor([0]), 0 * one, s, yes)
    assert float(second.target[0]) == 0.0


@pytest.mark.slow
def test_the_java_config_learns_navigation_in_400_trials(tmp_path):
    # Through the training path (scripts/train.py's), seed 0: measured 11 40 50 61% per
    # 100-trial block (~25-30 s); without the terminal labels the config stays near 10% (8-16%
    # per block over 1,000 trials, docs/results.md section 7).
    _, result = train_curve(CONFIG, 400, tmp_path / "run")
    success = [row["success"] for row in result.rows]
    assert len(success) == 4
    assert success[-1] >= 0.45, f"success per 100-trial block: {success}"
    assert success[-1] > success[0] + 0.2  # it learned, it did not start there
