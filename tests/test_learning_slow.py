"""Learning-curve checks through the real training path (marked slow; CI runs them).

Issue 4: one agent, minefield navigation, 500 trials, one seed: success over trials 401-500
of at least 85%. The config is the shipped tuned one (docs/results.md, section 2); the
paper's parameters read literally reach ~35% (docs/results.md, section 1).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import train_curve

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_one_agent_navigation_reaches_85_percent_by_trial_500(tmp_path):
    _, result = train_curve(ROOT / "configs" / "tuned_navigation_1agents.yaml", 500, tmp_path / "run")
    success = [row["success"] for row in result.rows]
    assert len(success) == 5
    assert success[-1] >= 0.85, f"success per 100-trial block: {success}"
    assert success[-1] > success[0] + 0.4  # it learned, it did not start there


@pytest.mark.slow
def test_two_agents_sharing_one_network_reach_85_percent_by_trial_500(tmp_path):
    # The team path through the trainer: one shared network learning each agent's transition
    # in turn, agent sonars in the state, collisions possible. docs/results.md: 92.9% over
    # trials 401-500 on 5 seeds (seed 0 through this path: 91.0%; 92.5% before the policy queried only the mover).
    cfg, result = train_curve(ROOT / "configs" / "tuned_navigation_2agents.yaml", 500, tmp_path / "run")
    assert cfg.agents.shared and cfg.env.n_agents == 2
    success = [row["success"] for row in result.rows]
    assert success[-1] >= 0.85, f"success per 100-trial block: {success}"
    assert success[-1] > success[0] + 0.4


@pytest.mark.slow
def test_four_agents_taking_turns_reach_88_percent_with_few_collisions(tmp_path):
    # docs/results.md section 5: the agents take turns (env.move_order: sequential) and the
    # agent sonars are proximity sensors, so a collision is announced like a mine hit.
    # 5 seeds: 93.7% over trials 401-500 (seed 0 through this path: 94.5%, collisions 1.5%; collisions 3% before the policy queried only the mover);
    # with simultaneous moves the same setting stays at ~86% with ~9% collisions.
    cfg, result = train_curve(ROOT / "configs" / "tuned_navigation_4agents.yaml", 500, tmp_path / "run")
    assert cfg.env.move_order == "sequential" and cfg.env.agent_sonar_range == 1
    last = result.rows[-1]
    assert last["success"] >= 0.88, f"success per 100-trial block: {[r['success'] for r in result.rows]}"
    assert last["collision"] <= 0.06, f"collisions per block: {[r['collision'] for r in result.rows]}"
    assert last["success"] > result.rows[0]["success"] + 0.4
