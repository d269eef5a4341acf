"""Numba backend of :class:`~torchrl_falcon.envs.dynamics.MinefieldDynamics` (CPU only).

At small batches the torch path is per-operator overhead: a step is ~150 tiny torch ops
(~0.5-1 ms at ``num_envs=1``), a reset ~1 ms. Here a step (either ``move_order``), the observation of reset
fields, the action mask and the action checks are each one ``@numba.njit`` call over
numpy views of the dynamics' CPU tensors (``tensor.numpy()`` shares memory), so the torch
tensors stay the single source of truth: the TorchRL and PettingZoo front ends, the
renderer and ``state_dict()`` see the same attributes as with the torch path.

The rules are a line-by-line transcription of the torch path in ``dynamics.py`` (same
lookup tables, so every float is a table entry and bit-identical); the random draws stay
in the dynamics' torch generator (drawn by the caller, passed in), so a seed gives the
same stream on both backends. ``tests/test_fast_dynamics.py`` runs both side by side.

Importing this module imports numba; :func:`numba_available` tells whether that works.
"""

from __future__ import annotations

import operator
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

import torchrl_falcon.numba_cache  # (numba caches to a user folder; must precede @njit)

try:  # numba is a dependency, but the torch path must keep working without it
    import numba

    _IMPORT_ERROR: BaseException | None = None
    torchrl_falcon.numba_cache.notice_first_compile(__file__, "the minefield's numba kernels")
except ImportError as err:  # pragma: no cover - exercised only where numba is missing
    numba = None
    _IMPORT_ERROR = err

if TYPE_CHECKING:
    from .dynamics import MinefieldDynamics

__all__ = ["NumbaBackend", "numba_available", "require_numba"]

# Outcome codes (mirrors dynamics.Outcome; plain ints inside the kernels).
_SUCCESS, _MINE, _COLLISION, _TIMEOUT, _TEAM_CAPTURE = 1, 2, 3, 4, 5


def numba_available() -> bool:
    """Whether numba imports (the numba backend can be used)."""
    return numba is not None


def require_numba() -> None:
    """Raise ``ImportError`` naming the fix when numba cannot be imported."""
    if numba is None:
        raise ImportError(
            "backend='numba' needs the numba package, which failed to import "
            f"({_IMPORT_ERROR}); install it with `pip install 'numba>=0.60'` "
            "(or `pip install -e .`), or use backend='auto' or 'torch'"
        )


def _njit(fn: Any) -> Any:
    # Without numba the module still imports (numba_available() is False); nothing calls these.
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


def _inline(fn: Any) -> Any:
    # Per-agent helpers: inlined into the kernels' loops. A real call passes ~20 arrays,
    # each with a reference-count increment and decrement (measured: ~3x the kernel time).
    return numba.njit(cache=True, nogil=True, inline="always")(fn) if numba is not None else fn


@_inline
def _mine_keys(keys, b, mine_cells, mine_valid, cell_row, cell_col, G):
    """Sonar-table keys of field ``b``'s listed mines into ``keys``; returns how many.

    Once per field, so the per-agent loop has no integer division (``//`` and ``%`` by a
    runtime G cost more than the rest of an observation).
    """
    wide = 2 * G - 1
    count = 0
    for m in range(mine_cells.shape[1]):
        if mine_valid[b, m]:
            keys[count] = (cell_row[mine_cells[b, m]] * wide + cell_col[mine_cells[b, m]]) * 8
            count += 1
    return count


