"""Rules of the minefield (paper section 4) on hand-built fields: sonars, bearing, outcomes."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_falcon.envs import HEADING_DELTAS, HEADING_NAMES, MinefieldEnv, Outcome
from torchrl_falcon.envs import dynamics as dynamics_module
from torchrl_falcon.envs.testing import act, current, heading, make_env, place


@pytest.fixture(autouse=True, params=["torch", "numba"])
def backend(request, monkeypatch):
    """Every rule test runs on both dynamics backends (the default "auto" is numba on CPU)."""
    monkeypatch.setattr(dynamics_module, "resolve_backend", lambda config: request.param)
    return request.param


def parts(td, name):
    return td["agents", name]


# ---------------------------------------------------------------- sonars
def test_mine_two_cells_ahead_reads_one_third_and_walls_elsewhere():
    env = make_env()
    # Agent at row 8, col 3 facing east; a mine two cells ahead at (8, 5).
    place(env, pos=[(8, 3)], target=(0, 15), mines=[(8, 5)], headings=["E"])
    sonar = parts(current(env), "mine_sonar")[0, 0]
    # left = N: first off-grid cell is row -1, d = 9; front-left = NE: row -1 after 9 steps;
    # front: mine at d = 2; front-right = SE: row 16 after 8 steps; right = S: d = 8.
    expected = torch.tensor([1 / 10, 1 / 10, 1 / 3, 1 / 9, 1 / 9])
    torch.testing.assert_close(sonar, expected)


def test_open_row_reads_the_wall_behind_it_and_adjacent_obstacles_read_half():
    env = make_env()
    place(env, pos=[(5, 0)], target=(15, 15), mines=[(4, 0)], headings=["E"])
    sonar = parts(current(env), "mine_sonar")[0, 0]
    # front: row 5 is open, the first off-grid cell is col 16 -> d = 16.
    # left (N): adjacent mine -> 1/2. right (S): off-grid at row 16 -> d = 11.
    assert sonar[2].item() == pytest.approx(1 / 17)
    assert sonar[0].item() == pytest.approx(1 / 2)
    assert sonar[4].item() == pytest.approx(1 / 12)
    # Facing the border: the adjacent off-grid cell is an obstacle at d = 1.
    place(env, pos=[(0, 7)], target=(15, 15), headings=["N"])
    sonar = parts(current(env), "mine_sonar")[0, 0]
    assert sonar[1:4].tolist() == pytest.approx([0.5, 0.5, 0.5])
    # The target is not an obstacle for the mine sonar.
    place(env, pos=[(3, 3)], target=(3, 6), headings=["E"])
    assert parts(current(env), "mine_sonar")[0, 0, 2].item() == pytest.approx(1 / 14)


def test_agent_sonar_senses_active_agents_through_mines_and_reads_zero_otherwise():
    env = make_env(n_agents=3)
    place(
        env,
        pos=[(8, 3), (8, 7), (2, 12)],
        target=(15, 15),
        mines=[(8, 5)],
        headings=["E", "W", "S"],
    )
    td = current(env)
    a_sonar = parts(td, "agent_sonar")[0]
    assert a_sonar[0].tolist() == pytest.approx([0, 0, 1 / 5, 0, 0])  # mine at (8,5) not a blocker
    assert a_sonar[1].tolist() == pytest.approx([0, 0, 1 / 5, 0, 0])
    assert a_sonar[2].tolist() == pytest.approx([0, 0, 0, 0, 0])
    assert parts(td, "mine_sonar")[0, 0, 2].item() == pytest.approx(1 / 3)


def test_agent_sonar_ignores_done_agents():
    env = make_env(n_agents=3)
    # Agent 1 walks west onto the mine at (8,8) and dies there, in agent 0's line of sight.
    place(
        env,
        pos=[(8, 3), (8, 9), (8, 12)],
        target=(15, 15),
        mines=[(8, 8)],
        headings=["E", "W", "E"],
    )
    assert parts(current(env), "agent_sonar")[0, 0, 2].item() == pytest.approx(1 / 7)
    nxt = act(env, [2, 2, 2])
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.RUNNING, Outcome.MINE, Outcome.RUNNING]
    # Agent 0 at (8,4): the dead agent at d=4 is skipped; active agent 2 at (8,13) is at d=9.
    assert parts(nxt, "agent_sonar")[0, 0, 2].item() == pytest.approx(1 / 10)
    assert parts(nxt, "mine_sonar")[0, 0, 2].item() == pytest.approx(1 / 5)


def test_agent_sonar_switch_and_layout():
    assert MinefieldEnv(n_agents=1).obs_dim == 14
    assert MinefieldEnv(n_agents=2).obs_dim == 19
    assert MinefieldEnv(n_agents=1, agent_sonar=True).obs_dim == 19
    assert MinefieldEnv(n_agents=4, agent_sonar=False).obs_dim == 14
    env = MinefieldEnv(n_agents=2)
    assert list(env.observation_parts) == [
        "mine_sonar",
        "agent_sonar",
        "target_bearing",
        "target_range",
    ]
    assert env.observation_parts["target_range"] == slice(18, 19)
    td = env.reset()
    obs = td["agents", "observation"]
    for name, sl in env.observation_parts.items():
        torch.testing.assert_close(obs[..., sl], td["agents", name])
    assert obs.dtype == torch.float32 and obs.min() >= 0 and obs.max() <= 1


# ---------------------------------------------------------------- bearing and range
@pytest.mark.parametrize("h", range(8))
@pytest.mark.parametrize("rel", range(8))
def test_bearing_one_hot_for_each_relative_direction(h, rel):
    env = make_env()
    dr, dc = HEADING_DELTAS[(h + rel) % 8]
    place(env, pos=[(8, 8)], target=(8 + 4 * dr, 8 + 4 * dc), headings=[HEADING_NAMES[h]])
    td = current(env)
    expected = torch.zeros(8)
    expected[rel] = 1.0
    torch.testing.assert_close(td["agents", "target_bearing"][0, 0], expected)
    assert td["agents", "target_range"][0, 0, 0].item() == pytest.approx(1 / 5)


def test_bearing_snaps_to_nearest_of_eight_and_range_is_chebyshev():
    env = make_env()
    # (d_row, d_col) = (-5, 2): 21.8 degrees east of north -> N; (-5, 3): 31 degrees -> NE.
    place(env, pos=[(8, 8)], target=(3, 10), headings=["N"])
    td = current(env)
    assert td["agents", "target_bearing"][0, 0].argmax().item() == 0
    assert td["agents", "target_range"][0, 0, 0].item() == pytest.approx(1 / 6)
    place(env, pos=[(8, 8)], target=(3, 11), headings=["N"])
    assert current(env)["agents", "target_bearing"][0, 0].argmax().item() == 1


def test_initial_heading_faces_target_and_placement_is_distinct():
    env = MinefieldEnv(num_envs=512, n_agents=8, seed=3)
    td = env.reset()
    # Relative bearing 0 for every agent at the start of every trial.
    assert (td["agents", "target_bearing"][..., 0] == 1).all()
    d = env.dynamics
    G = env.config.grid_size
    assert (d.mines.view(512, -1).sum(-1) == 10).all()
    cells = torch.cat((d.pos, d.target.unsqueeze(1)), 1)
    flat = cells[..., 0] * G + cells[..., 1]
    assert (flat.sort(-1).values.diff(dim=-1) > 0).all()  # agents and target distinct
    assert not d.mines.view(512, -1).gather(1, flat).any()  # and off the mines
    # Uniform placement: with 512 * 8 agent draws every one of the 256 cells is used.
    assert torch.bincount(flat[:, :8].flatten(), minlength=G * G).min() > 0


# ---------------------------------------------------------------- outcomes
def test_reaching_the_target_succeeds():
    env = make_env()
    place(env, pos=[(5, 5)], target=(6, 6), headings=["E"])
    nxt = act(env, [3])  # turn +45 to SE and step onto the target
    assert nxt["agents", "reward"][0, 0, 0].item() == 1.0
    assert nxt["agents", "terminated"][0, 0, 0] and nxt["agents", "done"][0, 0, 0]
    assert not nxt["agents", "truncated"][0, 0, 0]
    assert nxt["terminated"][0, 0] and nxt["done"][0, 0] and not nxt["truncated"][0, 0]
    assert nxt["stats", "valid"][0, 0]
    assert nxt["stats", "outcome"][0, 0].item() == Outcome.SUCCESS
    assert nxt["stats", "steps"][0, 0].item() == 1
    assert nxt["stats", "start_dist"][0, 0].item() == 1
    assert not nxt["agents", "mask"][0, 0]


def test_hitting_a_mine_fails_with_reward_zero():
    env = make_env()
    place(env, pos=[(5, 5)], target=(12, 12), mines=[(4, 4)], headings=["N"])
    nxt = act(env, [1])  # front-left = NW -> (4, 4)
    assert nxt["agents", "reward"][0, 0, 0].item() == 0.0
    assert nxt["agents", "terminated"][0, 0, 0] and nxt["done"][0, 0]
    assert nxt["stats", "outcome"][0, 0].item() == Outcome.MINE
    assert env.dynamics.pos[0, 0].tolist() == [4, 4]


def test_collision_on_one_cell_fails_both_but_not_a_third_agent():
    env = make_env(n_agents=3)
    place(env, pos=[(5, 5), (5, 7), (12, 2)], target=(0, 15), headings=["E", "W", "N"])
    nxt = act(env, [2, 2, 2])  # both onto (5, 6)
    assert nxt["stats", "outcome"][0].tolist() == [
        Outcome.COLLISION,
        Outcome.COLLISION,
        Outcome.RUNNING,
    ]
    assert nxt["agents", "reward"][0, :2, 0].tolist() == [0.0, 0.0]
    # Agent 2 moved to (11, 2): utility 1/(1 + max(11, 13)).
    assert nxt["agents", "reward"][0, 2, 0].item() == pytest.approx(1 / 14)
    assert nxt["agents", "terminated"][0, :, 0].tolist() == [True, True, False]
    assert not nxt["done"][0, 0] and not nxt["stats", "valid"][0, 0]


def test_collision_by_swapping_cells_and_not_by_crossing_diagonals():
    env = make_env(n_agents=2)
    place(env, pos=[(5, 5), (5, 6)], target=(0, 15), headings=["E", "W"])
    nxt = act(env, [2, 2])
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.COLLISION, Outcome.COLLISION]
    assert nxt["done"][0, 0] and nxt["terminated"][0, 0]
    # Diagonal paths that cross between cells are not a collision.
    place(env, pos=[(5, 5), (5, 6)], target=(0, 15), headings=["SE", "SW"])
    nxt = act(env, [2, 2])
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.RUNNING, Outcome.RUNNING]


def test_two_agents_on_the_target_both_succeed():
    env = make_env(n_agents=2)
    place(env, pos=[(5, 5), (5, 7)], target=(5, 6), headings=["E", "W"])
    nxt = act(env, [2, 2])
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.SUCCESS, Outcome.SUCCESS]
    assert nxt["agents", "reward"][0, :, 0].tolist() == [1.0, 1.0]


def test_moving_onto_a_done_agent_is_not_a_collision():
    env = make_env(n_agents=3)
    place(env, pos=[(5, 5), (5, 7), (7, 6)], target=(0, 15), headings=["E", "W", "N"])
    act(env, [2, 2, 2])  # agents 0 and 1 collide on (5,6); agent 2 -> (6,6)
    nxt = act(env, [2, 2, 2])  # agent 2 steps onto (5,6), where the dead agents lie
    assert env.dynamics.pos[0, 2].tolist() == [5, 6]
    assert nxt["stats", "outcome"][0].tolist() == [
        Outcome.COLLISION,
        Outcome.COLLISION,
        Outcome.RUNNING,
    ]
    assert nxt["agents", "mask"][0].tolist() == [False, False, True]


def test_timeout_truncates_with_the_utility_and_immediate_rewards_before():
    env = make_env(max_steps=3)
    place(env, pos=[(8, 8)], target=(0, 0), headings=["E"])
    rewards = [act(env, [2])["agents", "reward"][0, 0, 0].item() for _ in range(2)]
    assert rewards == pytest.approx([1 / 10, 1 / 11])  # rd = 9, 10 after moving east
    nxt = act(env, [2])
    assert nxt["agents", "reward"][0, 0, 0].item() == pytest.approx(1 / 12)
    assert nxt["agents", "truncated"][0, 0, 0] and not nxt["agents", "terminated"][0, 0, 0]
    assert nxt["truncated"][0, 0] and not nxt["terminated"][0, 0] and nxt["done"][0, 0]
    assert nxt["stats", "outcome"][0, 0].item() == Outcome.TIMEOUT
    assert nxt["stats", "steps"][0, 0].item() == 3
    assert nxt["stats", "start_dist"][0, 0].item() == 8


def test_delayed_rewards_are_zero_until_the_end():
    env = make_env(max_steps=3, reward_mode="delayed")
    place(env, pos=[(8, 8)], target=(0, 0), headings=["E"])
    rewards = [act(env, [2])["agents", "reward"][0, 0, 0].item() for _ in range(3)]
    assert rewards == pytest.approx([0.0, 0.0, 1 / 12])
    place(env, pos=[(5, 5)], target=(5, 7), headings=["E"])
    assert act(env, [2])["agents", "reward"][0, 0, 0].item() == 0.0
    assert act(env, [2])["agents", "reward"][0, 0, 0].item() == 1.0


def test_success_on_the_last_step_beats_the_timeout():
    env = make_env(max_steps=2)
    place(env, pos=[(5, 5)], target=(5, 7), headings=["E"])
    act(env, [2])
    nxt = act(env, [2])
    assert nxt["stats", "outcome"][0, 0].item() == Outcome.SUCCESS
    assert nxt["terminated"][0, 0] and not nxt["truncated"][0, 0]


def test_done_agents_are_absorbing_until_the_field_resets():
    env = make_env(n_agents=2, max_steps=5)
    place(env, pos=[(5, 5), (12, 12)], target=(0, 15), mines=[(5, 6)], headings=["E", "W"])
    first = act(env, [2, 2])
    obs0 = first["agents", "observation"][0, 0].clone()
    assert not first["agents", "mask"][0, 0] and first["agents", "mask"][0, 1]
    assert first["agents", "action_mask"][0, 0].all()  # any action is accepted and ignored
    for k in range(3):
        nxt = act(env, [4 - k, 2])
        assert nxt["agents", "reward"][0, 0, 0].item() == 0.0
        assert nxt["agents", "done"][0, 0, 0] and nxt["agents", "terminated"][0, 0, 0]
        assert not nxt["agents", "mask"][0, 0]
        torch.testing.assert_close(nxt["agents", "observation"][0, 0], obs0)
        assert env.dynamics.pos[0, 0].tolist() == [5, 6]
        assert not nxt["done"][0, 0] and not nxt["stats", "valid"][0, 0]
        assert nxt["stats", "steps"][0, 0].item() == 1
    nxt = act(env, [0, 2])  # step 5: agent 1 times out, the field is done
    assert nxt["done"][0, 0] and nxt["truncated"][0, 0] and nxt["stats", "valid"][0, 0]
    assert nxt["stats", "outcome"][0].tolist() == [Outcome.MINE, Outcome.TIMEOUT]
    assert nxt["stats", "steps"][0].tolist() == [1, 5]


def test_corner_facing_out_lets_the_agent_turn_in_place():
    env = make_env()
    place(env, pos=[(0, 0)], target=(9, 9), headings=["NW"])
    mask = current(env)["agents", "action_mask"][0, 0]
    assert mask.all()  # no on-grid move exists; every action turns in place
    act(env, [0])
    assert env.dynamics.pos[0, 0].tolist() == [0, 0]
    assert env.dynamics.heading[0, 0].item() == heading("SW")
    # Heading SW at (0,0): only left (SE) and front-left (S) stay on the grid.
    assert current(env)["agents", "action_mask"][0, 0].tolist() == [True, True, False, False, False]


def test_masked_move_as_noop_keeps_cell_and_heading_but_counts_the_step():
    env = make_env(masked_action="noop")
    place(env, pos=[(0, 7)], target=(9, 9), headings=["N"])
    assert current(env)["agents", "action_mask"][0, 0].tolist() == [True, False, False, False, True]
    nxt = act(env, [2])
    assert env.dynamics.pos[0, 0].tolist() == [0, 7]
    assert env.dynamics.heading[0, 0].item() == heading("N")
    assert nxt["stats", "steps"][0, 0].item() == 1


# ---------------------------------------------------------------- pursuit
def test_pursuit_capture_ends_the_trial_for_every_predator():
    env = make_env(n_agents=3, task="pursuit")
    place(env, pos=[(5, 5), (10, 10), (2, 12)], target=(5, 6), headings=["E", "N", "S"])
    nxt = act(env, [2, 2, 2])
    assert nxt["stats", "outcome"][0].tolist() == [
        Outcome.SUCCESS,
        Outcome.TEAM_CAPTURE,
        Outcome.TEAM_CAPTURE,
    ]
    # Capturer 1; the others the utility of their remaining distance to the (unmoved) prey.
    torch.testing.assert_close(nxt["agents", "reward"][0, :, 0], torch.tensor([1.0, 1 / 5, 1 / 7]))
    assert nxt["done"][0, 0] and nxt["terminated"][0, 0] and nxt["stats", "valid"][0, 0]
    assert env.dynamics.target[0].tolist() == [5, 6]


def test_pursuit_prey_stays_when_boxed_in():
    env = make_env(task="pursuit")
    place(env, pos=[(10, 10)], target=(0, 0), mines=[(0, 1), (1, 0), (1, 1)], headings=["N"])
    for _ in range(5):
        act(env, [2 if env.dynamics.pos[0, 0, 0] > 3 else 4])
        assert env.dynamics.target[0].tolist() == [0, 0]


def test_pursuit_prey_never_enters_a_mine_an_agent_or_leaves_the_grid():
    env = MinefieldEnv(num_envs=64, n_agents=4, grid_size=8, n_mines=20, task="pursuit", seed=1)
    td = env.reset()
    d = env.dynamics
    seen_dirs = set()
    for _ in range(60):
        before = d.target.clone()
        td = env.step(env.rand_action(td))["next"]
        after = d.target
        assert ((after >= 0) & (after < 8)).all()
        assert not d.mines[torch.arange(64), after[:, 0], after[:, 1]].any()
        on_agent = (d.pos == after.unsqueeze(1)).all(-1) & d.active
        assert not on_agent.any()
        step = after - before
        assert (step.abs().amax(-1) <= 1).all()
        seen_dirs |= {tuple(s) for s in step.tolist()}
        reset = d.field_done
        if reset.any():
            td = env.reset(td.set("_reset", reset.unsqueeze(-1)))
    assert len(seen_dirs - {(0, 0)}) == 8  # every direction is drawn


def test_field_done_exactly_when_all_agents_done():
    env = MinefieldEnv(num_envs=32, n_agents=4, seed=5)
    td = env.reset()
    for _ in range(31):
        td = env.step(env.rand_action(td))["next"]
        all_done = td["agents", "done"].all(1)
        assert torch.equal(td["done"], all_done)
        assert torch.equal(td["done"], td["terminated"] | td["truncated"])
        assert torch.equal(
            td["agents", "done"], td["agents", "terminated"] | td["agents", "truncated"]
        )
        assert torch.equal(~td["agents", "mask"], td["agents", "done"].squeeze(-1))
    assert td["done"].all()  # nobody outlives the 30-step limit


def _reference_obs(d, b: int) -> torch.Tensor:
    """Plain-Python observation of field ``b``, straight from the paper's definitions."""
    G, n = d.grid_size, d.n_agents
    mines = d.mines[b].tolist()
    pos = [tuple(p) for p in d.pos[b].tolist()]
    heads, active = d.heading[b].tolist(), d.active[b].tolist()
    tr, tc = d.target[b].tolist()
    rows = []
    for i in range(n):
        (r, c), h = pos[i], heads[i]
        mine_s, agent_s = [], []
        for k in range(-2, 3):
            dr, dc = HEADING_DELTAS[(h + k) % 8]
            dist, hit_agent = None, None
            for step in range(1, 2 * G):
                rr, cc = r + step * dr, c + step * dc
                if not (0 <= rr < G and 0 <= cc < G):
                    dist = dist or step
                    break
                if hit_agent is None and any(
                    active[j] and j != i and pos[j] == (rr, cc) for j in range(n)
                ):
                    hit_agent = step
                if dist is None and mines[rr][cc]:
                    dist = step
            mine_s.append(1 / (1 + dist))
            agent_s.append(0.0 if hit_agent is None else 1 / (1 + hit_agent))
        dr, dc = tr - r, tc - c
        absolute = round(math.atan2(dc, -dr) / (math.pi / 4)) % 8  # clockwise from N
        rel = 0 if (dr, dc) == (0, 0) else (absolute - h) % 8
        bearing = [1.0 if k == rel else 0.0 for k in range(8)]
        rng = 1 / (1 + max(abs(dr), abs(dc)))
        rows.append(mine_s + (agent_s if d.agent_sonar else []) + bearing + [rng])
    return torch.tensor(rows, dtype=torch.float32)


