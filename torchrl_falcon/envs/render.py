"""Pictures of one minefield: an RGB frame drawn with numpy only, and a text view.

Matplotlib is deliberately not used: frames are made at training time (e.g. for
TensorBoard images), where a plotting stack is a heavy, optional dependency.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .dynamics import HEADING_DELTAS, HEADING_NAMES, Outcome

if TYPE_CHECKING:
    from .dynamics import MinefieldDynamics

__all__ = ["AGENT_COLORS", "render_rgb", "render_text"]

BACKGROUND = (238, 238, 238)
GRID_LINE = (200, 200, 200)
MINE = (35, 35, 35)
TARGET = (30, 160, 60)
TARGET_TRAIL = (150, 215, 160)
# Tab10-like palette; agent i uses AGENT_COLORS[i % 10].
AGENT_COLORS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
    (44, 160, 44),
)
_AGENT_CHARS = "0123456789abcdefghijklmnopqrstuvwxyz"
_ARROWS = ("^", "/", ">", "\\", "v", "/", "<", "\\")


def _check_index(dyn: MinefieldDynamics, index: int) -> int:
    if not isinstance(index, int) or not (0 <= index < dyn.num_envs):
        raise ValueError(f"index={index!r} is invalid: allowed values are 0..{dyn.num_envs - 1}")
    return index


def _snapshot(dyn: MinefieldDynamics, index: int) -> dict[str, np.ndarray]:
    """Host copies of one field's state (one transfer per tensor)."""
    t = int(dyn.t[index])
    rows = min(t, dyn.max_steps) + 1 if dyn.config.record_trails else 1
    return {
        "t": np.array(t),
        "mines": dyn.mines[index].cpu().numpy(),
        "target": dyn.target[index].cpu().numpy(),
        "pos": dyn.pos[index].cpu().numpy(),
        "heading": dyn.heading[index].cpu().numpy(),
        "active": dyn.active[index].cpu().numpy(),
        "outcome": dyn.outcome[index].cpu().numpy(),
        "trail": dyn.trail[index, :rows].cpu().numpy(),
        "target_trail": dyn.target_trail[index, :rows].cpu().numpy(),
    }