@_inline
def _observe(
    out, near, mine_keys, n_mines, b, i, pos, heading, target, active, agent_sonar, layout, G,
    wall_table, sonar_code_table, bearing_table, range_table, on_target_table, inv_dist,
):
    """Observation of agent ``i`` of field ``b`` into ``out[:]`` (``compute_obs`` for one agent).

    ``mine_keys[:n_mines]`` come from :func:`_mine_keys`; ``active`` is the mask of agents
    the agent sonars sense; ``agent_sonar`` is their reach in cells (0: no agent sonars;
    an agent farther along the ray reads 0); ``near`` is int64 scratch of 6 (5 rays + the "on no ray"
    bucket), passed in to keep allocations out of the agent loop. ``layout`` holds the start
    column of each part (mine sonars, agent sonars, bearing, range; -1: left out, see
    ``MinefieldConfig.obs_parts``). As in the torch path, an object's row of the sonar code
    table is ``object key - agent key``.
    """
    no_hit = G + 1
    wide = 2 * G - 1
    r = pos[b, i, 0]
    c = pos[b, i, 1]
    h = heading[b, i]
    cell = r * G + c
    agent_key = (r * wide + c - ((G - 1) * wide + G - 1)) * 8 - h
    # Mine sonars: nearest listed mine on each ray (the code table says which ray, how
    # far), capped by the distance to the first off-grid cell.
    mo = layout[0]
    if mo >= 0:
        near[:] = no_hit
        for m in range(n_mines):
            code = sonar_code_table[mine_keys[m] - agent_key]
            s = code & 7
            if (code >> 3) < near[s]:
                near[s] = code >> 3
        for s in range(5):
            wall = wall_table[cell * 8 + (h + s - 2) % 8]
            out[mo + s] = inv_dist[min(wall, near[s])]
    if agent_sonar:
        near[:] = no_hit
        for j in range(pos.shape[1]):
            # The agent's own offset (0) lies on no ray, as in the torch path.
            if active[b, j]:
                code = sonar_code_table[(pos[b, j, 0] * wide + pos[b, j, 1]) * 8 - agent_key]
                s = code & 7
                if (code >> 3) < near[s]:
                    near[s] = code >> 3
        ao = layout[1]
        for s in range(5):
            out[ao + s] = inv_dist[near[s]] if near[s] <= agent_sonar else 0.0
    off = (target[b, 0] - r + G - 1) * wide + target[b, 1] - c + G - 1
    bo = layout[2]
    if bo >= 0:
        rel = (bearing_table[off] - h) % 8
        if on_target_table[off]:
            rel = 0
        for k in range(8):
            out[bo + k] = 0.0
        out[bo + rel] = 1.0
    if layout[3] >= 0:
        out[layout[3]] = range_table[off]


@_inline
def _mask_agent(out, cell, heading, active, feasible_table):
    """One agent's action mask: feasible moves; all True when none is (corner) or it is done."""
    row = cell * 8 + heading
    free = not active
    if not free:
        free = True
        for a in range(5):
            if feasible_table[row, a]:
                free = False
    for a in range(5):
        out[a] = free or feasible_table[row, a]


@_inline
def _prey_move(b, tf, cells, still, occupancy, dest8, move_table, mines_flat, prey_rand, GG):
    """Section 4.2: where the prey of field ``b`` (on flat cell ``tf``) moves, or -1.

    One cell in a uniformly random direction of 8: the argmax of the draws
    ``prey_rand[b]`` over the legal moves (on the grid, not onto a mine or a still-active
    agent; ``cells[i]`` is agent i's cell), first index on ties, as torch. -1 when no move
    is legal. ``occupancy`` is zeroed scratch, left zeroed; ``dest8`` scratch of 8.
    """
    n = cells.shape[0]
    for i in range(n):
        if still[i]:
            occupancy[cells[i]] += np.uint8(1)
    any_legal = False
    best = -1.0
    choice = 0
    for d in range(8):
        dd = move_table[tf * 8 + d]
        dest8[d] = dd
        legal = dd != GG and not mines_flat[b, dd] and occupancy[dd] == 0
        score = prey_rand[b, d] if legal else np.float32(-1.0)
        any_legal |= legal
        if d == 0 or score > best:
            best = score
            choice = d
    for i in range(n):
        occupancy[cells[i]] = 0
    return dest8[choice] if any_legal else -1


@_inline
def _finish_field(
    b, still, active, obs, new_obs, new_mask, new_pos, new_heading, new_target, new_active,
    near, mine_keys, mine_cells, mine_valid, cell_row, cell_col, G, agent_sonar, layout, feasible_table,
    wall_table, sonar_code_table, bearing_table, range_table, on_target_table, inv_dist,
    record_trails, trail, target_trail, row,
):
    """The end of a step in field ``b`` (both move orders): the new action masks, the
    observations of the agents that were active (done agents keep theirs frozen) and the
    trail row ``row``."""
    n = new_pos.shape[1]
    for i in range(n):
        _mask_agent(new_mask[b, i], new_pos[b, i, 0] * G + new_pos[b, i, 1], new_heading[b, i], still[i], feasible_table)
    nm = _mine_keys(mine_keys, b, mine_cells, mine_valid, cell_row, cell_col, G)
    for i in range(n):
        if active[b, i]:
            _observe(
                new_obs[b, i], near, mine_keys, nm, b, i, new_pos, new_heading, new_target,
                new_active, agent_sonar, layout, G, wall_table, sonar_code_table, bearing_table,
                range_table, on_target_table, inv_dist,
            )
        else:
            new_obs[b, i, :] = obs[b, i, :]
    if record_trails:
        for i in range(n):
            trail[b, row, i, 0] = new_pos[b, i, 0]
            trail[b, row, i, 1] = new_pos[b, i, 1]
        target_trail[b, row, 0] = new_target[b, 0]
        target_trail[b, row, 1] = new_target[b, 1]