@pytest.mark.parametrize(
    ("n_agents", "grid_size", "n_mines"), [(8, 16, 10), (4, 7, 12), (1, 16, 40)]
)
def test_observations_match_a_plain_python_reference(n_agents, grid_size, n_mines):
    env = MinefieldEnv(num_envs=6, n_agents=n_agents, grid_size=grid_size, n_mines=n_mines, seed=9)
    td = env.reset()
    d = env.dynamics
    for _ in range(6):
        fresh = d.observe()
        for b in range(6):
            torch.testing.assert_close(fresh[b], _reference_obs(d, b))
        td = env.step(env.rand_action(td))["next"]


def test_random_reset_after_a_hand_built_field_with_extra_mines():
    env = make_env(num_envs=2, n_mines=3)
    ring = [(r, c) for r in range(4, 7) for c in range(4, 7) if (r, c) != (5, 5)]
    place(env, pos=[(12, 12)], target=(5, 5), mines=ring, headings=["NW"], field=1)
    assert env.dynamics.mine_valid[1].sum().item() == 8
    td = env.reset(current(env).set("_reset", torch.tensor([[True], [True]])))
    d = env.dynamics
    assert d.mine_valid.sum(-1).tolist() == [3, 3]
    assert (d.mines.flatten(1).sum(-1) == 3).all()
    torch.testing.assert_close(td["agents", "observation"], d.observe())


def test_rule_tests_run_on_the_requested_backend(backend):
    assert make_env().dynamics.backend == backend