def _line(
    img: np.ndarray, p0: np.ndarray, p1: np.ndarray, color: tuple[int, ...], width: int
) -> None:
    """Draw a thick segment by stamping squares along it (no anti-aliasing needed)."""
    n = int(max(abs(p1 - p0).max(), 1)) * 2 + 1
    h, w = img.shape[:2]
    for y, x in np.linspace(p0, p1, n).round().astype(int):
        img[
            max(y - width // 2, 0) : min(y + (width + 1) // 2, h),
            max(x - width // 2, 0) : min(x + (width + 1) // 2, w),
        ] = color


def _disc(img: np.ndarray, center: np.ndarray, radius: float, color: tuple[int, ...]) -> None:
    cy, cx = center
    r = int(np.ceil(radius))
    y0, y1 = max(int(cy) - r, 0), min(int(cy) + r + 1, img.shape[0])
    x0, x1 = max(int(cx) - r, 0), min(int(cx) + r + 1, img.shape[1])
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inside = (yy - cy) ** 2 + (xx - cx) ** 2 <= radius**2
    img[y0:y1, x0:x1][inside] = color


def render_rgb(dyn: MinefieldDynamics, index: int = 0, cell: int = 12) -> np.ndarray:
    """RGB frame ``[G*cell+1, G*cell+1, 3]`` uint8 of field ``index``.

    Grid lines, mines (dark discs), the target (green square; in pursuit its
    path in light green), each agent's trail of the current trial (a line in its
    colour), active agents as discs with a black heading tick from the centre,
    and done agents as a cross in their colour.

    Args:
        dyn: the fields' :class:`MinefieldDynamics` (e.g. ``env.dynamics``).
        index: which field of the batch.
        cell: the side of one cell in pixels (>= 4).

    Returns:
        The frame, uint8 ``[G*cell+1, G*cell+1, 3]``.

    Raises:
        ValueError: an ``index`` outside the batch, or ``cell`` below 4.

    Examples:
        >>> from torchrl_falcon.envs import MinefieldEnv, render_rgb
        >>> env = MinefieldEnv(grid_size=8, n_mines=3, seed=0)
        >>> _ = env.reset()
        >>> frame = render_rgb(env.dynamics, cell=12)
        >>> frame.shape, frame.dtype
        ((97, 97, 3), dtype('uint8'))
    """
    index = _check_index(dyn, index)
    if not isinstance(cell, int) or cell < 4:
        raise ValueError(f"cell={cell!r} is invalid: allowed values are integers >= 4")
    s = _snapshot(dyn, index)
    G = dyn.grid_size
    size = G * cell + 1
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    img[::cell, :] = GRID_LINE
    img[:, ::cell] = GRID_LINE

    def centre(rc: np.ndarray) -> np.ndarray:
        return rc * cell + cell / 2.0

    for r, c in np.argwhere(s["mines"]):
        _disc(img, centre(np.array([r, c])), cell * 0.32, MINE)
    if dyn.pursuit:
        tt = s["target_trail"]
        for k in range(len(tt) - 1):
            _line(img, centre(tt[k]), centre(tt[k + 1]), TARGET_TRAIL, max(cell // 6, 1))
    tr, tc = s["target"]
    m = max(cell // 6, 1)
    img[
        tr * cell + 1 + m : (tr + 1) * cell - m + 1, tc * cell + 1 + m : (tc + 1) * cell - m + 1
    ] = TARGET

    trail = s["trail"]
    for i in range(dyn.n_agents):
        color = AGENT_COLORS[i % len(AGENT_COLORS)]
        faded = tuple(int(v + (255 - v) * 0.45) for v in color)
        for k in range(len(trail) - 1):
            _line(img, centre(trail[k, i]), centre(trail[k + 1, i]), faded, max(cell // 6, 1))
    for i in range(dyn.n_agents):
        color = AGENT_COLORS[i % len(AGENT_COLORS)]
        ctr = centre(s["pos"][i])
        if s["active"][i]:
            _disc(img, ctr, cell * 0.38, color)
            tip = ctr + np.array(HEADING_DELTAS[int(s["heading"][i])]) * cell * 0.5
            _line(img, ctr, tip, (0, 0, 0), max(cell // 6, 1))
        else:
            half = cell * 0.35
            for sign in (1, -1):
                _line(
                    img,
                    ctr - np.array([half, sign * half]),
                    ctr + np.array([half, sign * half]),
                    color,
                    max(cell // 5, 1),
                )
    return img


def render_text(dyn: MinefieldDynamics, index: int = 0) -> str:
    """Plain-text view of field ``index`` for terminals.

    ``.`` empty, ``*`` mine, ``T`` target, ``:`` trail of the current trial,
    ``0-9a-z`` active agents (by index), ``x`` a done agent off the target.
    A legend line per agent gives its cell, heading and outcome.

    Args:
        dyn: the fields' :class:`MinefieldDynamics` (e.g. ``env.dynamics``).
        index: which field of the batch.

    Returns:
        The view: a header line, the bordered grid, one legend line per agent.

    Raises:
        ValueError: an ``index`` outside the batch.

    Examples:
        >>> from torchrl_falcon.envs import MinefieldEnv, render_text
        >>> env = MinefieldEnv(grid_size=8, n_mines=3, seed=0)
        >>> _ = env.reset()
        >>> print(render_text(env.dynamics))
        field 0  step 0/30  task navigation
        +--------+
        ...
        +--------+
        0: cell ... heading ...  running
    """
    index = _check_index(dyn, index)
    s = _snapshot(dyn, index)
    G = dyn.grid_size
    grid = np.full((G, G), ".", dtype="<U1")
    for r, c in s["trail"].reshape(-1, 2):
        grid[r, c] = ":"
    grid[s["mines"]] = "*"
    for i in range(dyn.n_agents):
        if not s["active"][i]:
            r, c = s["pos"][i]
            grid[r, c] = "x"
    tr, tc = s["target"]
    grid[tr, tc] = "T"
    for i in range(dyn.n_agents):
        if s["active"][i]:
            r, c = s["pos"][i]
            grid[r, c] = _AGENT_CHARS[i % len(_AGENT_CHARS)]
    lines = [
        f"field {index}  step {int(s['t'])}/{dyn.max_steps}  task {dyn.config.task}",
        "+" + "-" * G + "+",
        *("|" + "".join(row) + "|" for row in grid),
        "+" + "-" * G + "+",
    ]
    for i in range(dyn.n_agents):
        h = int(s["heading"][i])
        lines.append(
            f"{_AGENT_CHARS[i % len(_AGENT_CHARS)]}: cell {tuple(int(v) for v in s['pos'][i])} "
            f"heading {HEADING_NAMES[h]} {_ARROWS[h]}  {Outcome(int(s['outcome'][i])).name.lower()}"
        )
    return "\n".join(lines)