@_njit
def _step_kernel(
    action, pos, heading, target, mines_flat, mine_cells, mine_valid, active, outcome, steps,
    t, terminated, truncated, obs, prey_rand,
    new_pos, new_heading, new_target, new_active, new_outcome, new_steps, new_t,
    new_terminated, new_truncated, new_obs, new_stats_valid, reward, new_mask, trail,
    target_trail, G, max_steps, pursuit, immediate, timeout_pays, agent_sonar, layout, record_trails,
    move_table, stuck_table, wall_table, sonar_code_table, bearing_table, range_table,
    on_target_table, inv_dist, feasible_table, cell_row, cell_col, occupancy,
):
    """One step of every field: ``MinefieldDynamics.step`` after the action checks.

    Reads the old state, writes the ``new_*`` arrays (fresh, so earlier tensors keep
    their values, as with the torch path), the action mask of the new state into
    ``new_mask`` (callers ask for it right after every step) and the trails in place.
    ``occupancy`` is a zeroed uint8 scratch of ``G*G+1`` cells, left zeroed.
    """
    B, n = pos.shape[0], pos.shape[1]
    GG = G * G
    wide = 2 * G - 1
    old_flat = np.empty(n, dtype=np.int64)
    flat = np.empty(n, dtype=np.int64)
    moves = np.empty(n, dtype=np.bool_)
    on_mine = np.empty(n, dtype=np.bool_)
    at_target = np.empty(n, dtype=np.bool_)
    eligible = np.empty(n, dtype=np.bool_)
    collide = np.empty(n, dtype=np.bool_)
    still = np.empty(n, dtype=np.bool_)
    team = np.empty(n, dtype=np.bool_)
    timeout = np.empty(n, dtype=np.bool_)
    dest8 = np.empty(8, dtype=np.int64)
    near = np.empty(6, dtype=np.int64)
    mine_keys = np.empty(mine_cells.shape[1], dtype=np.int64)
    for b in range(B):
        running = False
        for i in range(n):
            running |= active[b, i]
        tb = t[b] + (1 if running else 0)
        new_t[b] = tb
        # All active agents turn and move at once.
        for i in range(n):
            wa = active[b, i]
            pf = pos[b, i, 0] * G + pos[b, i, 1]
            turned = (heading[b, i] + action[b, i] - 2) % 8
            dest = move_table[pf * 8 + turned]
            inside = dest != GG
            stuck = stuck_table[pf * 8 + heading[b, i]]
            mv = wa and inside
            # A stuck agent (corner, facing it) turns in place; a masked move in
            # "noop" mode neither turns nor moves.
            tn = wa and (inside or stuck)
            f = dest if mv else pf
            old_flat[i] = pf
            flat[i] = f
            moves[i] = mv
            new_heading[b, i] = turned if tn else heading[b, i]
            new_pos[b, i, 0] = cell_row[f]
            new_pos[b, i, 1] = cell_col[f]
            new_steps[b, i] = steps[b, i] + (1 if wa else 0)
        tf = target[b, 0] * G + target[b, 1]
        for i in range(n):
            wa = active[b, i]
            om = mines_flat[b, flat[i]] and wa
            at = (flat[i] == tf) and wa and not om
            el = wa and not om and not at
            on_mine[i] = om
            at_target[i] = at
            eligible[i] = el
            if el:
                occupancy[flat[i]] += np.uint8(1)  # uint8, as the torch scatter_add
        for i in range(n):
            collide[i] = eligible[i] and occupancy[flat[i]] >= 2
        for i in range(n):
            occupancy[flat[i]] = 0
        # Swapped cells: i moved onto j's old cell while j moved onto i's old cell.
        for i in range(n):
            if eligible[i] and moves[i] and not collide[i]:
                for j in range(n):
                    if (
                        j != i
                        and eligible[j]
                        and moves[j]
                        and flat[i] == old_flat[j]
                        and flat[j] == old_flat[i]
                    ):
                        collide[i] = True
                        break
        captured = False
        for i in range(n):
            o = outcome[b, i]
            if at_target[i]:
                o = _SUCCESS
            if on_mine[i]:
                o = _MINE
            if collide[i]:
                o = _COLLISION
            new_outcome[b, i] = o
            still[i] = active[b, i] and not (at_target[i] or on_mine[i] or collide[i])
            captured |= at_target[i]
            team[i] = False
        tr0 = target[b, 0]
        tr1 = target[b, 1]
        if pursuit:
            for i in range(n):
                if still[i] and captured:
                    team[i] = True
                    new_outcome[b, i] = _TEAM_CAPTURE
                    still[i] = False
            dest = _prey_move(b, tf, flat, still, occupancy, dest8, move_table, mines_flat, prey_rand, GG)
            if running and not captured and dest >= 0:
                tr0 = cell_row[dest]
                tr1 = cell_col[dest]
        new_target[b, 0] = tr0
        new_target[b, 1] = tr1
        any_still = False
        for i in range(n):
            timeout[i] = still[i] and tb >= max_steps
            if timeout[i]:
                new_outcome[b, i] = _TIMEOUT
                still[i] = False
            new_active[b, i] = still[i]
            any_still |= still[i]
            off = (tr0 - new_pos[b, i, 0] + G - 1) * wide + tr1 - new_pos[b, i, 1] + G - 1
            utility = range_table[off]  # 1 / (1 + rd)
            rw = utility if (still[i] and immediate) else np.float32(0.0)
            if (timeout[i] and timeout_pays) or team[i]:
                rw = utility
            if at_target[i]:
                rw = np.float32(1.0)
            reward[b, i] = rw
            new_terminated[b, i] = terminated[b, i] or at_target[i] or on_mine[i] or collide[i] or team[i]
            new_truncated[b, i] = truncated[b, i] or timeout[i]
        new_stats_valid[b] = running and not any_still
        _finish_field(
            b, still, active, obs, new_obs, new_mask, new_pos, new_heading, new_target, new_active,
            near, mine_keys, mine_cells, mine_valid, cell_row, cell_col, G, agent_sonar, layout, feasible_table,
            wall_table, sonar_code_table, bearing_table, range_table, on_target_table, inv_dist,
            record_trails, trail, target_trail, min(tb, max_steps),
        )


