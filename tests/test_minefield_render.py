"""Rendering: pixel-exact checks of the numpy frame and the text view."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_falcon.envs import MinefieldEnv
from torchrl_falcon.envs.render import AGENT_COLORS, MINE, TARGET
from torchrl_falcon.envs.testing import act, make_env, place

CELL = 12


def centre(r: int, c: int) -> tuple[int, int]:
    return r * CELL + CELL // 2, c * CELL + CELL // 2


def test_frame_shows_mines_target_agents_heading_and_trails():
    env = make_env(n_agents=2)
    place(env, pos=[(8, 2), (3, 12)], target=(8, 10), mines=[(2, 2)], headings=["E", "S"])
    act(env, [2, 2])
    act(env, [2, 2])  # agent 0: (8,2) -> (8,4); agent 1: (3,12) -> (5,12)
    frame = env.render(cell=CELL)
    assert frame.dtype == np.uint8 and frame.shape == (16 * CELL + 1, 16 * CELL + 1, 3)
    assert tuple(frame[centre(2, 2)]) == MINE
    assert tuple(frame[centre(8, 10)]) == TARGET
    # Agent 0 disc: a pixel left of its centre (the heading tick points east).
    y, x = centre(8, 4)
    assert tuple(frame[y, x - 3]) == AGENT_COLORS[0]
    assert tuple(frame[y, x + 4]) == (0, 0, 0)  # heading tick, east of the centre
    # Agent 1 (heading S): tick below the centre.
    y, x = centre(5, 12)
    assert tuple(frame[y + 4, x]) == (0, 0, 0)
    # Trail: the cell agent 0 passed through, (8,3), is drawn in its faded colour.
    y, x = centre(8, 3)
    faded = tuple(int(v + (255 - v) * 0.45) for v in AGENT_COLORS[0])
    assert tuple(frame[y, x]) == faded
    # An untouched cell stays background.
    assert tuple(frame[centre(13, 7)]) == (238, 238, 238)


def test_done_agents_are_drawn_as_crosses_and_index_selects_the_field():
    env = make_env(num_envs=2)
    place(env, pos=[(5, 5)], target=(12, 12), mines=[(5, 6)], headings=["E"], field=1)
    act(env, [[env.dynamics.action_mask()[0, 0].nonzero()[0].item()], [2]])
    frame = env.render(index=1, cell=CELL)
    y, x = centre(5, 6)
    assert tuple(frame[y, x]) == AGENT_COLORS[0]  # the cross passes through the centre
    assert tuple(frame[y, x - 3]) != AGENT_COLORS[0]  # but it is not a filled disc
    assert not np.array_equal(frame, env.render(index=0, cell=CELL))
    with pytest.raises(ValueError, match="index=2"):
        env.render(index=2)
    with pytest.raises(ValueError, match="mode="):
        env.render(mode="human")


def test_text_view():
    env = make_env(n_agents=2)
    place(env, pos=[(8, 2), (0, 0)], target=(8, 10), mines=[(2, 2)], headings=["E", "S"])
    act(env, [2, 2])
    text = env.render_text()
    lines = text.splitlines()
    assert lines[0].startswith("field 0  step 1/30")
    grid = [row[1:-1] for row in lines[2:18]]
    assert grid[2][2] == "*" and grid[8][10] == "T"
    assert grid[8][3] == "0" and grid[8][2] == ":"
    assert grid[1][0] == "1" and grid[0][0] == ":"
    assert lines[18] == "+" + "-" * 16 + "+"
    assert lines[19] == "0: cell (8, 3) heading E >  running"
    assert env.render(mode="ansi") == text


def test_frames_at_other_sizes_and_pursuit():
    env = MinefieldEnv(num_envs=1, n_agents=3, grid_size=8, n_mines=4, task="pursuit", seed=0)
    td = env.reset()
    for _ in range(5):
        td = env.step(env.rand_action(td))["next"]
    frame = env.render(cell=6)
    assert frame.shape == (8 * 6 + 1, 8 * 6 + 1, 3)
    assert "task pursuit" in env.render_text()