@_njit
def _step_sequential_kernel(
    action, pos, heading, target, mines_flat, mine_cells, mine_valid, active, outcome, steps,
    t, terminated, truncated, obs, turn, prey_rand,
    new_pos, new_heading, new_target, new_active, new_outcome, new_steps, new_t,
    new_terminated, new_truncated, new_obs, new_stats_valid, reward, new_turn, new_mask, trail,
    target_trail, G, max_steps, pursuit, immediate, timeout_pays, agent_sonar, layout, record_trails,
    move_table, stuck_table, wall_table, sonar_code_table, bearing_table, range_table,
    on_target_table, inv_dist, feasible_table, cell_row, cell_col, occupancy,
):
    """One move of the agent whose turn it is, in every field: ``_step_sequential`` after
    the action checks (``move_order="sequential"``).

    Same conventions as :func:`_step_kernel`: reads the old state (``turn`` included),
    writes the ``new_*`` arrays, the new state's action mask and the trails in place;
    ``occupancy`` is a zeroed uint8 scratch of ``G*G+1`` cells, left zeroed.
    """
    B, n = pos.shape[0], pos.shape[1]
    GG = G * G
    wide = 2 * G - 1
    old_flat = np.empty(n, dtype=np.int64)
    new_flat = np.empty(n, dtype=np.int64)
    mover = np.empty(n, dtype=np.bool_)
    on_mine = np.empty(n, dtype=np.bool_)
    at_target = np.empty(n, dtype=np.bool_)
    collide = np.empty(n, dtype=np.bool_)
    still = np.empty(n, dtype=np.bool_)
    team = np.empty(n, dtype=np.bool_)
    timeout = np.empty(n, dtype=np.bool_)
    dest8 = np.empty(8, dtype=np.int64)
    near = np.empty(6, dtype=np.int64)
    mine_keys = np.empty(mine_cells.shape[1], dtype=np.int64)
    for b in range(B):
        tu = turn[b]
        running = False
        for i in range(n):
            running |= active[b, i]
        tf = target[b, 0] * G + target[b, 1]
        # The mover (active, i == turn) turns and moves as in _step_kernel; the others stay.
        # `entered`: the mover's cell after its move unless it hit a mine or the target
        # (the max over movers, as the torch amax; -1 if none moved).
        entered = -1
        for i in range(n):
            pf = pos[b, i, 0] * G + pos[b, i, 1]
            mv = active[b, i] and i == tu
            f = pf
            h = heading[b, i]
            inside = False
            if mv:
                turned = (h + action[b, i] - 2) % 8
                dest = move_table[pf * 8 + turned]
                inside = dest != GG
                if inside:
                    f = dest
                # A stuck agent (corner, facing it) turns in place; a masked move in
                # "noop" mode neither turns nor moves.
                if inside or stuck_table[pf * 8 + h]:
                    h = turned
            old_flat[i] = pf
            mover[i] = mv
            new_heading[b, i] = h
            new_flat[i] = f
            new_pos[b, i, 0] = cell_row[f]
            new_pos[b, i, 1] = cell_col[f]
            new_steps[b, i] = steps[b, i] + (1 if mv else 0)
            om = mv and mines_flat[b, f]
            at = mv and f == tf and not om
            on_mine[i] = om
            at_target[i] = at
            if mv and inside and not om and not at and f > entered:
                entered = f
        # A collision: the mover entered a cell where another active agent stands; both fail.
        any_hit = False
        for i in range(n):
            collide[i] = active[b, i] and not mover[i] and old_flat[i] == entered
            any_hit |= collide[i]
        captured = False
        for i in range(n):
            if mover[i] and any_hit:
                collide[i] = True
            o = outcome[b, i]
            if at_target[i]:
                o = _SUCCESS
            if on_mine[i]:
                o = _MINE
            if collide[i]:
                o = _COLLISION
            new_outcome[b, i] = o
            still[i] = active[b, i] and not (at_target[i] or on_mine[i] or collide[i])
            captured |= at_target[i]
            team[i] = False
        # The next turn: the first still-active agent after the mover, else the first
        # still-active one (the round ends); 0 if none (as torch's argmax of all zeros).
        next_turn = -1
        first_still = -1
        for i in range(n):
            if still[i]:
                if first_still < 0:
                    first_still = i
                if next_turn < 0 and i > tu:
                    next_turn = i
        has_after = next_turn >= 0
        if not has_after:
            next_turn = first_still if first_still >= 0 else 0
        round_end = running and not has_after
        if pursuit:
            for i in range(n):
                if still[i] and captured:
                    team[i] = True
                    new_outcome[b, i] = _TEAM_CAPTURE
                    still[i] = False
        tr0 = target[b, 0]
        tr1 = target[b, 1]
        if pursuit:
            # At the round's end the prey moves (section 4.2), as in _step_kernel; before
            # the timeouts, so a mover that times out on this move still blocks its cell.
            dest = _prey_move(b, tf, new_flat, still, occupancy, dest8, move_table, mines_flat, prey_rand, GG)
            if round_end and not captured and dest >= 0:
                tr0 = cell_row[dest]
                tr1 = cell_col[dest]
        new_target[b, 0] = tr0
        new_target[b, 1] = tr1
        # The mover times out after its max_steps-th move.
        for i in range(n):
            timeout[i] = still[i] and mover[i] and new_steps[b, i] >= max_steps
            if timeout[i]:
                new_outcome[b, i] = _TIMEOUT
                still[i] = False
        any_still = False
        tb = 0
        for i in range(n):
            new_active[b, i] = still[i]
            any_still |= still[i]
            if i == 0 or new_steps[b, i] > tb:
                tb = new_steps[b, i]
            off = (tr0 - new_pos[b, i, 0] + G - 1) * wide + tr1 - new_pos[b, i, 1] + G - 1
            utility = range_table[off]  # 1 / (1 + rd)
            rw = utility if (still[i] and mover[i] and immediate) else np.float32(0.0)
            if (timeout[i] and timeout_pays) or team[i]:
                rw = utility
            if at_target[i]:
                rw = np.float32(1.0)
            reward[b, i] = rw
            new_terminated[b, i] = terminated[b, i] or at_target[i] or on_mine[i] or collide[i] or team[i]
            new_truncated[b, i] = truncated[b, i] or timeout[i]
        new_t[b] = tb  # rounds begun: the most moves of any agent
        new_turn[b] = next_turn if any_still else 0
        new_stats_valid[b] = running and not any_still
        # Trail row k: positions in the k-th round (rewritten by each move of the round).
        _finish_field(
            b, still, active, obs, new_obs, new_mask, new_pos, new_heading, new_target, new_active,
            near, mine_keys, mine_cells, mine_valid, cell_row, cell_col, G, agent_sonar, layout, feasible_table,
            wall_table, sonar_code_table, bearing_table, range_table, on_target_table, inv_dist,
            record_trails, trail, target_trail, min(tb, max_steps),
        )


@_njit
def _reset_kernel(
    idx, cells, mines_flat, mine_cells, mine_valid, target, target_start, pos, heading,
    active, outcome, steps, start_dist, terminated, truncated, t, stats_valid, last_reward,
    obs, trail, target_trail, G, n_mines, agent_sonar, layout,
    wall_table, sonar_code_table, bearing_table, range_table, on_target_table, inv_dist,
    cell_row, cell_col,
):
    """Write the new trials of fields ``idx`` in place (``reset`` after the placement draw).

    ``cells[k]`` is the top-k of the field's uniform scores: agents, target, mines.
    """
    n = pos.shape[1]
    wide = 2 * G - 1
    near = np.empty(6, dtype=np.int64)
    mine_keys = np.empty(mine_cells.shape[1], dtype=np.int64)
    for k in range(idx.shape[0]):
        b = idx[k]
        tc = cells[k, n]
        tr0 = cell_row[tc]
        tr1 = cell_col[tc]
        mines_flat[b, :] = False
        mine_cells[b, :] = 0
        mine_valid[b, :] = False  # columns past n_mines: padding after set_state widened the list
        for m in range(n_mines):
            mc = cells[k, n + 1 + m]
            mines_flat[b, mc] = True
            mine_cells[b, m] = mc
            mine_valid[b, m] = True
        target[b, 0] = tr0
        target[b, 1] = tr1
        target_start[b, 0] = tr0
        target_start[b, 1] = tr1
        t[b] = 0
        stats_valid[b] = False
        for i in range(n):
            r = cell_row[cells[k, i]]
            c = cell_col[cells[k, i]]
            pos[b, i, 0] = r
            pos[b, i, 1] = c
            # Facing the target, snapped to the nearest of the 8 headings.
            heading[b, i] = bearing_table[(tr0 - r + G - 1) * wide + tr1 - c + G - 1]
            active[b, i] = True
            outcome[b, i] = 0
            steps[b, i] = 0
            start_dist[b, i] = max(abs(r - tr0), abs(c - tr1))
            terminated[b, i] = False
            truncated[b, i] = False
            last_reward[b, i] = 0.0
        nm = _mine_keys(mine_keys, b, mine_cells, mine_valid, cell_row, cell_col, G)
        for i in range(n):
            _observe(
                obs[b, i], near, mine_keys, nm, b, i, pos, heading, target, active, agent_sonar,
                layout, G, wall_table, sonar_code_table, bearing_table, range_table, on_target_table,
                inv_dist,
            )
        for row in range(trail.shape[1]):
            for i in range(n):
                trail[b, row, i, 0] = pos[b, i, 0]
                trail[b, row, i, 1] = pos[b, i, 1]
            target_trail[b, row, 0] = tr0
            target_trail[b, row, 1] = tr1


@_njit
def _mask_kernel(pos, heading, active, feasible_table, G, out):
    """``action_mask`` of every agent into ``out [B,n,5]``."""
    for b in range(pos.shape[0]):
        for i in range(pos.shape[1]):
            _mask_agent(out[b, i], pos[b, i, 0] * G + pos[b, i, 1], heading[b, i], active[b, i], feasible_table)


@_njit
def _actions_ok(action, pos, heading, active, feasible_table, G, check_mask):
    """Whether ``check_actions`` would pass: every action in 0..4 and (``check_mask``) allowed."""
    B, n = action.shape[0], action.shape[1]
    for b in range(B):
        for i in range(n):
            if action[b, i] < 0 or action[b, i] >= 5:
                return False
    if check_mask:
        for b in range(B):
            for i in range(n):
                if not active[b, i]:
                    continue
                row = (pos[b, i, 0] * G + pos[b, i, 1]) * 8 + heading[b, i]
                if feasible_table[row, action[b, i]]:
                    continue
                stuck = True
                for a in range(5):
                    if feasible_table[row, a]:
                        stuck = False
                if not stuck:
                    return False
    return True


# The state tensors the kernels read or write.
_STATE = (
    "pos", "heading", "target", "mines", "mine_cells", "mine_valid", "active", "outcome",
    "steps", "t", "terminated", "truncated", "obs", "trail", "target_trail", "target_start",
    "start_dist", "stats_valid", "last_reward", "turn",
)
_STATE_INDEX = {name: k for k, name in enumerate(_STATE)}
# The first 13 are the step kernel's old-state arguments, in its order.
_N_STEP_IN = 13
_POS, _HEADING, _ACTIVE, _TRAIL, _TARGET_TRAIL = 0, 1, 6, 13, 14
_TURN = _STATE_INDEX["turn"]


class NumbaBackend:
    """Drives one :class:`MinefieldDynamics` with the kernels above (its tensors on CPU).

    Holds numpy views of the constant lookup tables and of the state tensors. The state
    views are reused while every state attribute is still the very tensor they were made
    from: the dynamics rebinds its state on every step (this class records the new
    tensors as it binds them) and ``load_state_dict`` binds new tensors (then the
    views are rebuilt). ``tensor.numpy()`` costs ~1 us and a step reads ~15 tensors.
    """

    def __init__(self, dyn: MinefieldDynamics) -> None:
        require_numba()
        if dyn.device.type != "cpu":
            raise ValueError(
                f"backend='numba' is invalid for device={str(dyn.device)!r}: the numba "
                "backend runs on CPU tensors only; allowed: backend='torch' or 'auto'"
            )
        self.G = dyn.grid_size
        self.move_table = dyn._move_table.numpy()
        self.stuck_table = dyn._stuck_table.numpy()
        self.feasible_table = dyn._feasible_table.numpy()
        self.wall_table = dyn._wall_table.numpy()
        self.sonar_code_table = dyn._sonar_code_table.numpy()
        self.bearing_table = dyn._bearing_table.numpy()
        self.range_table = dyn._range_table.numpy()
        self.on_target_table = dyn._on_target_table.numpy()
        self.inv_dist = dyn._inv_dist.numpy()
        self.layout = np.array(dyn.part_offsets, dtype=np.int64)
        self.occupancy = np.zeros(self.G * self.G + 1, dtype=np.uint8)
        cells = np.arange(self.G * self.G + 1, dtype=np.int64)  # + the off-grid sentinel
        self.cell_row, self.cell_col = cells // self.G, cells % self.G
        self._no_prey = np.zeros((dyn.num_envs, 8), dtype=np.float32)  # navigation: unused draws
        self._get_state = operator.attrgetter(*_STATE)
        self._tensors: list[Any] = [None] * len(_STATE)
        self._arrays: list[Any] = [None] * len(_STATE)

    def views(self, dyn: MinefieldDynamics) -> list[np.ndarray]:
        """Numpy views of the state tensors, in ``_STATE`` order (``mines`` as ``[B, G*G]``)."""
        current = self._get_state(dyn)
        if not all(map(operator.is_, current, self._tensors)):
            for k, tensor in enumerate(current):
                if tensor is not self._tensors[k]:
                    self._tensors[k] = tensor
                    self._arrays[k] = tensor.numpy()
            self._arrays[_STATE_INDEX["mines"]] = self._tensors[_STATE_INDEX["mines"]].numpy().reshape(dyn.num_envs, -1)
        return self._arrays

    def _bind(self, dyn: MinefieldDynamics, name: str, array: np.ndarray) -> None:
        """Rebind ``dyn.<name>`` to a new tensor over ``array`` and keep the view."""
        tensor = torch.from_numpy(array)
        setattr(dyn, name, tensor)
        k = _STATE_INDEX[name]
        self._tensors[k], self._arrays[k] = tensor, array

    # ---------------------------------------------------------------- step
    def actions_ok(self, dyn: MinefieldDynamics, action: torch.Tensor, check_mask: bool) -> bool:
        """Whether every action passes the range (and, with ``check_mask``, mask) checks."""
        a = self.views(dyn)
        return bool(
            _actions_ok(
                np.ascontiguousarray(action.numpy()),
                a[_POS],
                a[_HEADING],
                a[_ACTIVE],
                self.feasible_table,
                self.G,
                check_mask,
            )
        )

    def _outputs(
        self, dyn: MinefieldDynamics, old: list[np.ndarray], prey_rand: torch.Tensor | None, turn: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """The arrays a step kernel writes: ``(new state, new target, prey draws, new mask)``.

        Fresh arrays, so tensors handed out earlier keep their values, as with torch
        (``turn``: the sequential kernel's ``turn`` too).
        """
        B, n, D = dyn.num_envs, dyn.n_agents, dyn.obs_dim
        i64, b8 = np.int64, np.bool_
        new = {
            "pos": np.empty((B, n, 2), i64),
            "heading": np.empty((B, n), i64),
            "active": np.empty((B, n), b8),
            "outcome": np.empty((B, n), i64),
            "steps": np.empty((B, n), i64),
            "t": np.empty((B,), i64),
            "terminated": np.empty((B, n), b8),
            "truncated": np.empty((B, n), b8),
            "obs": np.empty((B, n, D), np.float32),
            "stats_valid": np.empty((B,), b8),
            "last_reward": np.empty((B, n), np.float32),
        }
        if turn:
            new["turn"] = np.empty((B,), i64)
        if dyn.pursuit:
            new_target, prey_np = np.empty((B, 2), i64), prey_rand.numpy()
        else:
            # Navigation never rebinds the target (the torch path keeps the same tensor);
            # the kernel rewrites its own values into it.
            new_target, prey_np = old[2], self._no_prey
        return new, new_target, prey_np, np.empty((B, n, 5), b8)

    def _rebind(
        self, dyn: MinefieldDynamics, new: dict[str, np.ndarray], new_target: np.ndarray, mask: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Bind a step kernel's outputs to the dynamics; return (fresh rewards, new mask)."""
        for name, array in new.items():
            self._bind(dyn, name, array)
        if dyn.pursuit:
            self._bind(dyn, "target", new_target)
        return torch.from_numpy(new["last_reward"].copy()), torch.from_numpy(mask)

    def step(
        self, dyn: MinefieldDynamics, action: torch.Tensor, prey_rand: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``MinefieldDynamics.step`` on checked ``[B,n]`` int64 actions.

        Rebinds the dynamics' state; returns fresh rewards ``[B,n]`` and the action mask
        ``[B,n,5]`` of the new state (for the dynamics' mask cache).
        """
        arrays = self.views(dyn)
        old = arrays[:_N_STEP_IN]
        new, new_target, prey_np, mask = self._outputs(dyn, old, prey_rand, turn=False)
        _step_kernel(
            np.ascontiguousarray(action.numpy()), *old, prey_np,
            new["pos"], new["heading"], new_target, new["active"], new["outcome"], new["steps"],
            new["t"], new["terminated"], new["truncated"], new["obs"], new["stats_valid"],
            new["last_reward"], mask, arrays[_TRAIL], arrays[_TARGET_TRAIL],
            self.G, dyn.max_steps, dyn.pursuit, dyn.immediate, dyn.timeout_pays, dyn.agent_sonar_reach,
            self.layout, dyn.config.record_trails, self.move_table, self.stuck_table, self.wall_table,
            self.sonar_code_table, self.bearing_table, self.range_table, self.on_target_table,
            self.inv_dist, self.feasible_table, self.cell_row, self.cell_col, self.occupancy,
        )
        return self._rebind(dyn, new, new_target, mask)

    def step_sequential(
        self, dyn: MinefieldDynamics, action: torch.Tensor, prey_rand: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``MinefieldDynamics._step_sequential`` (``move_order="sequential"``) on checked actions.

        As :meth:`step`: rebinds the dynamics' state (``turn`` too); returns fresh rewards
        ``[B,n]`` and the action mask ``[B,n,5]`` of the new state.
        """
        arrays = self.views(dyn)
        old = arrays[:_N_STEP_IN]
        new, new_target, prey_np, mask = self._outputs(dyn, old, prey_rand, turn=True)
        _step_sequential_kernel(
            np.ascontiguousarray(action.numpy()), *old, arrays[_TURN], prey_np,
            new["pos"], new["heading"], new_target, new["active"], new["outcome"], new["steps"],
            new["t"], new["terminated"], new["truncated"], new["obs"], new["stats_valid"],
            new["last_reward"], new["turn"], mask, arrays[_TRAIL], arrays[_TARGET_TRAIL],
            self.G, dyn.max_steps, dyn.pursuit, dyn.immediate, dyn.timeout_pays, dyn.agent_sonar_reach,
            self.layout, dyn.config.record_trails, self.move_table, self.stuck_table, self.wall_table,
            self.sonar_code_table, self.bearing_table, self.range_table, self.on_target_table,
            self.inv_dist, self.feasible_table, self.cell_row, self.cell_col, self.occupancy,
        )
        return self._rebind(dyn, new, new_target, mask)

    # ---------------------------------------------------------------- reset
    def reset(self, dyn: MinefieldDynamics, idx: np.ndarray, cells: torch.Tensor) -> None:
        """Write the trials placed by ``cells`` (``[k, n+1+M]`` cell indices) into fields ``idx``."""
        a = dict(zip(_STATE, self.views(dyn), strict=True))
        _reset_kernel(
            idx, cells.numpy(), a["mines"], a["mine_cells"], a["mine_valid"], a["target"],
            a["target_start"], a["pos"], a["heading"], a["active"], a["outcome"], a["steps"],
            a["start_dist"], a["terminated"], a["truncated"], a["t"], a["stats_valid"],
            a["last_reward"], a["obs"], a["trail"], a["target_trail"], self.G, dyn.n_mines,
            dyn.agent_sonar_reach, self.layout, self.wall_table,
            self.sonar_code_table, self.bearing_table, self.range_table, self.on_target_table,
            self.inv_dist, self.cell_row, self.cell_col,
        )

    # ---------------------------------------------------------------- mask
    def action_mask(self, dyn: MinefieldDynamics) -> torch.Tensor:
        """``[B,n,5]`` bool action mask of the current state (a new tensor)."""
        out = np.empty((dyn.num_envs, dyn.n_agents, 5), dtype=np.bool_)
        a = self.views(dyn)
        _mask_kernel(a[_POS], a[_HEADING], a[_ACTIVE], self.feasible_table, self.G, out)
        return torch.from_numpy(out)
