"""Fused CPU kernels (numba) for TD-FALCON: one compiled call per decision.

The eager torch path of :class:`~torchrl_falcon.td_falcon.TDFalcon` runs about 280 tiny
torch operators per decision (act + update); at a few us each that, not arithmetic, is
the cost up to thousands of nodes. The kernels here do the same work in one call per
``act`` and one per ``update``:

* ``act``: Q(s, a) for every action (choice eq. 1 per action, winner eq. 2 with the
  module's tie-breaking, readout eq. 3 of the reward template) and epsilon-greedy (3.1);
* ``update``: Q(s', .), the TD target (eqs. 6-8), then learning (S, one-hot A,
  (Q_new, 1 - Q_new)): choice (1), search with vigilance and mismatch reset (2, 4, match
  tracking optional), template learning (5) or a new node, ``max_nodes`` and
  ``capacity_policy``, ``active`` networks;
* ``update_and_act``: the two above in one call (``k_step``), for the sense-act-learn cycle;
* ``q_values`` on a big batch ``[N, B, D]``: one pass over the nodes per query, the
  min-sum (eq. 1's overlaps) fused with the choice terms and the running argmax; nothing of
  shape ``[B, nodes, dims]`` is built.

Exactness. The results are bitwise those of the torch path, not merely close: every float
operation is the torch path's, in the same dtype and order. Two details make that work:

* torch sums a row (``x.sum(-1)``, e.g. the L1 norm ``|x ^ w|``) with a vectorised cascade
  (lanes of the CPU vector width, ILP accumulators, a scalar tail), not left to right.
  :func:`torch_sum_plan` writes that order down as a small program of adds; the kernels
  execute it, and :func:`calibrate_lanes` checks at first use, against torch itself on
  random rows, which lane count this torch build uses (no match: see below);
* Python floats are cast to the tensor dtype before use, as torch does with scalars, and
  the kernels never mix in a float64 literal (``error_model="numpy"`` keeps 0/0 = nan, as
  the torch path's unguarded vigilance quotient gives).

So with ``tie_break="index"`` the two backends take the same decisions, node for node; the
tests check it on long streams. Where calibration finds no match (another CPU or torch
build), the kernels run in their own order (``FALLBACK_LANES``) and warn once
(``ORDER_WARNING``): decisions may then differ from the torch path's in the last ulp. With ``tie_break="random"`` ties are broken uniformly at
random in both, but from another stream: the kernels' splitmix64 generator is seeded per
call from two uniforms drawn from the module's torch generator, so all random state stays
in ``FusionART.generator`` (checkpoints and resume unchanged). The epsilon-greedy draws
are exactly the torch path's (same calls, shapes and order), so exploration decisions
coincide too.

Node tables. Besides the module's buffers (``weight``, ``weight_norm``, ``num_nodes``,
written in place through numpy views), the backend keeps a node-minor copy of the
templates and per-node terms (``[N, rows, capacity]``: state templates, action and reward
templates, norms, the action and unpresented-reward choice terms, the Q readout) so every
loop over nodes is a contiguous, vectorisable pass, and the state scans of the last two
states (like the torch path's scan cache). They are derived caches, rebuilt when the
module's buffer key changes (another writer: torch learning, ``insert_nodes``,
``load_state_dict``, weight sync) and patched by the kernels' own learning, which then
writes a fresh token into the module so every torch-side cache sees the change.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

import torchrl_falcon.numba_cache  # (numba caches to a user folder; must precede @njit)
from torchrl_falcon.validation import as_bool_flags, broadcasts_to, laid_out

try:
    import numba
    from numba import types as _nbtypes
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic
    from numba.extending import overload as _overload

    NUMBA_AVAILABLE = True
    NUMBA_IMPORT_ERROR: str | None = None
    torchrl_falcon.numba_cache.notice_first_compile(__file__, "FALCON's numba kernels")
except ImportError as _exc:  # the torch path works without numba
    NUMBA_AVAILABLE = False
    NUMBA_IMPORT_ERROR = str(_exc)

from torchrl_falcon.backend import FalconSpec, Transition
from torchrl_falcon.fusion_art import CapacityError, FusionART

NUMBA_MISSING = (
    "backend='numba' needs the numba package, which is not importable here ({err}); install it "
    "(pip install numba, the version pinned in constraints.txt) or use backend='auto'/'torch'"
)

# Status codes returned by the kernels.
OK, BAD_INPUT, EXPLORE, NEED_GROW, CAPACITY, NEED_DRAWS = 0, 1, 2, 3, 4, 5
ACTED = 8  # k_step: the update is done, plus the act's status
_CYCLE_ARGS = 17  # k_cycle's fixed addresses and sizes (NumbaBackend.bind_cycle)

# Plan opcodes: r[d] = min(x[a], w[a]); r[d] += min(x[a], w[a]); r[d] += r[a]; r[d] = r[a].
_SET_MIN, _ADD_MIN, _ADD_REG, _SET_REG = 0, 1, 2, 3

# Integer config slots (``ci``).
(_K, _G, _A, _W, _WS, _D, _TIE_RANDOM, _MT, _PV, _QMID, _BOUNDED, _SARSA, _MAXN, _FREEZE, _OFF_A, _OFF_R,
 _N, _RA, _RR, _RN, _RAT, _RRT, _RQ, _NS, _NOPS, _FAILR, _QSCALED, _MEAN, _SUCR, _XOVER) = range(30)
_CI_LEN = 30
# Float scalar slots (``sc``).
_ONE, _ZERO, _HALF, _NEGINF, _TINY, _INITQ, _DISC, _TDA, _MTEPS, _ANORM, _QLO, _QHI, _QSCALE, _QINV, _SUCT = range(15)
# Per-dim template learning codes (``fuzzy``): eq. (5)'s fuzzy AND, "average", "mean".
_L_AVG, _L_FUZZY, _L_MEAN = 0, 1, 2
# Packed-buffer header (``_Packed``): array ids (5 slots each: offset, dims), then the node buffers' addresses and shapes.
(_P_TAB, _P_CHAN, _P_SC, _P_SX, _P_SXE, _P_SNORM, _P_SO, _P_TMP, _P_BMX, _P_REGS, _P_REGS1, _P_QBUF, _P_XF, _P_BETA,
 _P_CI, _P_OPS, _P_PO, _P_OFF, _P_SRC, _P_COMP, _P_FUZZY, _P_META, _P_FLAGS, _P_INFO, _P_IBUF, _P_PB, _P_RS) = range(27)
_P_FLOAT = range(_P_TAB, _P_CI)  # arrays in F (and T); the rest are in I
_P_ADDR = 5 * 27  # weight, weight_norm, num_nodes, node_count addresses; N, capacity, W, K; node_count's shape
_HDR = _P_ADDR + 10


def torch_sum_plan(n: int, lanes: int) -> list[tuple[int, int, int]]:
    """The order in which torch's CPU ``sum(-1)`` adds a contiguous row of ``n`` values.

    ATen's ``cascade_sum`` (SumKernel.cpp): a row of at least ``lanes`` elements (the
    vector width) is summed as ``lanes`` vector lanes, each over 4 ILP accumulators, then
    the scalar tail and the lanes are added into one accumulator; a shorter row uses 4
    scalar ILP accumulators. Registers: 0 the result, 1-4 the ILP accumulators. Adds of a
    known zero are left out (``0 + x`` is ``x`` exactly). Rows long enough for the
    multi-level cascade (``n >= 64 * lanes``) are not supported.
    """
    ops: list[tuple[int, int, int]] = []
    zero = [True] * 5

    def add_elem(r: int, e: int) -> None:
        ops.append((_SET_MIN if zero[r] else _ADD_MIN, r, e))
        zero[r] = False

    def add_reg(r: int, s: int) -> None:
        if zero[s]:
            return
        ops.append((_SET_REG if zero[r] else _ADD_REG, r, s))
        zero[r] = False

    if n >= lanes:
        nvec = n // lanes
        ilp = nvec // 4
        if ilp >= 16:
            raise NotImplementedError(f"rows of {n} >= 64 x {lanes} elements use torch's multi-level cascade")
        for e in range(nvec * lanes, n):
            add_elem(0, e)
        for lane in range(lanes):
            for r in range(1, 5):
                zero[r] = True
            for i in range(ilp):
                for k in range(4):
                    add_elem(1 + k, (4 * i + k) * lanes + lane)
            for i in range(ilp * 4, nvec):
                add_elem(1, i * lanes + lane)
            for k in range(1, 4):
                add_reg(1, 1 + k)
            add_reg(0, 1)
    else:
        ilp = n // 4
        for i in range(ilp):
            for k in range(4):
                add_elem(1 + k, 4 * i + k)
        for i in range(ilp * 4, n):
            add_elem(1, i)
        for k in range(1, 4):
            add_reg(1, 1 + k)
        add_reg(0, 1)
    return ops


# Macro ops executed by the kernels: [op, d, m, e0, e1, e2, e3] with m <= 4 elements e_i,
# mi = min(x[e_i], w[e_i]): SEQ0 d = ((m0 + m1) + ...); SEQ d = ((d + m0) + m1) + ...;
# GRP d = d + ((m0 + m1) + ...); ADDR d = d + r[e0]; SETR d = r[e0]. One pass over the
# nodes per macro op instead of one per add: the scan is bound by those passes.
_SEQ0, _SEQ, _GRP, _ADDR, _SETR = 0, 1, 2, 3, 4


def macro_plan(ops: list[tuple[int, int, int]]) -> list[list[int]]:
    """Fold a :func:`torch_sum_plan` into macro ops (same adds, same order)."""
    runs: list[list] = []  # [kind, reg, elems] with kind "fresh"/"acc", or ["reg", op, d, s]
    for op, d, a in ops:
        if op in (_SET_MIN, _ADD_MIN):
            if op == _ADD_MIN and runs and runs[-1][0] in ("fresh", "acc") and runs[-1][1] == d and len(runs[-1][2]) < 4:
                runs[-1][2].append(a)
            else:
                runs.append(["fresh" if op == _SET_MIN else "acc", d, [a]])
        else:
            runs.append(["reg", op, d, a])
    out: list[list[int]] = []
    i = 0
    while i < len(runs):
        r = runs[i]
        nxt = runs[i + 1] if i + 1 < len(runs) else None
        if (r[0] == "fresh" and r[1] != 0 and nxt is not None and nxt[0] == "reg" and nxt[1] == _ADD_REG
                and nxt[3] == r[1] and (i + 2 >= len(runs) or runs[i + 2][0] != "acc" or runs[i + 2][1] != r[1])):
            out.append([_GRP, nxt[2], len(r[2]), *r[2], *([0] * (4 - len(r[2])))])  # d += (lane sum)
            i += 2
            continue
        if r[0] == "reg":
            out.append([_ADDR if r[1] == _ADD_REG else _SETR, r[2], 0, r[3], 0, 0, 0])
        else:
            out.append([_SEQ0 if r[0] == "fresh" else _SEQ, r[1], len(r[2]), *r[2], *([0] * (4 - len(r[2])))])
        i += 1
    return out


def _plan_numpy(ops: list[tuple[int, int, int]], x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Run a plan on rows ``w [J, n]`` against ``x [n]`` with numpy (calibration only)."""
    regs = np.zeros((5, w.shape[0]), dtype=w.dtype)
    for op, d, a in ops:
        if op == _SET_MIN:
            regs[d] = np.minimum(x[a], w[:, a])
        elif op == _ADD_MIN:
            regs[d] = regs[d] + np.minimum(x[a], w[:, a])
        elif op == _ADD_REG:
            regs[d] = regs[d] + regs[a]
        else:
            regs[d] = regs[a]
    return regs[0]


_LANES: dict[torch.dtype, int | None] = {}

# When no lane count reproduces torch's order (another CPU or torch build), the kernels sum
# in this one, their own: decisions may then differ from the torch path's in the last ulp
# of a choice value (a near-tie), which is said once (ORDER_WARNING), not silently.
FALLBACK_LANES = 8
ORDER_WARNING = (
    "numba backend: no summation order reproducing torch's sum bitwise was found for this CPU/torch build "
    "({dtype}); the fused kernels sum in their own order, so their decisions may differ from the torch path "
    "in the last ulp (near-ties). They are still used (~30x faster); set falcon.backend=torch for bitwise torch results"
)
_ORDER_WARNED: set[torch.dtype] = set()


def calibrate_lanes(dtype: torch.dtype, widths: range = range(1, 72)) -> int | None:
    """Lane count for which :func:`torch_sum_plan` reproduces torch's min-sum bitwise (None: none does).

    Checked once per dtype and process, on random rows of widely spread magnitudes (where a
    different summation order rounds differently) for every width in ``widths``.
    """
    if dtype in _LANES:
        return _LANES[dtype]
    rng = np.random.default_rng(12345)
    found = None
    for lanes in (8, 16, 4, 32):
        ok = True
        for n in widths:
            if n >= 64 * lanes:
                continue
            x = torch.from_numpy((rng.random(n) ** 3 * np.exp(rng.normal(0, 3, n))).clip(0, 1)).to(dtype)
            w = torch.from_numpy((rng.random((24, n)) ** 3 * np.exp(rng.normal(0, 3, (24, n)))).clip(0, 1)).to(dtype)
            ref = torch.minimum(x.unsqueeze(0).unsqueeze(0), w.unsqueeze(0)).sum(-1)[0].numpy()
            plain = w.sum(-1).numpy()
            plan = torch_sum_plan(n, lanes)
            wn = w.numpy()
            if not (np.array_equal(ref, _plan_numpy(plan, x.numpy(), wn)) and np.array_equal(plain, _plan_numpy(plan, np.ones(n, wn.dtype), wn))):
                ok = False
                break
        if ok:
            found = lanes
            break
    _LANES[dtype] = found
    return found


# ============================================================================ kernels
if NUMBA_AVAILABLE:
    _jit = numba.njit(cache=True, error_model="numpy", nogil=True)

    @_intrinsic
    def _voidptr(typingctx: Any, addr: Any) -> Any:
        """An integer address (``tensor.data_ptr()``) as a void pointer, for ``numba.carray``.

        Taking ``tensor.numpy()`` of each small input costs about 1.5 us per tensor; the
        address costs 0.15 us. The caller checks dtype, device, contiguity and size.
        """
        sig = _nbtypes.voidptr(addr)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.inttoptr(args[0], _cgutils.voidptr_t)

        return sig, codegen

    @_jit
    def _rand(rs):  # splitmix64 -> uniform in [0, 1)
        z = rs[0] + np.uint64(0x9E3779B97F4A7C15)
        rs[0] = z
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)

    @_jit
    def _seed(rs, u0, u1):
        rs[0] = np.uint64(int(u0 * 16777216.0)) * np.uint64(16777216) + np.uint64(int(u1 * 16777216.0)) + np.uint64(1)

    @_jit
    def _plan_row(ops, p0, p1, x, xo, y, yo, r):
        """torch-order sum of min(x[xo + e], y[yo + e]) (``y is x``: the plain sum); macro ops."""
        for p in range(p0, p1):
            op = ops[p, 0]
            d = ops[p, 1]
            m = ops[p, 2]
            if op >= 3:
                if op == 3:
                    r[d] = r[d] + r[ops[p, 3]]
                else:
                    r[d] = r[ops[p, 3]]
                continue
            e = ops[p, 3]
            v = min(x[xo + e], y[yo + e])
            if op == 1:
                v = r[d] + v
            for t in range(1, m):
                e = ops[p, 3 + t]
                v = v + min(x[xo + e], y[yo + e])
            if op == 2:
                v = r[d] + v
            r[d] = v
        return r[0]

    @_jit
    def _pass(op, m, rd, xe, xo, tabn, trow, e0, e1, e2, e3, j0, c):
        """One macro op over nodes j0..j0+c (slices, not offset indices: numba vectorises only then)."""
        x0 = xe[xo + e0]
        w0 = tabn[trow + e0, j0 : j0 + c]
        if m == 1:
            if op == 0:
                for i in range(c):
                    rd[i] = min(x0, w0[i])
            else:
                for i in range(c):
                    rd[i] = rd[i] + min(x0, w0[i])
            return
        x1 = xe[xo + e1]
        w1 = tabn[trow + e1, j0 : j0 + c]
        if m == 2:
            if op == 0:
                for i in range(c):
                    rd[i] = min(x0, w0[i]) + min(x1, w1[i])
            elif op == 1:
                for i in range(c):
                    rd[i] = (rd[i] + min(x0, w0[i])) + min(x1, w1[i])
            else:
                for i in range(c):
                    rd[i] = rd[i] + (min(x0, w0[i]) + min(x1, w1[i]))
            return
        x2 = xe[xo + e2]
        w2 = tabn[trow + e2, j0 : j0 + c]
        if m == 3:
            if op == 0:
                for i in range(c):
                    rd[i] = (min(x0, w0[i]) + min(x1, w1[i])) + min(x2, w2[i])
            elif op == 1:
                for i in range(c):
                    rd[i] = ((rd[i] + min(x0, w0[i])) + min(x1, w1[i])) + min(x2, w2[i])
            else:
                for i in range(c):
                    rd[i] = rd[i] + ((min(x0, w0[i]) + min(x1, w1[i])) + min(x2, w2[i]))
            return
        x3 = xe[xo + e3]
        w3 = tabn[trow + e3, j0 : j0 + c]
        if op == 0:
            for i in range(c):
                rd[i] = ((min(x0, w0[i]) + min(x1, w1[i])) + min(x2, w2[i])) + min(x3, w3[i])
        elif op == 1:
            for i in range(c):
                rd[i] = (((rd[i] + min(x0, w0[i])) + min(x1, w1[i])) + min(x2, w2[i])) + min(x3, w3[i])
        else:
            for i in range(c):
                rd[i] = rd[i] + (((min(x0, w0[i]) + min(x1, w1[i])) + min(x2, w2[i])) + min(x3, w3[i]))

    @_jit
    def _plan_nodes(ops, p0, p1, xe, xo, tabn, trow, cnt, out, regs):
        """out[j] = torch-order sum_e min(xe[xo + e], tabn[trow + e, j]) for j < cnt, vectorised over j."""
        ch = regs.shape[1]
        for j0 in range(0, cnt, ch):
            c = min(ch, cnt - j0)
            for p in range(p0, p1):
                op = ops[p, 0]
                rd = regs[ops[p, 1], :c]
                if op >= 3:
                    rs_ = regs[ops[p, 3], :c]
                    if op == 3:
                        for i in range(c):
                            rd[i] = rd[i] + rs_[i]
                    else:
                        for i in range(c):
                            rd[i] = rs_[i]
                    continue
                _pass(op, ops[p, 2], rd, xe, xo, tabn, trow, ops[p, 3], ops[p, 4], ops[p, 5], ops[p, 6], j0, c)
            r0 = regs[0, :c]
            o = out[j0 : j0 + c]
            for i in range(c):
                o[i] = r0[i]

    @_jit
    def _set_node(n, j, w, wn, tab, ci, chan, sc):
        """Node table column j of network n from the buffers (templates, norms, choice terms, Q)."""
        ws = ci[_WS]
        na = ci[_A]
        g = ci[_G]
        oa = ci[_OFF_A]
        orr = ci[_OFF_R]
        for e in range(ws):
            tab[n, e, j] = w[n, j, e]
        for a in range(na):
            tab[n, ci[_RA] + a, j] = w[n, j, oa + a]
        w0 = w[n, j, orr]
        w1 = w[n, j, orr + 1]
        tab[n, ci[_RR], j] = w0
        tab[n, ci[_RR] + 1, j] = w1
        for k in range(ci[_K]):
            tab[n, ci[_RN] + k, j] = wn[n, j, k]
        ga = chan[1, g]
        aa = chan[0, g]
        for a in range(na):
            # eq. (1) action term gamma_a |e_a ^ w_ja| / (alpha_a + |w_ja|); |e_a ^ w_j| = w_ja exactly
            tab[n, ci[_RAT] + a, j] = (ga * w[n, j, oa + a]) / (aa + wn[n, j, g])
        gr = chan[1, g + 1]
        # unpresented reward channel (all ones, the paper's N): |1 ^ w_r| = w_r0 + w_r1
        tab[n, ci[_RRT], j] = (gr * (w0 + w1)) / (chan[0, g + 1] + wn[n, j, g + 1])
        qr = sc[_HALF] * ((w0 + sc[_ONE]) - w1) if ci[_QMID] == 1 else w0
        if ci[_QSCALED] == 1:
            qr = sc[_QLO] + sc[_QSCALE] * qr  # q_range units (TDFalcon._raw_q)
        tab[n, ci[_RQ], j] = qr

    @_jit
    def build_tables(w, wn, cnt, tab, ci, chan, sc):
        for n in range(cnt.shape[0]):
            for j in range(cnt[n]):
                _set_node(n, j, w, wn, tab, ci, chan, sc)

    @_jit
    def _encode(x, n, xe, ci, src, comp, one):
        for e in range(ci[_WS]):
            v = x[n, src[e]]
            xe[e] = one - v if comp[e] == 1 else v

    @_jit
    def _scan_slot(n, s, cnt, tab, ci, ops, po, off, sxe, snorm, so, regs, regs1):
        """State overlaps |x_g ^ w_jg| of slot s (eq. 1) and the input norms |x_g| (eq. 4)."""
        xe = sxe[n, s]
        tabn = tab[n]
        for g in range(ci[_G]):
            snorm[n, s, g] = _plan_row(ops, po[g], po[g + 1], xe, off[g], xe, off[g], regs1)
            _plan_nodes(ops, po[g], po[g + 1], xe, off[g], tabn, off[g], cnt[n], so[n, s, g], regs)

    @_jit
    def _slot_for(x, avoid, cnt, tab, ci, ops, po, off, src, comp, sc, sx, sxe, snorm, so, meta, regs, regs1):
        """The scan slot holding state x [N, D] (scanning it into the least recent slot if none)."""
        nslots = ci[_NS]
        nn = ci[_N]
        d = ci[_D]
        meta[2 * nslots] += 1
        for s in range(nslots):
            if meta[s] == 1:
                same = True
                for n in range(nn):
                    for i in range(d):
                        if sx[n, s, i] != x[n, i]:
                            same = False
                            break
                    if not same:
                        break
                if same:
                    meta[nslots + s] = meta[2 * nslots]
                    return s
        # victim: an empty slot, else the least recently used one (never ``avoid``)
        best = -1
        for s in range(nslots):
            if s == avoid:
                continue
            if best < 0 or (meta[best] == 1 and (meta[s] == 0 or meta[nslots + s] < meta[nslots + best])):
                best = s
        s = best
        for n in range(nn):
            for i in range(d):
                sx[n, s, i] = x[n, i]
            _encode(x, n, sxe[n, s], ci, src, comp, sc[_ONE])
            _scan_slot(n, s, cnt, tab, ci, ops, po, off, sxe, snorm, so, regs, regs1)
        meta[s] = 1
        meta[nslots + s] = meta[2 * nslots]
        return s

    # Eqs. (1) and (4): the one compiled copy of each (scalars; numba inlines them in the loops).
    @_jit
    def _term(gm, o, den):
        """Eq. (1), one channel's term gamma_k |x_k ^ w_jk| / (alpha_k + |w_jk|): o = the overlap, den = the denominator."""
        return (gm * o) / den

    @_jit
    def _match(o, den):
        """Eq. (4)'s match |x_k ^ w_jk| / |x_k|: o = the overlap, den = the input norm (or its guarded max(|x|, tiny))."""
        return o / den

    @_jit
    def _match_ok(o, den, rho):
        """Eq. (4): the match passes vigilance rho (a nan match, 0 / 0, fails)."""
        return _match(o, den) >= rho

    @_jit
    def _group_vigilance(o, nx, rho, tiny, cnt_n, pb):
        """Clear pb[j] for the nodes failing vigilance rho on one channel (overlaps o, input norm nx, eq. 4).

        |x| = 0 (an all-zero, uncoded state group) matches every node; ``tiny`` > 0 divides by
        max(|x|, tiny) (FusionART's guarded quotient), 0 by |x|.
        """
        if rho <= 0 or not nx > 0:
            return
        den = max(nx, tiny)
        for j in range(cnt_n):
            if not _match_ok(o[j], den, rho):
                pb[j] = 0

    @_jit
    def _vigilance(n, s, g0, cnt_n, g, chan, so, snorm, aw, anorm, orr, rnorm, tiny, pb):
        """Clear pb[j] for nodes failing vigilance (eq. 4) on state groups g0.., the action and the reward channel.

        A state group with |x| = 0 (all-zero, uncoded) matches every node. ``tiny`` (of the
        weights' dtype) > 0: divide by max(|x|, tiny), a reward |x| = 0 matching too (the sorted
        search's guarded quotient, FusionART._channel_match); 0: divide by |x| (the update
        path's, FusionART._matches with positive norms).
        """
        for gg in range(g0, g):
            _group_vigilance(so[n, s, gg], snorm[n, s, gg], chan[2, gg], tiny, cnt_n, pb)
        _group_vigilance(aw, anorm, chan[2, g], tiny, cnt_n, pb)  # |one-hot a| = 1 > 0
        rho = chan[2, g + 1]
        if rho > 0 and (rnorm > 0 or tiny == 0):
            # the reward field (r, 1 - r) has norm 1; tiny = 0 (the update path) divides by it unguarded
            rden = max(rnorm, tiny)
            for j in range(cnt_n):
                if not _match_ok(orr[j], rden, rho):
                    pb[j] = 0

    @_jit
    def _group_term(first, cnt_n, gm, o, al, nr, st):
        """st = (first) or st += gamma_g |x_g ^ w_jg| / (alpha_g + |w_jg|) over the committed nodes (eq. 1, one state group)."""
        if first:
            for j in range(cnt_n):
                st[j] = _term(gm, o[j], al + nr[j])
        else:
            for j in range(cnt_n):
                st[j] = st[j] + _term(gm, o[j], al + nr[j])

    @_jit
    def _state_term(cnt_n, ci, chan, tabn, so_, xn, st):
        """sum_g gamma_g |x_g ^ w_jg| / (alpha_g + |w_jg|) per node into st (so_ [G, cap]: the state's
        overlaps, xn [G] its group norms); returns (present, uncommitted term)."""
        has = False
        su = chan[0, 0] - chan[0, 0]
        for g in range(ci[_G]):
            gm = chan[1, g]
            if gm == 0:
                continue
            o = so_[g]
            nr = tabn[ci[_RN] + g]
            al = chan[0, g]
            tu = _term(gm, xn[g], al + chan[3, g])
            _group_term(not has, cnt_n, gm, o, al, nr, st)
            su = tu if not has else su + tu
            has = True
        return has, su

    @_jit
    def _combine(cnt_n, has_s, st, ga, at, gr, rt, out):
        """eq. (1) summed in channel order (state groups, action, reward), skipping gamma = 0."""
        if has_s and ga != 0 and gr != 0:
            for j in range(cnt_n):
                out[j] = (st[j] + at[j]) + rt[j]
        elif has_s and ga != 0:
            for j in range(cnt_n):
                out[j] = st[j] + at[j]
        elif has_s and gr != 0:
            for j in range(cnt_n):
                out[j] = st[j] + rt[j]
        elif has_s:
            for j in range(cnt_n):
                out[j] = st[j]
        elif ga != 0 and gr != 0:
            for j in range(cnt_n):
                out[j] = at[j] + rt[j]
        elif ga != 0:
            for j in range(cnt_n):
                out[j] = at[j]
        else:
            for j in range(cnt_n):
                out[j] = rt[j]

    @_jit
    def _combine1(has_s, s_, ga, a_, gr, r_):
        if has_s and ga != 0 and gr != 0:
            return (s_ + a_) + r_
        if has_s and ga != 0:
            return s_ + a_
        if has_s and gr != 0:
            return s_ + r_
        if has_s:
            return s_
        if ga != 0 and gr != 0:
            return a_ + r_
        if ga != 0:
            return a_
        return r_

    @_jit
    def _argmax_ties(tt, tti, cnt, tu, tie_random, rs, bmx):
        """Winner of eq. (2): index in 0..cnt of the largest of tt[0..cnt) and tu (the uncommitted node, index cnt).

        Ties: the lowest index, or uniformly at random. The choice values are >= 0 or -inf, so
        their bit patterns (``tti``, an integer view of ``tt``) order like the floats; integer
        max reductions vectorise (float ones would need fast-math), so a first pass takes the
        maximum per block of 256 nodes, and only the first block holding it is searched.
        """
        if cnt == 0:
            return 0
        bs = 256
        nb = (cnt + bs - 1) // bs
        for b in range(nb):
            blk = tti[b * bs : min(cnt, b * bs + bs)]
            m = blk[0]
            for i in range(1, blk.shape[0]):
                m = max(m, blk[i])
            bmx[b] = m
        best = bmx[0]
        for b in range(1, nb):
            best = max(best, bmx[b])
        first = -1
        for b in range(nb):
            if bmx[b] == best:
                blk = tti[b * bs : min(cnt, b * bs + bs)]
                for i in range(blk.shape[0]):
                    if blk[i] == best:
                        first = b * bs + i
                        break
                break
        bestf = tt[first]
        if tu > bestf:
            return cnt
        if not tie_random:
            return first
        c = 1 if tu == bestf else 0
        for b in range(nb):
            if bmx[b] == best:
                blk = tti[b * bs : min(cnt, b * bs + bs)]
                for i in range(blk.shape[0]):
                    c += 1 if blk[i] == best else 0
        if c == 1:
            return first
        k = int(_rand(rs) * c)
        for j in range(first, cnt):
            if tti[j] == best:
                if k == 0:
                    return j
                k -= 1
        return cnt

    @_jit
    def _q_row(cnt_n, ci, chan, sc, tabn, so_, xn, tmp, tmpi, bmx, pb, rs, qrow):
        """Q(s, a) for every action of one network (eqs. 1-3; predict vigilance, eq. 4) into qrow [A].

        ``so_`` [G, cap]: the state's overlaps |x_g ^ w_jg| with the nodes, ``xn`` [G] its group
        norms (a scan slot, or a batched query's scratch). The one Q path: act, update and
        the batched q_values all call it.
        """
        g = ci[_G]
        st = tmp[0]
        tt = tmp[1]
        has_s, su = _state_term(cnt_n, ci, chan, tabn, so_, xn, st)
        ga = chan[1, g]
        gr = chan[1, g + 1]
        atu = _term(ga, sc[_ONE], chan[0, g] + chan[3, g])
        rtu = _term(gr, chan[3, g + 1], chan[0, g + 1] + chan[3, g + 1])
        tu = _combine1(has_s, su, ga, atu, gr, rtu)
        pv = ci[_PV]
        neginf = sc[_NEGINF]
        if pv == 2:
            # predict vigilance on the state groups (the uncommitted node passes)
            for j in range(cnt_n):
                pb[j] = 1
            for gg in range(g):
                _group_vigilance(so_[gg], xn[gg], chan[2, gg], sc[_ZERO], cnt_n, pb)
        rt = tabn[ci[_RRT]]
        tie_random = ci[_TIE_RANDOM] == 1
        rho_a = chan[2, g]
        anorm = sc[_ANORM]
        for a in range(ci[_A]):
            _combine(cnt_n, has_s, st, ga, tabn[ci[_RAT] + a], gr, rt, tt)
            if pv >= 1:
                aw = tabn[ci[_RA] + a]
                for j in range(cnt_n):
                    if not _match_ok(aw[j], anorm, rho_a) or (pv == 2 and pb[j] == 0):
                        tt[j] = neginf
            win = _argmax_ties(tt, tmpi[1], cnt_n, tu, tie_random, rs, bmx)
            qrow[a] = sc[_INITQ] if win == cnt_n else tabn[ci[_RQ], win]

    @_jit
    def _q_net(n, s, cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, rs, qout):
        """Q(s, a) for every action of network n, state scanned in slot s (:func:`_q_row`)."""
        _q_row(cnt[n], ci, chan, sc, tab[n], so[n, s], snorm[n, s], tmp, tmpi, bmx, pb, rs, qout[n])

    @_jit
    def _check_unit(x, nn, d):
        for n in range(nn):
            for i in range(d):
                v = x[n, i]
                if not (v >= 0 and v <= 1):
                    return False
        return True

    @_jit
    def _act_ok(x_addr, mask_addr, mode, nn, d, na, like):
        """An act's inputs as k_decide takes them: the state in [0, 1], each mask row (mode 1) with
        an allowed action. Checked before anything is drawn or learned (a refused call does nothing)."""
        x = numba.carray(_voidptr(x_addr), (nn, d), like.dtype)
        if not _check_unit(x, nn, d):
            return False
        if mode == 1 and mask_addr != 0:
            mask0 = numba.carray(_voidptr(mask_addr), (nn, na), np.uint8)
            for n in range(nn):
                anyok = False
                for a in range(na):
                    if mask0[n, a] != 0:
                        anyok = True
                if not anyok:
                    return False
        return True

    @_jit
    def k_decide(x_addr, mask_addr, q_addr, a_addr, mode, u, eps, flags,
                 w, wn, cnt, tab, ci, chan, sc, ops, po, off, src, comp,
                 sx, sxe, snorm, so, meta, tmp, tmpi, bmx, pb, regs, regs1, rs):
        """One act (mode 1: Q + epsilon-greedy) or Q only (mode 0) for one query per network."""
        nn = ci[_N]
        na = ci[_A]
        x = numba.carray(_voidptr(x_addr), (nn, ci[_D]), w.dtype)
        q = numba.carray(_voidptr(q_addr), (nn, na), w.dtype)
        if not _act_ok(x_addr, mask_addr, mode, nn, ci[_D], na, w):
            return BAD_INPUT
        if ci[_TIE_RANDOM] == 1:
            k = u.shape[0]
            _seed(rs, u[k - 2], u[k - 1])
        s = _slot_for(x, -1, cnt, tab, ci, ops, po, off, src, comp, sc, sx, sxe, snorm, so, meta, regs, regs1)
        for n in range(nn):
            _q_net(n, s, cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, rs, q)
        if mode == 0:
            return OK
        act = numba.carray(_voidptr(a_addr), (nn,), np.int64)
        mask = numba.carray(_voidptr(mask_addr), (nn, na), np.uint8)  # read only when mask_addr != 0
        explore = False
        for n in range(nn):
            # greedy: the keys u[n*A + a] of the feasible maxima, first largest key (exploration._argmax_keys)
            top = sc[_NEGINF]
            for a in range(na):
                if (mask_addr == 0 or mask[n, a] != 0) and q[n, a] > top:
                    top = q[n, a]
            bestk = -2.0
            idx = -1
            for a in range(na):
                ok = mask_addr == 0 or mask[n, a] != 0
                if ci[_TIE_RANDOM] == 0:
                    if ok and q[n, a] == top:  # tie_break="index": the lowest maximal action
                        idx = a
                        break
                    continue
                kk = u[n * na + a] if (ok and q[n, a] == top) else -1.0
                if kk > bestk:
                    bestk = kk
                    idx = a
            act[n] = idx if idx >= 0 else 0
            flags[n] = 1 if u[nn * na + n] < eps[n] else 0  # eps: one value per network
            if flags[n] == 1:
                explore = True
        return EXPLORE if explore else OK

    @_jit
    def k_explore(r, mask_addr, a_addr, flags, nn, na):
        """Random feasible action for the exploring networks from draws r [N * A] (exploration.random_action)."""
        act = numba.carray(_voidptr(a_addr), (nn,), np.int64)
        for n in range(nn):
            if flags[n] == 0:
                continue
            bestk = -2.0
            idx = 0
            for a in range(na):
                ok = mask_addr == 0 or numba.carray(_voidptr(mask_addr), (nn, na), np.uint8)[n, a] != 0
                kk = r[n * na + a] if ok else -1.0
                if kk > bestk:
                    bestk = kk
                    idx = a
            act[n] = idx

    @_jit
    def _search(n, s, a, qn, cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, ibuf, rs):
        """Resonance search (eqs. 1, 2, 4) for (S in slot s, one-hot a, (qn, 1 - qn)): (winner, resets).

        Without match tracking: the best resonating node under (T descending, tie key),
        resets = nodes ranked ahead of it (FusionART._first_resonating). With match
        tracking: nodes in order of T, the state vigilance raised to m + eps after each
        reset (FusionART._sorted_search). state_overwrite: pb[winner] = 2 when the winner is
        a node matching the state exactly that failed another channel (to be overwritten).
        """
        cnt_n = cnt[n]
        g = ci[_G]
        tabn = tab[n]
        one = sc[_ONE]
        neginf = sc[_NEGINF]
        st = tmp[0]
        tt = tmp[1]
        orr = tmp[2]
        rt = tmp[3]
        has_s, su = _state_term(cnt_n, ci, chan, tabn, so[n, s], snorm[n, s], st)
        r0 = qn
        r1 = one - qn
        rnorm = r0 + r1
        w0 = tabn[ci[_RR]]
        w1 = tabn[ci[_RR] + 1]
        for j in range(cnt_n):
            orr[j] = min(r0, w0[j]) + min(r1, w1[j])
        ga = chan[1, g]
        gr = chan[1, g + 1]
        ar = chan[0, g + 1]
        nr = tabn[ci[_RN] + g + 1]
        if gr != 0:
            for j in range(cnt_n):
                rt[j] = _term(gr, orr[j], ar + nr[j])
        _combine(cnt_n, has_s, st, ga, tabn[ci[_RAT] + a], gr, rt, tt)
        atu = _term(ga, one, chan[0, g] + chan[3, g])
        rtu = _term(gr, rnorm, ar + chan[3, g + 1])
        tu = _combine1(has_s, su, ga, atu, gr, rtu)
        aw = tabn[ci[_RA] + a]
        anorm = sc[_ANORM]
        tie_random = ci[_TIE_RANDOM] == 1
        if ci[_MT] == 0:
            # vigilance (eq. 4), the update path's unguarded quotient (FusionART._matches)
            for j in range(cnt_n):
                pb[j] = 1
            _vigilance(n, s, 0, cnt_n, g, chan, so, snorm, aw, anorm, orr, rnorm, sc[_ZERO], pb)
            if ci[_XOVER] == 1:
                # state_overwrite: a node matching every state group exactly (m = 1) that fails
                # another channel is a candidate too (pb = 2: it is overwritten, FusionART.exact_overwrite)
                for j in range(cnt_n):
                    if pb[j] == 1:
                        continue
                    ex = True
                    for gg in range(g):
                        nx = snorm[n, s, gg]
                        if nx > 0 and not _match_ok(so[n, s, gg][j], nx, one):
                            ex = False
                            break
                    if ex:
                        pb[j] = 2
            ct = tmp[4]
            for j in range(cnt_n):
                ct[j] = tt[j] if pb[j] >= 1 else neginf  # candidates: resonating nodes
            win = _argmax_ties(ct, tmpi[4], cnt_n, tu, False, rs, bmx)
            best = tu if win == cnt_n else tt[win]
            above = 0
            ties = 0
            for j in range(cnt_n):
                above += 1 if tt[j] > best else 0
                ties += 1 if tt[j] == best else 0
            if tu == best:
                ties += 1
            if not tie_random:
                before = 0
                for j in range(win):
                    before += 1 if tt[j] == best else 0
                return win, above + before
            if ties == 1:
                return win, above
            # random order among the nodes tied at the best T: a key per tied node, the
            # lowest-key resonating one wins, tied nodes with a lower key were reset first
            keys = tmp[4]
            kw = 2.0
            win = -1
            for j in range(cnt_n + 1):
                if (tt[j] if j < cnt_n else tu) == best:
                    kj = _rand(rs)
                    keys[j] = kj
                    cand = j == cnt_n or pb[j] >= 1
                    if cand and kj < kw:
                        kw = kj
                        win = j
            before = 0
            for j in range(cnt_n + 1):
                if (tt[j] if j < cnt_n else tu) == best and keys[j] < kw:
                    before += 1
            return win, above + before
        # ---- match tracking (channel 0: the first state group)
        mtm = tmp[4]
        o0 = so[n, s, 0]
        nx0 = snorm[n, s, 0]
        tiny = sc[_TINY]
        for j in range(cnt_n):
            mtm[j] = _match(o0[j], max(nx0, tiny)) if nx0 > 0 else one
            pb[j] = 1
        # the other channels: the sorted search's guarded quotient (FusionART._channel_match)
        _vigilance(n, s, 1, cnt_n, g, chan, so, snorm, aw, anorm, orr, rnorm, tiny, pb)
        tried = ibuf
        for j in range(cnt_n + 1):
            tried[j] = 0
        raised = -one
        rho0 = chan[2, 0]
        eps = sc[_MTEPS]
        pos = 0
        while True:
            # next node in the search order: largest T not yet tried (ties: index or random)
            best = neginf
            pick = -1
            nt = 0
            for j in range(cnt_n + 1):
                if tried[j] == 1:
                    continue
                v = tt[j] if j < cnt_n else tu
                if pick < 0 or v > best:
                    best = v
                    pick = j
                    nt = 1
                elif v == best and tie_random:
                    nt += 1
                    if _rand(rs) * nt < 1.0:
                        pick = j
            if pick == cnt_n:
                return pick, pos
            vig = raised if raised > rho0 else rho0
            if mtm[pick] >= vig and pb[pick] == 1:
                return pick, pos
            if ci[_XOVER] == 1:
                # state_overwrite: a node matching every state group exactly (m = 1) that fails a
                # (raised) vigilance ends the search, overwritten (pb = 2; FusionART._sorted_search)
                ex = True
                for gg in range(g):
                    nx = snorm[n, s, gg]
                    if nx > 0 and not (so[n, s, gg][pick] / max(nx, tiny) >= one):
                        ex = False
                        break
                if ex:
                    pb[pick] = 2
                    return pick, pos
            r2 = mtm[pick] + eps
            if r2 > raised:
                raised = r2
            tried[pick] = 1
            pos += 1

    @_jit
    def k_update(x_addr, x2_addr, a_addr, r_addr, t_addr, m_addr, na_addr, act_addr, qv_addr, u,
                 fo, io, info,
                 w, wn, cnt, tab, ci, chan, sc, ops, po, off, src, comp, beta, nc, fuzzy,
                 sx, sxe, snorm, so, meta, tmp, tmpi, bmx, pb, ibuf, regs, regs1, rs, qbuf, xf):
        """One TD-FALCON update per network (Table 1 steps 5-6; eqs. 6-8, then 1, 2, 4, 5)."""
        nn = ci[_N]
        na = ci[_A]
        d = ci[_D]
        one = sc[_ONE]
        zero = sc[_ZERO]
        x = numba.carray(_voidptr(x_addr), (nn, d), w.dtype)
        x2 = numba.carray(_voidptr(x2_addr), (nn, d), w.dtype)
        action = numba.carray(_voidptr(a_addr), (nn,), np.int64)
        reward = numba.carray(_voidptr(r_addr), (nn,), w.dtype)
        term = numba.carray(_voidptr(t_addr), (nn,), np.uint8)
        # ---- input checks (a failure goes back to the torch path, which raises the precise error)
        if not (_check_unit(x, nn, d) and _check_unit(x2, nn, d)):
            return BAD_INPUT
        qlo = sc[_QLO]
        qhi = sc[_QHI]
        for n in range(nn):
            if not (reward[n] >= qlo and reward[n] <= qhi):  # q_range (NaN fails)
                return BAD_INPUT
            if action[n] < 0 or action[n] >= na:
                return BAD_INPUT
        sarsa = ci[_SARSA] == 1
        if sarsa:
            if na_addr == 0:
                return BAD_INPUT
            nxa = numba.carray(_voidptr(na_addr), (nn,), np.int64)
            for n in range(nn):
                if nxa[n] < 0 or nxa[n] >= na:
                    return BAD_INPUT
        elif m_addr != 0:
            mask = numba.carray(_voidptr(m_addr), (nn, na), np.uint8)
            for n in range(nn):
                anyok = term[n] != 0
                for a in range(na):
                    if mask[n, a] != 0:
                        anyok = True
                if not anyok:
                    return BAD_INPUT
        if ci[_TIE_RANDOM] == 1:
            _seed(rs, u[0], u[1])
        # ---- Q(s, .) (given or from the scan), Q(s', .)
        s = _slot_for(x, -1, cnt, tab, ci, ops, po, off, src, comp, sc, sx, sxe, snorm, so, meta, regs, regs1)
        if qv_addr != 0:
            qv = numba.carray(_voidptr(qv_addr), (nn, na), w.dtype)
            for n in range(nn):
                for a in range(na):
                    if not (qv[n, a] >= qlo and qv[n, a] <= qhi):
                        return BAD_INPUT
        else:
            qv = qbuf[0]
            for n in range(nn):
                _q_net(n, s, cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, rs, qv)
        s2 = _slot_for(x2, s, cnt, tab, ci, ops, po, off, src, comp, sc, sx, sxe, snorm, so, meta, regs, regs1)
        qn_ = qbuf[1]
        for n in range(nn):
            _q_net(n, s2, cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, rs, qn_)
        # ---- TD target, eqs. (6)-(8)
        for n in range(nn):
            q = qv[n, action[n]]
            if sarsa:
                nv = qn_[n, numba.carray(_voidptr(na_addr), (nn,), np.int64)[n]]
            else:
                nv = sc[_NEGINF]
                for a in range(na):
                    ok = m_addr == 0 or term[n] != 0 or numba.carray(_voidptr(m_addr), (nn, na), np.uint8)[n, a] != 0
                    if ok and qn_[n, a] > nv:
                        nv = qn_[n, a]
            boot = zero if term[n] != 0 else sc[_DISC] * nv
            tde = (reward[n] + boot) - q  # eq. (7) in q_range units
            delta = sc[_TDA] * tde
            if ci[_BOUNDED] == 1:
                qn0 = (q - qlo) * sc[_QINV] if ci[_QSCALED] == 1 else q
                delta = delta * (one - qn0)  # eq. (8) with the normalized Q
            qnew = q + delta
            io[4, n] = 1 if (qnew < qlo or qnew > qhi) else 0
            if qnew < qlo:
                qnew = qlo
            elif qnew > qhi:
                qnew = qhi
            if ci[_FAILR] == 1 and term[n] != 0 and reward[n] < qnew:
                qnew = reward[n]  # failure_target="reward" (TDFalcon.td_target)
            if ci[_SUCR] == 1 and term[n] != 0 and reward[n] >= sc[_SUCT]:
                qnew = reward[n]  # success_target="reward"
            fo[0, n] = q
            fo[1, n] = qnew
            fo[2, n] = tde
            # the reward field's value (TDFalcon.normalized_q)
            if ci[_QSCALED] == 1:
                v = (qnew - qlo) * sc[_QINV]
                fo[3, n] = zero if v < zero else (one if v > one else v)
            else:
                fo[3, n] = qnew
        # ---- search per network, then capacity checks, then writes (nothing written on an error)
        maxn = ci[_MAXN]
        needed = 0
        nblocked = 0
        cap = w.shape[1]
        for n in range(nn):
            on = act_addr == 0 or numba.carray(_voidptr(act_addr), (nn,), np.uint8)[n] != 0
            io[0, n] = -1
            io[1, n] = 0
            io[2, n] = 0
            io[3, n] = 0
            io[5, n] = 0
            if not on:
                continue
            win, resets = _search(n, s, action[n], fo[3, n], cnt, ci, chan, sc, tab, so, snorm, tmp, tmpi, bmx, pb, ibuf, rs)
            created = win == cnt[n]
            io[5, n] = 1 if (ci[_XOVER] == 1 and not created and pb[win] == 2) else 0
            if created and maxn >= 0 and cnt[n] >= maxn:
                if ci[_FREEZE] == 1:
                    continue
                info[1 + nblocked] = n
                nblocked += 1
                continue
            if created and cnt[n] + 1 > cap and cnt[n] + 1 > needed:
                needed = cnt[n] + 1
            io[0, n] = win
            io[1, n] = resets
            io[2, n] = 1 if created else 0
            io[3, n] = 1
        if nblocked > 0:
            info[0] = nblocked
            return CAPACITY
        if needed > 0:
            info[0] = needed
            return NEED_GROW
        ws = ci[_WS]
        oa = ci[_OFF_A]
        orr = ci[_OFF_R]
        nslots = ci[_NS]
        for n in range(nn):
            if io[3, n] == 0:
                fo[2, n] = zero  # td_error of a network that learned nothing is 0 (torch path)
                io[4, n] = 0
                continue
            # presented input: encoded state, one-hot action, (Q_new, 1 - Q_new)
            for e in range(ws):
                xf[e] = sxe[n, s, e]
            for a in range(na):
                xf[oa + a] = one if a == action[n] else zero
            xf[orr] = fo[3, n]
            xf[orr + 1] = one - fo[3, n]
            row = io[0, n]
            wr = w[n, row]
            if io[2, n] == 1 or io[5, n] == 1:
                for e in range(ci[_W]):
                    wr[e] = xf[e]  # a new node takes 1 ^ x = x; state_overwrite: the input whole
                if ci[_MEAN] == 1:
                    nc[n, row] = 1
            else:
                step = one
                if ci[_MEAN] == 1:
                    nc[n, row] += 1
                    fo[4, n] = nc[n, row]  # the count in the weights' dtype, as torch's n.to(dtype)
                    step = one / fo[4, n]
                for e in range(ci[_W]):
                    old = wr[e]
                    f = fuzzy[e]
                    tg = min(xf[e], old) if f == _L_FUZZY else xf[e]
                    b = beta[e]
                    if f == _L_MEAN:
                        b = max(step, b)  # "mean": max(1 / n_j, floor)
                    # eq. (5) as w + beta (target - w) (FusionART.learn_encoded)
                    wr[e] = tg if b == one else old + b * (tg - old)
            for k in range(ci[_K]):
                wn[n, row, k] = _plan_row(ops, po[k], po[k + 1], wr, off[k], wr, off[k], regs1)
            if io[2, n] == 1:
                cnt[n] += 1
            _set_node(n, row, w, wn, tab, ci, chan, sc)
            # the cached scans: recompute the learned row's overlaps
            for ss in range(nslots):
                if meta[ss] == 1:
                    for g in range(ci[_G]):
                        so[n, ss, g, row] = _plan_row(ops, po[g], po[g + 1], sxe[n, ss], off[g], wr, off[g], regs1)
        return OK

    @_jit
    def k_qbatch(x, out, w, cnt, tab, ci, chan, sc, ops, po, off, src, comp, xe, xn, o, tmp, tmpi, bmx, pb, regs, regs1, rs, u):
        """Q(s, a) for a batch ``x [N, B, D]`` (eqs. 1-3): per query one pass over the nodes for its
        overlaps (``o`` [G, cap], norms ``xn`` [G]), then :func:`_q_row`."""
        nn = x.shape[0]
        nb = x.shape[1]
        g = ci[_G]
        if ci[_TIE_RANDOM] == 1:
            _seed(rs, u[0], u[1])
        for n in range(nn):
            if not _check_unit(x[n], nb, ci[_D]):
                return BAD_INPUT
        one = sc[_ONE]
        for n in range(nn):
            cnt_n = cnt[n]
            tabn = tab[n]
            for b in range(nb):
                _encode(x[n], b, xe, ci, src, comp, one)
                for gg in range(g):
                    xn[gg] = _plan_row(ops, po[gg], po[gg + 1], xe, off[gg], xe, off[gg], regs1)
                    _plan_nodes(ops, po[gg], po[gg + 1], xe, off[gg], tabn, off[gg], cnt_n, o[gg], regs)
                _q_row(cnt_n, ci, chan, sc, tabn, o, xn, tmp, tmpi, bmx, pb, rs, out[n, b])
        return OK


    # ---------------------------------------------------------------- packed entry points
    # A numba call unboxes every array argument (~0.1 us each): k_decide takes 28 and
    # k_update 45. The backend keeps them all as views of three buffers (F: the weights'
    # dtype; T: F's bits as an integer array, for the argmax; I: int64, with the node
    # buffers' addresses), and these entry points take those three and re-make the views
    # (a few ns each, in compiled code). Layout: I[:_HDR] holds, per array, its offset in
    # its buffer and up to four dims (``_P_*`` slots, written by ``_Packed``).
    @_jit
    def _v1(buf, hd, i):
        o = hd[5 * i]
        return buf[o : o + hd[5 * i + 1]]

    # The 2-4 dim views are made from the address (a reshape calls numba's C helper,
    # numba_attempt_nocopy_reshape, for each); the buffers are C-contiguous (_raw).
    @_jit
    def _v2(buf, hd, i):
        p = _voidptr(buf.ctypes.data + hd[5 * i] * buf.itemsize)
        return numba.carray(p, (hd[5 * i + 1], hd[5 * i + 2]), buf.dtype)

    @_jit
    def _v3(buf, hd, i):
        p = _voidptr(buf.ctypes.data + hd[5 * i] * buf.itemsize)
        return numba.carray(p, (hd[5 * i + 1], hd[5 * i + 2], hd[5 * i + 3]), buf.dtype)

    @_jit
    def _v4(buf, hd, i):
        p = _voidptr(buf.ctypes.data + hd[5 * i] * buf.itemsize)
        return numba.carray(p, (hd[5 * i + 1], hd[5 * i + 2], hd[5 * i + 3], hd[5 * i + 4]), buf.dtype)

    @_jit
    def _nodes(F, ib):
        """The module's node buffers, from the addresses in the int64 buffer (``_Packed.point``)."""
        hd = ib
        n, cap, wd, k = hd[_P_ADDR + 4], hd[_P_ADDR + 5], hd[_P_ADDR + 6], hd[_P_ADDR + 7]
        w = numba.carray(_voidptr(hd[_P_ADDR]), (n, cap, wd), F.dtype)
        wn = numba.carray(_voidptr(hd[_P_ADDR + 1]), (n, cap, k), F.dtype)
        cnt = numba.carray(_voidptr(hd[_P_ADDR + 2]), (n,), np.int64)
        nc = numba.carray(_voidptr(hd[_P_ADDR + 3]), (hd[_P_ADDR + 8], hd[_P_ADDR + 9]), np.int64)
        return w, wn, cnt, nc

    def _bits(F: Any) -> Any:
        """``F``'s bits as integers of its width (int32 for float32, int64 for float64): ``T``."""
        raise NotImplementedError  # (compiled code only: the overload below)

    @_overload(_bits)
    def _bits_impl(F: Any) -> Any:
        it = np.int32 if F.dtype.bitwidth == 32 else np.int64

        def impl(F: Any) -> Any:
            return F.view(it)

        return impl

    @_jit
    def _raw(a):
        """``a`` (C-contiguous) as a view with no memory owner: its views are made and dropped
        without reference counting. Views of an argument array carry its owner, and each one
        costs two atomic count updates; at small networks those were a third of a call."""
        return numba.carray(_voidptr(a.ctypes.data), a.shape, a.dtype)

    @_jit
    def k_act(x_addr, mask_addr, q_addr, a_addr, mode, u, eps, F, T, ib):
        """:func:`k_decide` on the packed buffers."""
        u, eps, F, T, ib = _raw(u), _raw(eps), _raw(F), _raw(T), _raw(ib)
        w, wn, cnt, _ = _nodes(F, ib)
        return k_decide(x_addr, mask_addr, q_addr, a_addr, mode, u, eps, _v1(ib, ib, _P_FLAGS),
                        w, wn, cnt, _v3(F, ib, _P_TAB), _v1(ib, ib, _P_CI), _v2(F, ib, _P_CHAN), _v1(F, ib, _P_SC),
                        _v2(ib, ib, _P_OPS), _v1(ib, ib, _P_PO), _v1(ib, ib, _P_OFF), _v1(ib, ib, _P_SRC), _v1(ib, ib, _P_COMP),
                        _v3(F, ib, _P_SX), _v3(F, ib, _P_SXE), _v3(F, ib, _P_SNORM), _v4(F, ib, _P_SO), _v1(ib, ib, _P_META),
                        _v2(F, ib, _P_TMP), _v2(T, ib, _P_TMP), _v1(T, ib, _P_BMX), _v1(ib, ib, _P_PB).view(np.uint8),
                        _v2(F, ib, _P_REGS), _v1(F, ib, _P_REGS1), _v1(ib, ib, _P_RS).view(np.uint64))

    @_jit
    def k_learn(x_addr, x2_addr, a_addr, r_addr, t_addr, m_addr, na_addr, act_addr, qv_addr, u, fo, io, F, T, ib):
        """:func:`k_update` on the packed buffers."""
        u, fo, io, F, T, ib = _raw(u), _raw(fo), _raw(io), _raw(F), _raw(T), _raw(ib)
        w, wn, cnt, nc = _nodes(F, ib)
        return k_update(x_addr, x2_addr, a_addr, r_addr, t_addr, m_addr, na_addr, act_addr, qv_addr, u, fo, io,
                        _v1(ib, ib, _P_INFO), w, wn, cnt, _v3(F, ib, _P_TAB), _v1(ib, ib, _P_CI), _v2(F, ib, _P_CHAN),
                        _v1(F, ib, _P_SC), _v2(ib, ib, _P_OPS), _v1(ib, ib, _P_PO), _v1(ib, ib, _P_OFF), _v1(ib, ib, _P_SRC),
                        _v1(ib, ib, _P_COMP), _v1(F, ib, _P_BETA), nc, _v1(ib, ib, _P_FUZZY), _v3(F, ib, _P_SX),
                        _v3(F, ib, _P_SXE), _v3(F, ib, _P_SNORM), _v4(F, ib, _P_SO), _v1(ib, ib, _P_META), _v2(F, ib, _P_TMP),
                        _v2(T, ib, _P_TMP), _v1(T, ib, _P_BMX), _v1(ib, ib, _P_PB).view(np.uint8), _v1(ib, ib, _P_IBUF),
                        _v2(F, ib, _P_REGS), _v1(F, ib, _P_REGS1), _v1(ib, ib, _P_RS).view(np.uint64), _v3(F, ib, _P_QBUF),
                        _v1(F, ib, _P_XF))

    @_jit
    def k_step(x_addr, x2_addr, a_addr, r_addr, t_addr, m_addr, act_addr, qv_addr, nl, u, fo, io,
               y_addr, ymask_addr, q_addr, aout_addr, eps, F, T, ib):
        """:func:`k_learn` then :func:`k_act` on ``y`` in one call (``TDFalcon.update_and_act``,
        Q-learning rules): ``u`` holds the update's ``nl`` draws, then the act's. Returns the
        update's status when it is not OK (nothing acted), else ``ACTED +`` the act's."""
        u, fo, io, eps, F, T, ib = _raw(u), _raw(fo), _raw(io), _raw(eps), _raw(F), _raw(T), _raw(ib)
        ci = _v1(ib, ib, _P_CI)
        if not _act_ok(y_addr, ymask_addr, 1, ci[_N], ci[_D], ci[_A], F):
            return BAD_INPUT  # the act would refuse: nothing learned (the call is atomic)
        st = k_learn(x_addr, x2_addr, a_addr, r_addr, t_addr, m_addr, 0, act_addr, qv_addr, u[:nl], fo, io, F, T, ib)
        if st != OK:
            return st
        return ACTED + k_act(y_addr, ymask_addr, q_addr, aout_addr, 1, u[nl:], eps, F, T, ib)

    @_jit
    def k_cycle(arg_addr, mode, qv_addr, k, F, ib_addr, ib_len):
        """A :class:`~torchrl_falcon.cycle.FalconCycle` call on its own buffers: mode 1 (``step``)
        learns the transition (x, a, r, y, t) with x's Q values at ``qv_addr`` (0: computed) (k_learn),
        then acts on ``y`` into (a, q at ``q_addr``) (k_act's k_decide) and copies y into x; mode 0 (``begin``) only acts
        and copies; mode 2 (``learn``) only learns. The uniforms come from ``pool`` at the cursor ``pc[0]``, in the two calls'
        order (the update's ``nl``, the act's, the exploring networks' random actions), and the
        cursor moves past the ones used; ``NEED_DRAWS`` (nothing done) when the pool may not hold
        enough. Statuses as :func:`k_step` (mode 1), :func:`k_act` (mode 0), :func:`k_learn` (2).

        ``arg_addr``: the cycle's addresses and sizes, fixed when it is bound (``_CYCLE_ARGS`` int64:
        x, y, a, r, t, mask, active, q, nl, pool, its size, cursor, eps, then the two result pairs'
        fo and io), ``k`` picking the result pair; ``ib`` by address too, ``F`` (its dtype) the one
        array: each array argument costs ~0.1 us to unbox, each int ~0.02."""
        F = _raw(F)
        T = _bits(F)
        ib = numba.carray(_voidptr(ib_addr), (ib_len,), np.int64)
        arg = numba.carray(_voidptr(arg_addr), (_CYCLE_ARGS,), np.int64)
        ci = _v1(ib, ib, _P_CI)
        nn, na = ci[_N], ci[_A]
        x_addr, y_addr, a_addr, r_addr, t_addr, m_addr = arg[0], arg[1], arg[2], arg[3], arg[4], arg[5]
        act_addr, q_addr, nl, size = arg[6], arg[7], arg[8], arg[10]
        pool = numba.carray(_voidptr(arg[9]), (size,), np.float32)
        pc = numba.carray(_voidptr(arg[11]), (1,), np.int64)
        eps = numba.carray(_voidptr(arg[12]), (nn,), np.float32)
        fo = numba.carray(_voidptr(arg[13 + 2 * k]), (5, nn), F.dtype)
        io = numba.carray(_voidptr(arg[14 + 2 * k]), (6, nn), np.int64)
        n_act = nn * na + nn + (2 if ci[_TIE_RANDOM] == 1 else 0)
        c = pc[0]
        if c + nl + n_act + nn * na > pool.shape[0]:  # the most one call can use
            return NEED_DRAWS
        acted = 0
        # The views k_update and k_decide take, made once for both (k_learn and k_act each make them:
        # ~0.3 us more per decision at small networks).
        w, wn, cnt, nc = _nodes(F, ib)
        tab, chan, sc, ops = _v3(F, ib, _P_TAB), _v2(F, ib, _P_CHAN), _v1(F, ib, _P_SC), _v2(ib, ib, _P_OPS)
        po, off, src, comp = _v1(ib, ib, _P_PO), _v1(ib, ib, _P_OFF), _v1(ib, ib, _P_SRC), _v1(ib, ib, _P_COMP)
        sx, sxe, snorm, so = _v3(F, ib, _P_SX), _v3(F, ib, _P_SXE), _v3(F, ib, _P_SNORM), _v4(F, ib, _P_SO)
        meta, tmp, tmpi, bmx = _v1(ib, ib, _P_META), _v2(F, ib, _P_TMP), _v2(T, ib, _P_TMP), _v1(T, ib, _P_BMX)
        pb, regs, regs1, rs = _v1(ib, ib, _P_PB).view(np.uint8), _v2(F, ib, _P_REGS), _v1(F, ib, _P_REGS1), _v1(ib, ib, _P_RS).view(np.uint64)
        if mode == 1 and not _act_ok(y_addr, m_addr, 1, nn, ci[_D], na, F):
            return BAD_INPUT  # the act would refuse: nothing learned, no draw used (the call is atomic)
        if mode != 0:
            st = k_update(x_addr, y_addr, a_addr, r_addr, t_addr, m_addr, 0, act_addr, qv_addr, pool[c : c + nl], fo, io,
                          _v1(ib, ib, _P_INFO), w, wn, cnt, tab, ci, chan, sc, ops, po, off, src, comp, _v1(F, ib, _P_BETA), nc,
                          _v1(ib, ib, _P_FUZZY), sx, sxe, snorm, so, meta, tmp, tmpi, bmx, pb, _v1(ib, ib, _P_IBUF), regs, regs1, rs,
                          _v3(F, ib, _P_QBUF), _v1(F, ib, _P_XF))
            if st != OK:
                return st  # NEED_GROW reruns with the same draws: the cursor has not moved
            c += nl
            pc[0] = c
            if mode == 2:
                return OK
            acted = ACTED
        st = k_decide(y_addr, m_addr, q_addr, a_addr, 1, pool[c : c + n_act], eps, _v1(ib, ib, _P_FLAGS), w, wn, cnt, tab, ci, chan,
                      sc, ops, po, off, src, comp, sx, sxe, snorm, so, meta, tmp, tmpi, bmx, pb, regs, regs1, rs)
        if st == BAD_INPUT:
            return acted + BAD_INPUT  # refused: no draw used (a refused public act puts its draws back)
        c += n_act
        pc[0] = c
        if st == EXPLORE:
            k_explore(pool[c : c + nn * na], m_addr, a_addr, _v1(ib, ib, _P_FLAGS), nn, na)
            pc[0] = c + nn * na
        d = ci[_D]
        x = numba.carray(_voidptr(x_addr), (nn * d,), F.dtype)
        y = numba.carray(_voidptr(y_addr), (nn * d,), F.dtype)
        for i in range(nn * d):
            x[i] = y[i]
        return acted + OK


# ============================================================================ the backend object
_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
_HANDLE_WARNED: list[bool] = []  # bind_cycle's warning, once per process
_CHUNK = 512  # nodes per vectorised chunk of a scan (the [5, 512] register block stays in L1)
#: The TD rules the kernels implement, by name (torchrl_falcon/rules.py): the kernels' two flags
#: (bounded: eq. 8's (1 - Q) factor; sarsa: V(s') = Q(s', a') of the next action, else the max over
#: the feasible actions). A rule not named here (e.g. ``expected_sarsa``) is never run by the kernels:
#: :func:`unsupported_reason` names it and the torch path serves it.
_KERNEL_RULES: dict[str, tuple[bool, bool]] = {
    "q_learning": (False, False), "bounded_q": (True, False), "sarsa": (False, True), "bounded_sarsa": (True, True),
}
IMPLEMENTED_RULES: frozenset[str] = frozenset(_KERNEL_RULES)


def unsupported_reason(spec: FalconSpec, dtype: torch.dtype) -> str | None:
    """Why the fused kernels cannot serve a module of this spec and dtype (None: they can).

    Per-call conditions (CPU tensors, batch shape) are checked at each call.
    """
    if not NUMBA_AVAILABLE:
        return NUMBA_MISSING.format(err=NUMBA_IMPORT_ERROR)
    if dtype not in _NP_DTYPES:
        return f"dtype {dtype} (the kernels take float32 and float64)"
    if spec.td_rule not in IMPLEMENTED_RULES:
        return f"td_rule={spec.td_rule!r} (the kernels implement {', '.join(sorted(IMPLEMENTED_RULES))})"
    if spec.action_complemented:
        # The kernels read |e_a ^ w_j| as w_ja, exact only for a plain one-hot action.
        return "action_complement=True"
    kr = spec.reward_channel
    if any(spec.complement_masks[kr]) or spec.widths[kr] != 2:
        return "a complement-coded reward channel"
    lanes = calibrate_lanes(dtype) or FALLBACK_LANES
    if max(spec.widths) >= 64 * lanes:
        return f"a channel wider than {64 * lanes - 1} (torch's multi-level cascade sum is not reproduced)"
    return None


class CycleCalls:
    """What :meth:`NumbaBackend.bind_cycle` returns: ``call(mode)`` (``k_cycle``'s status; modes
    0 ``begin``, 1 ``step``, 2 ``learn``), :meth:`update` (the last learning call's results),
    :meth:`last_key` / :meth:`adopt` (the cache key the Q buffer was computed at) and ``release()``
    (ends the generator lease: rewinds it)."""

    __slots__ = ("call", "cur", "fos", "ios", "keep", "mine", "release")

    def __init__(self, call: Any, fos: tuple, ios: tuple, cur: list, release: Any, mine: list, keep: tuple) -> None:
        self.call, self.fos, self.ios, self.cur, self.release = call, fos, ios, cur, release
        self.mine = mine  # [the module's cache key the Q buffer was computed at]: read and set by the cycle
        self.keep = keep  # the arrays and tensors whose addresses the kernel calls use

    def last_key(self) -> Any:
        """The cache key the Q buffer was computed at (after the last call, or as set by :meth:`adopt`)."""
        return self.mine[0]

    def adopt(self, key: Any) -> None:
        """The Q buffer was written elsewhere (the public calls) at cache key ``key``."""
        self.mine[0] = key

    def update(self) -> Any:
        """The last learning call's :class:`~torchrl_falcon.td_falcon.TDUpdate` (copied: valid
        after later calls). Rows as :class:`TDUpdate` reads them: ``fo`` q, target, td_error;
        ``io`` winner, resets, created, learned, clipped."""
        cls = _LAZY_CLASS or _lazy_class()
        k = self.cur[0]
        return cls(self.fos[k].copy(), self.ios[k].copy())


class _Packed:
    """Every array of the kernels' calls in three buffers (see the packed entry points).

    ``F`` (the weights' dtype) and its integer view ``T``, and ``I`` (int64, header first).
    The arrays are numpy views into them, so the Python side reads and writes the same
    memory the kernels see.
    """

    def __init__(self, floats: dict[int, tuple], ints: dict[int, tuple], dt: Any) -> None:
        size = lambda shape: int(np.prod(shape))  # noqa: E731
        nf = sum(size(sh) for sh in floats.values())
        ni = _HDR + sum(size(sh) for sh in ints.values())
        self.F = np.zeros(nf, dtype=dt)
        self.T = self.F.view(np.int32 if dt is np.float32 else np.int64)
        self.I = np.zeros(ni, dtype=np.int64)
        self.views: dict[int, np.ndarray] = {}
        for buf, arrays, o in ((self.F, floats, 0), (self.I, ints, _HDR)):
            for i, shape in arrays.items():
                n = size(shape)
                self.I[5 * i] = o
                self.I[5 * i + 1 : 5 * i + 1 + len(shape)] = shape
                self.views[i] = buf[o : o + n].reshape(shape)
                o += n

    def point(self, w: torch.Tensor, wn: torch.Tensor, cnt: torch.Tensor, nc: Any) -> None:
        """The node buffers' addresses and shapes (the kernels read and write them in place)."""
        hd = self.I
        hd[_P_ADDR : _P_ADDR + 4] = [w.data_ptr(), wn.data_ptr(), cnt.data_ptr(),
                                     nc.data_ptr() if isinstance(nc, torch.Tensor) else nc.ctypes.data]
        hd[_P_ADDR + 4 : _P_ADDR + 10] = [w.shape[0], w.shape[1], w.shape[2], wn.shape[2], nc.shape[0], nc.shape[1]]


class NumbaBackend:
    """The numba backend of one :class:`~torchrl_falcon.td_falcon.TDFalcon` (see the module doc).

    Built from the module's :class:`~torchrl_falcon.backend.FalconSpec` (parameters, widths,
    masks: fixed, as the config is frozen) and its FusionART's public node buffers
    (``weight``, ``weight_norm``, ``num_nodes``, ``node_count``, read and written in place),
    ``generator``, ``ensure_capacity``, ``cache_key`` and ``mark_changed``.

    ``act``/``update``/``q_values`` return ``None`` where the call is not one the kernels
    take (the caller then runs the torch backend, which also raises the precise error for
    bad input the kernels detect; ``TDFalcon`` puts back the draws of such a refused call).
    The node tables are rebuilt when FusionART's :meth:`cache_key` differs from the one
    they were built at. Not thread-safe (scratch buffers are shared), like the torch path's
    generator.
    """

    name = "numba"

    def __init__(self, spec: FalconSpec, art: FusionART) -> None:
        self.spec, self.art = spec, art
        self.tdt = art.weight.dtype
        dt = _NP_DTYPES[self.tdt]
        self.dt = dt
        lanes = calibrate_lanes(self.tdt)
        self.exact_order = lanes is not None
        if lanes is None:
            lanes = FALLBACK_LANES
            if self.tdt not in _ORDER_WARNED:
                _ORDER_WARNED.add(self.tdt)
                warnings.warn(ORDER_WARNING.format(dtype=self.tdt), RuntimeWarning, stacklevel=4)
        k = spec.n_channels
        g = len(spec.state_groups)
        na = spec.n_actions
        self.N, self.A, self.D = spec.n_networks, na, spec.state_dim
        self.per_action = spec.action_selection == "per_action"
        self.has_mean = "mean" in spec.learning
        off = list(spec.offsets)
        ws = off[g]
        src, comp = [], []
        raw = 0
        for gi, dg in enumerate(spec.state_groups):
            mask = spec.complement_masks[gi]
            src += [raw + i for i in range(dg)] + [raw + i for i, m in enumerate(mask) if m]
            comp += [0] * dg + [1] * sum(mask)
            raw += dg
        ops: list[list[int]] = []
        po = [0]
        for kk in range(k):
            plan = torch_sum_plan(spec.widths[kk], lanes)
            if kk == k - 1:
                # The kernels add the 2-wide reward channel as x0 + x1: check that is torch's order.
                assert plan == [(_SET_MIN, 1, 0), (_ADD_MIN, 1, 1), (_SET_REG, 0, 1)]
            ops += macro_plan(plan)
            po.append(len(ops))
        # Python floats become tensor-dtype values first, as torch casts scalars.
        chan = np.array([spec.alpha, spec.gamma, spec.rho, [float(w) for w in spec.widths]], dtype=dt)
        sc = np.zeros(15, dtype=dt)
        sc[_ONE], sc[_ZERO], sc[_HALF], sc[_NEGINF] = 1.0, 0.0, 0.5, -np.inf
        sc[_TINY] = torch.finfo(self.tdt).tiny
        sc[_INITQ], sc[_DISC], sc[_TDA], sc[_MTEPS] = spec.initial_q, spec.discount, spec.td_alpha, spec.match_tracking_eps
        sc[_ANORM] = spec.action_norm
        lo, hi = spec.q_range
        sc[_QLO], sc[_QHI], sc[_QSCALE], sc[_QINV] = lo, hi, spec.q_scale, 1.0 / spec.q_scale
        sc[_SUCT] = spec.success_threshold
        # per-dim learning rate and rule, laid out like the encoded input (FusionART's own vectors)
        beta = np.concatenate([np.full(w, b, dtype=dt) for w, b in zip(spec.widths, spec.beta, strict=True)])
        fuzzy = np.concatenate([np.full(w, _L_FUZZY if r == "fuzzy_and" else _L_MEAN if r == "mean" else _L_AVG, dtype=np.int64)
                                for w, r in zip(spec.widths, spec.learning, strict=True)])
        ci = np.zeros(_CI_LEN, dtype=np.int64)
        ci[_K], ci[_G], ci[_A], ci[_W], ci[_WS], ci[_D] = k, g, na, spec.total_width, ws, spec.state_dim
        ci[_TIE_RANDOM] = spec.tie_break == "random"
        ci[_MT] = spec.match_tracking
        ci[_PV] = {"none": 0, "action": 1, "state_action": 2}[spec.predict_vigilance]
        ci[_QMID] = spec.q_readout == "midpoint"
        ci[_BOUNDED], ci[_SARSA] = _KERNEL_RULES[spec.td_rule]  # (unsupported_reason refused any other rule)
        ci[_FAILR] = spec.failure_target == "reward"
        ci[_QSCALED] = spec.q_scaled
        ci[_MEAN] = self.has_mean
        ci[_SUCR] = spec.success_target == "reward"
        ci[_XOVER] = spec.exact_overwrite
        ci[_MAXN] = -1 if spec.max_nodes is None else spec.max_nodes
        ci[_FREEZE] = spec.capacity_policy == "freeze"
        ci[_OFF_A], ci[_OFF_R] = off[g], off[g + 1]
        ci[_N] = self.N
        ci[_RA] = ws
        ci[_RR] = ws + na
        ci[_RN] = ws + na + 2
        ci[_RAT] = ws + na + 2 + k
        ci[_RRT] = ws + na + 2 + k + na
        ci[_RQ] = ws + na + 2 + k + na + 1
        ci[_NS] = 2
        ci[_NOPS] = len(ops)
        self.rows = int(ci[_RQ]) + 1
        self._static = {_P_CHAN: chan, _P_SC: sc, _P_BETA: beta, _P_CI: ci, _P_OPS: np.asarray(ops, dtype=np.int64).reshape(-1, 7),
                        _P_PO: np.asarray(po, dtype=np.int64), _P_OFF: np.asarray(off, dtype=np.int64),
                        _P_SRC: np.asarray(src, dtype=np.int64), _P_COMP: np.asarray(comp, dtype=np.int64), _P_FUZZY: fuzzy}
        self.ci, self.sc = ci, sc
        self.random_ties = spec.tie_break == "random"
        self.sarsa = bool(ci[_SARSA])
        self.nc_dummy = np.zeros((1, 1), dtype=np.int64)  # "mean" learning's per-node counts, when there are none
        self._draws: dict[int, tuple[torch.Tensor, np.ndarray]] = {}
        self._protos: dict[Any, tuple[torch.Tensor, torch.Tensor]] = {}  # act's output shapes (q, action)
        self.eps = np.zeros(self.N, dtype=np.float32)  # per network (a float fills every entry)
        self._eps_value: float | None = None  # the float every entry of eps holds (act's fast check)
        # The state, batch and mask shapes of the last call act's general checks accepted.
        self._act_shape: Any = None
        self._act_lead: Any = None
        self._act_qshape: Any = None
        # update's fast check: the state layout last accepted (Q-learning rules only), [N], N * A.
        self._upd_shape: Any = None
        self._n_shape, self._na_numel = torch.Size([self.N]), self.N * na
        self._key: Any = None  # the FusionART cache key the node tables were built at
        self._bufs: tuple = ()
        self._cap = -1
        self.n_act = self.N * na + self.N + (2 if self.random_ties else 0)  # epsilon_greedy's draws

    # ------------------------------------------------------------------ views and caches
    def _pack(self, cap: int) -> None:
        """(Re)allocate the packed buffers for ``cap`` nodes per network (the static arrays copied in)."""
        n, g, dt = self.N, int(self.ci[_G]), self.dt
        floats = {_P_TAB: (n, self.rows, cap), _P_CHAN: self._static[_P_CHAN].shape, _P_SC: (15,), _P_SX: (n, 2, self.D),
                  _P_SXE: (n, 2, int(self.ci[_WS])), _P_SNORM: (n, 2, g), _P_SO: (n, 2, g, cap), _P_TMP: (5, cap + 1),
                  _P_BMX: (cap // 256 + 2,), _P_REGS: (5, _CHUNK), _P_REGS1: (5,), _P_QBUF: (2, n, self.A),
                  _P_XF: (int(self.ci[_W]),), _P_BETA: self._static[_P_BETA].shape}
        ints = {_P_CI: (_CI_LEN,), _P_OPS: self._static[_P_OPS].shape, _P_PO: self._static[_P_PO].shape,
                _P_OFF: self._static[_P_OFF].shape, _P_SRC: self._static[_P_SRC].shape, _P_COMP: self._static[_P_COMP].shape,
                _P_FUZZY: self._static[_P_FUZZY].shape, _P_META: (5,), _P_FLAGS: (n,), _P_INFO: (n + 1,),
                _P_IBUF: (cap + 1,), _P_PB: ((cap + 1 + 7) // 8,), _P_RS: (1,)}
        pk = _Packed(floats, ints, dt)
        for i, arr in self._static.items():
            pk.views[i][...] = arr
        v = pk.views
        self.F, self.T, self.I = pk.F, pk.T, pk.I
        self._fi = (pk.F, pk.I.ctypes.data, pk.I.shape[0])  # k_cycle's packed arguments
        self.pk = pk
        self.ci, self.sc = v[_P_CI], v[_P_SC]
        self.tab, self.meta, self.flags, self.info = v[_P_TAB], v[_P_META], v[_P_FLAGS], v[_P_INFO]
        # for the batched q_values kernel (k_qbatch takes its arrays one by one)
        self.chan, self.ops, self.po, self.off, self.src, self.comp = (v[i] for i in (_P_CHAN, _P_OPS, _P_PO, _P_OFF, _P_SRC, _P_COMP))
        self.tmp, self.tmpi = v[_P_TMP], pk.T[pk.I[5 * _P_TMP] : pk.I[5 * _P_TMP] + 5 * (cap + 1)].reshape(5, cap + 1)
        self.bmx = pk.T[pk.I[5 * _P_BMX] : pk.I[5 * _P_BMX] + cap // 256 + 2]
        self.pb = v[_P_PB].view(np.uint8)
        self.regs, self.regs1 = v[_P_REGS], v[_P_REGS1]
        self.rs = v[_P_RS].view(np.uint64)
        self.bo_ = np.zeros((g, cap), dtype=dt)  # batched scan overlaps
        self._cap = cap

    def _sync(self) -> None:
        """Rebuild the node tables (and re-point the buffers) when FusionART's cache key moved on
        or a node buffer's memory moved (``share_memory_()``, as TorchRL's multi-process
        collectors do, keeps a tensor's identity and version but not its address: the kernels
        would read and write freed memory)."""
        art = self.art
        key = art.cache_key()  # (the buffers' addresses are in it)
        if key is not None and key == self._key:
            return
        w, wn, c = art.weight, art.weight_norm, art.num_nodes
        nc = art.node_count if self.has_mean else self.nc_dummy
        self._check_buffers(w, wn, c, nc)
        if w.shape[1] != self._cap:
            self._pack(w.shape[1])
        self.pk.point(w, wn, c, nc)
        self._bufs = (w, wn, c, nc)  # the addresses above stay valid while these are referenced
        self.w, self.wn, self.cnt = w.detach().numpy(), wn.detach().numpy(), c.detach().numpy()
        self.meta[:] = 0  # slot valid flags, stamps, clock: the scans are stale
        build_tables(self.w, self.wn, self.cnt, self.tab, self.ci, self.chan, self.sc)
        self._key = key

    def _check_buffers(self, w: torch.Tensor, wn: torch.Tensor, c: torch.Tensor, nc: Any) -> None:
        """The node buffers are what the kernels were built for (they read and write them raw)."""
        n, tdt = self.N, self.tdt
        cap = w.shape[1] if w.dim() == 3 else -1
        if not (w.dtype is tdt and wn.dtype is tdt and c.dtype is torch.int64 and w.is_cpu and wn.is_cpu and c.is_cpu
                and w.is_contiguous() and wn.is_contiguous() and c.is_contiguous()
                and tuple(w.shape) == (n, cap, self.spec.total_width) and tuple(wn.shape) == (n, cap, self.spec.n_channels)
                and tuple(c.shape) == (n,)
                and (not self.has_mean or (nc.dtype is torch.int64 and nc.is_cpu and nc.is_contiguous()
                                           and tuple(nc.shape) == (n, cap)))):
            raise RuntimeError(
                f"this TDFalcon's numba backend was built for contiguous CPU {tdt} node buffers [n_networks={n}, nodes, "
                f"{self.spec.total_width}]; its FusionART now holds {w.dtype} {tuple(w.shape)} on {w.device} (changed "
                "through the FusionART itself, e.g. falcon.art.float()): convert the TDFalcon instead (falcon.float(), "
                "falcon.to(...)), which rebuilds its backends"
            )
        counts = c.detach().numpy()
        if counts.size and (int(counts.min()) < 0 or int(counts.max()) > cap):
            raise ValueError(
                f"num_nodes {counts.tolist()} does not fit the node buffers' {cap} rows: the buffers were changed "
                "inconsistently (a num_nodes written without its templates); load a whole state dict"
            )

    def _draw(self, k: int) -> np.ndarray:
        """``k`` uniforms from the module's generator in one ``torch.rand`` call (numpy view)."""
        buf = self._draws.get(k)
        if buf is None:
            t = torch.empty(k, dtype=torch.float32)
            buf = self._draws[k] = (t, t.numpy())
        buf[0].uniform_(generator=self.art.generator)  # torch.rand(k, out=...)'s draws, without its argument parsing
        return buf[1]

    def _query(self, x: Any) -> bool:
        """``x`` is a state tensor the kernels take: ``[N, *batch, D]``, no autograd."""
        return (type(x) is torch.Tensor and x.dim() >= 2 and x.shape[0] == self.N and x.shape[-1] == self.D
                and not x.requires_grad and x.is_cpu)  # the kernels read raw host memory

    def _state(self, x: torch.Tensor) -> torch.Tensor | None:
        if x.dtype is not self.tdt:
            if not x.is_floating_point():
                return None
            x = x.to(self.tdt)
        if not x.is_contiguous():
            x = x.contiguous()
        return x

    # ------------------------------------------------------------------ calls
    def act(self, state: torch.Tensor, epsilon: Any, action_mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``TDFalcon.act`` (per_action) for one query per network; None: use the torch path."""
        # The usual call, checked in few attribute reads (each costs ~0.5 us, a decision's budget
        # is a few tens): a state of the shape last accepted, in the weights' dtype, contiguous,
        # on the CPU, a float epsilon, a contiguous bool mask of the matching shape or none.
        # Anything else takes the general checks in _act_inputs (same acceptance, same result).
        lead = self._act_lead
        if (type(state) is torch.Tensor and state.shape == self._act_shape and state.dtype is self.tdt and state.is_cpu
                and not state.requires_grad and state.is_contiguous() and type(epsilon) is float and 0.0 <= epsilon <= 1.0
                and (action_mask is None or (type(action_mask) is torch.Tensor and action_mask.shape == self._act_qshape
                                             and action_mask.dtype is torch.bool and action_mask.is_cpu
                                             and action_mask.is_contiguous()))):
            if epsilon != self._eps_value:
                self.eps[:] = epsilon
                self._eps_value = epsilon
            x, maddr = state, (0 if action_mask is None else action_mask.data_ptr())
        else:
            inputs = self._act_inputs(state, epsilon, action_mask)
            if inputs is None:
                return None
            x, lead, maddr, action_mask = inputs  # (action_mask: converted; alive until the kernel ran)
        self._sync()
        # epsilon_greedy's draws, in its order: greedy keys [N, A], explore [N] (+ a seed for ties)
        u = self._draw(self.n_act)
        protos = self._protos[lead]  # empty_like of a kept tensor: half the cost of torch.empty(shape, dtype=)
        q, action = torch.empty_like(protos[0]), torch.empty_like(protos[1])
        st = k_act(x.data_ptr(), maddr, q.data_ptr(), action.data_ptr(), 1, u, self.eps, self.F, self.T, self.I)
        if st == BAD_INPUT:
            return None
        if st == EXPLORE:
            self._explore(maddr, action)
        return action, q

    def _explore(self, maddr: int, action: torch.Tensor) -> None:
        r = self._draw(self.N * self.A)  # random_action's draw, for the networks that explore
        k_explore(r, maddr, action.data_ptr(), self.flags, self.N, self.A)

    def _act_inputs(self, state: Any, epsilon: Any, action_mask: Any) -> tuple | None:
        """act's general checks and conversions: (state as the kernels read it, batch shape, mask
        address, the converted mask behind it), or None for the torch path. Remembers an
        accepted call's shapes for act's fast check."""
        if not (self.per_action and type(state) is torch.Tensor and state.dim() >= 2 and state.shape[0] == self.N
                and state.shape[-1] == self.D and state.numel() == self.N * self.D and not state.requires_grad and state.is_cpu):
            return None  # (_query inlined)
        lead = state.shape[:-1]
        value = None  # the float now in every entry of eps (act's fast check skips rewriting it)
        if type(epsilon) is float and 0.0 <= epsilon <= 1.0:
            self.eps[:] = value = epsilon
        elif isinstance(epsilon, torch.Tensor):
            # One value per network (batched seeds with their own schedules), laid out like
            # the query; compared in float32 like epsilon_greedy's draws. Anything else
            # (another shape, a value out of [0, 1]) is the torch path's to refuse.
            if epsilon.numel() != self.N or not epsilon.is_cpu or not broadcasts_to(epsilon.shape, lead):
                return None
            e = epsilon.detach().to(torch.float32).reshape(-1)
            if bool(((e < 0) | (e > 1) | torch.isnan(e)).any()):
                return None
            self.eps[:] = e.numpy()
        elif isinstance(epsilon, (float, int)) and not isinstance(epsilon, bool) and 0.0 <= epsilon <= 1.0:
            self.eps[:] = epsilon
        else:
            return None
        self._eps_value = value
        x = state if state.dtype is self.tdt and state.is_contiguous() else self._state(state)
        if x is None:
            return None
        qshape = (*lead, self.A)
        maddr = 0
        if action_mask is not None:
            if type(action_mask) is not torch.Tensor or action_mask.shape != qshape or not action_mask.is_cpu:
                return None
            if action_mask.dtype is not torch.bool:
                action_mask = as_bool_flags("action_mask", action_mask)
            if not action_mask.is_contiguous():
                action_mask = action_mask.contiguous()
            maddr = action_mask.data_ptr()
        if lead not in self._protos:
            self._protos[lead] = (torch.empty(qshape, dtype=self.tdt), torch.empty(lead, dtype=torch.long))
        self._act_shape, self._act_lead, self._act_qshape = state.shape, lead, torch.Size(qshape)
        return x, lead, maddr, action_mask  # (the converted mask: its address must stay valid until the kernel ran)

    def q_values(self, state: torch.Tensor) -> torch.Tensor | None:
        """``TDFalcon.q_values`` for ``[N, *batch, D]`` states; None: use the torch path."""
        if not self._query(state):
            return None
        x = self._state(state)
        if x is None:
            return None
        self._sync()
        n, a, d = self.N, self.A, self.D
        lead = state.shape[:-1]
        u = self._draw(2) if self.random_ties else self.sc
        out = torch.empty((*lead, a), dtype=self.tdt)
        if x.numel() == n * d:
            st = k_act(x.data_ptr(), 0, out.data_ptr(), 0, 0, u, self.eps, self.F, self.T, self.I)
        else:
            xb = x.reshape(n, -1, d).numpy()
            xe = np.zeros(int(self.ci[_WS]), dtype=self.dt)
            xn = np.zeros(int(self.ci[_G]), dtype=self.dt)
            st = k_qbatch(xb, out.reshape(n, -1, a).numpy(), self.w, self.cnt, self.tab, self.ci, self.chan, self.sc,
                          self.ops, self.po, self.off, self.src, self.comp, xe, xn, self.bo_, self.tmp, self.tmpi, self.bmx, self.pb,
                          self.regs, self.regs1, self.rs, u)
        return None if st == BAD_INPUT else out

    def update(self, tr: Transition) -> Any:
        """``TDFalcon.update``; returns a TDUpdate (tensors made on first access) or None (torch path)."""
        inputs = self._update_args(tr)
        if inputs is None:
            return None
        x, x2, action, reward, terminated, maddr, naddr, aaddr, qaddr, _alive = inputs
        self._sync()
        u = self._draw(2) if self.random_ties else self.sc
        fo = np.empty((5, self.N), dtype=self.dt)  # q, target, td_error; the reward field's target, scratch
        io = np.empty((6, self.N), dtype=np.int64)  # winner, resets, created, learned, clipped, overwritten
        st = self._learning_call(k_learn, x.data_ptr(), x2.data_ptr(), action.data_ptr(), reward.data_ptr(), terminated.data_ptr(),
                                 maddr, naddr, aaddr, qaddr, u, fo, io)
        if st == BAD_INPUT:
            return None
        # The kernel learned in place and patched its own tables and scans: every other cache
        # keyed on the buffers must miss, these tables stay valid.
        self._key = self.art.mark_changed(self._key)  # the kernel wrote through raw pointers: same buffers, same versions
        cls = _LAZY_CLASS or _lazy_class()
        return cls(fo, io)

    def _learning_call(self, kernel: Any, *args: Any) -> int:
        """A learning kernel (``k_learn``, ``k_step``) on the packed buffers; returns its status.

        While a network must commit a node past the buffer (``NEED_GROW``: nothing was written),
        the buffer grows (doubling, FusionART's rule) and the kernel reruns, with the same draws
        (same seed). A network full at ``max_nodes`` raises CapacityError."""
        while True:
            st = kernel(*args, self.F, self.T, self.I)  # (F, T, I re-read: growing re-packs them)
            if st != NEED_GROW:
                break
            self._grow()
        if st == CAPACITY:
            raise self._capacity_error()
        return st

    def _grow(self) -> None:
        """After ``NEED_GROW``: grow the node buffers to the rows the kernel asked for (in ``info``)
        and re-point the tables at them (the kernel then reruns with the same draws)."""
        self.art.ensure_capacity(int(self.info[0]))
        self._sync()

    def _capacity_error(self) -> CapacityError:
        """The error of a learning kernel that returned CAPACITY (the networks are in ``info``)."""
        nets = self.info[1 : 1 + int(self.info[0])].tolist()
        return CapacityError(
            f"network(s) {nets} must commit a new node but hold max_nodes={self.spec.max_nodes}; raise max_nodes, "
            "raise vigilance-free generalization (lower rho), or set capacity_policy='freeze'"
        )

    def update_and_act(self, tr: Transition, epsilon: Any, state: torch.Tensor, action_mask: torch.Tensor | None) -> Any:
        """``TDFalcon.update_and_act`` (Q-learning rules): ``update(tr)`` then ``act(state, epsilon,
        action_mask)`` in one kernel call, with the same draws in the same order (the update's, then
        the act's, as one ``torch.rand``). Returns ``(update, action, q_values)``; ``(update, None,
        None)`` when the update is done but the act is not one the kernel takes (the caller then
        acts); None when nothing was learned (the caller then runs the two calls). The act's draws
        are made before the update runs; the kernel checks the act's state and mask before it learns
        (BAD_INPUT: nothing learned), and ``TDFalcon.update_and_act`` puts the draws of a refused call back."""
        if self.sarsa:
            return None
        upd = self._update_args(tr)
        if upd is None:
            return None
        if (state is tr.next_state and upd[9] is None and state.shape == self._act_shape and type(epsilon) is float
                and 0.0 <= epsilon <= 1.0 and (action_mask is None or (action_mask is tr.next_action_mask
                                                                      and action_mask.shape == self._act_qshape))):
            # The act is on the next state and mask the update's fast check just took (the sense-act-learn
            # cycle): what remains of act's fast check is the shapes and epsilon.
            if epsilon != self._eps_value:
                self.eps[:] = epsilon
                self._eps_value = epsilon
            act = (state, self._act_lead, 0 if action_mask is None else upd[5], None)
        else:  # e.g. a reset state after an episode end: act's general checks (same acceptance)
            try:
                act = self._act_inputs(state, epsilon, action_mask)
            except ValueError:  # a mask that is not 0/1 (as_bool_flags): the two calls learn, then act raises
                return None
            if act is None:
                return None
        x, x2, action, reward, terminated, maddr, _naddr, aaddr, qaddr, _alive = upd
        y, lead, ymaddr, _alive_mask = act
        self._sync()
        nl = 2 if self.random_ties else 0
        u = self._draw(nl + self.n_act)
        fo = np.empty((5, self.N), dtype=self.dt)
        io = np.empty((6, self.N), dtype=np.int64)
        protos = self._protos[lead]
        q, chosen = torch.empty_like(protos[0]), torch.empty_like(protos[1])
        st = self._learning_call(k_step, x.data_ptr(), x2.data_ptr(), action.data_ptr(), reward.data_ptr(), terminated.data_ptr(),
                                 maddr, aaddr, qaddr, nl, u, fo, io, y.data_ptr(), ymaddr, q.data_ptr(), chosen.data_ptr(), self.eps)
        if st == BAD_INPUT:
            return None
        self._key = self.art.mark_changed(self._key)
        cls = _LAZY_CLASS or _lazy_class()
        if st == ACTED + BAD_INPUT:
            return cls(fo, io), None, None
        if st == ACTED + EXPLORE:
            self._explore(ymaddr, chosen)
        return cls(fo, io), chosen, q

    def bind_cycle(self, x: torch.Tensor, y: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
                   terminated: torch.Tensor, mask: torch.Tensor | None, active: torch.Tensor | None, q: torch.Tensor,
                   eps: np.ndarray, pool_decisions: int = 64, q_key: Any = None) -> CycleCalls:
        """The kernel calls of a :class:`~torchrl_falcon.cycle.FalconCycle` on its own buffers
        (state ``x``, observation ``y``, ...: contiguous CPU tensors of this module's dtype and
        layout, which the cycle owns and checks for moved memory at each call). Nothing else is
        checked per call but the values (the kernels' unit-range, action, reward and mask checks:
        BAD_INPUT). The act's Q values ``q`` are the next update's Q(x, .) unless the network
        changed in between (the cache key moved since the last call, or since ``q_key``, the key
        ``q`` was computed at, before the first), when the update computes them.

        The uniforms are drawn ``pool_decisions`` decisions at a time under a generator lease
        (:meth:`FusionART.lease_generator`). The release (anyone else using the generator) rewinds
        it to its state before ``pool[0]`` plus the values used: where one draw per call would have
        left it. If the generator was used meanwhile through a handle kept from before (its state is
        not the one the pool's draw left), that user's changes are kept and a warning says the
        decisions since the pool was drawn may differ from the one-call stream."""
        art, n, a = self.art, self.N, self.A
        nl = 2 if self.random_ties else 0
        per = nl + self.n_act
        size = pool_decisions * per + per + n * a  # a whole call's worst case past the last refill
        pool_t = torch.empty(size, dtype=torch.float32)
        pool = pool_t.numpy()
        pc = np.array([size], dtype=np.int64)  # cursor: past the end (nothing drawn yet)
        # Two result pairs: a call that raises (CapacityError) leaves the last learned one intact.
        fos = (np.zeros((5, n), dtype=self.dt), np.zeros((5, n), dtype=self.dt))
        ios = (np.zeros((6, n), dtype=np.int64), np.zeros((6, n), dtype=np.int64))
        cur = [0]  # the pair holding the last learning call's results
        held: list[Any] = [None, None]  # the generator's state before pool[0] and after the pool was drawn
        xa, ya, aa, ra, ta = x.data_ptr(), y.data_ptr(), action.data_ptr(), reward.data_ptr(), terminated.data_ptr()
        ma, acta, qa = 0 if mask is None else mask.data_ptr(), 0 if active is None else active.data_ptr(), q.data_ptr()
        if not (eps.dtype == np.float32 and eps.shape == (n,) and eps.flags.c_contiguous):
            raise ValueError(f"bind_cycle: eps must be a contiguous float32 array of {n} values")
        pa, pca, epsa = pool.ctypes.data, pc.ctypes.data, eps.ctypes.data  # (kept alive: CycleCalls.keep)
        res = ((fos[0].ctypes.data, ios[0].ctypes.data), (fos[1].ctypes.data, ios[1].ctypes.data))
        scratch = torch.empty(size, dtype=torch.float32)
        arg = np.array([xa, ya, aa, ra, ta, ma, acta, qa, nl, pa, size, pca, epsa, *res[0], *res[1]], dtype=np.int64)
        assert arg.shape == (_CYCLE_ARGS,)
        arga = arg.ctypes.data

        def release(g: torch.Generator) -> None:
            if torch.equal(g.get_state(), held[1]):
                g.set_state(held[0])
                used = int(pc[0])
                if used:
                    scratch[:used].uniform_(generator=g)  # past exactly the values used
            elif not _HANDLE_WARNED:
                _HANDLE_WARNED.append(True)
                warnings.warn(
                    "a FalconCycle's generator was used through a handle kept from before (g = falcon.generator; "
                    "g.manual_seed / set_state / a draw) while the cycle held pooled draws: that use is kept, and the "
                    "cycle's decisions since its last pool draw may differ from the one-call-at-a-time stream; read "
                    "falcon.generator at each use, or call cycle.close() before using a kept handle",
                    RuntimeWarning, stacklevel=3)
            held[0] = held[1] = None
            pc[0] = size

        def refill() -> None:
            if held[0] is not None:  # rewind to the first unused value, then draw a whole pool from there
                art.end_lease()
            g = art.lease_generator(release)
            held[0] = g.get_state()
            pool_t.uniform_(generator=g)
            held[1] = g.get_state()
            pc[0] = 0

        def rerun(mode: int, st: int, qv: int, k: int) -> int:
            while st in (NEED_DRAWS, NEED_GROW):
                if st == NEED_DRAWS:
                    refill()
                else:  # same draws: the cursor has not moved
                    self._grow()
                st = k_cycle(arga, mode, qv, k, *self._fi)
            if st == CAPACITY:  # refused: no draw used (the public calls put theirs back)
                raise self._capacity_error()
            return st

        sync, mark, cache_key = self._sync, art.mark_changed, art.cache_key
        mine: list[Any] = [q_key]  # the cache key the Q buffer was computed at (its writers: an act here, CycleCalls.adopt)

        def call(mode: int) -> int:
            key = cache_key()
            if key is None or key != self._key:  # (_sync's test, inlined: one frame less per decision)
                sync()
            key = self._key
            # (moved memory alone keeps the key; no key, e.g. inference tensors: the Q values are recomputed)
            qv = qa if key is not None and (key is mine[0] or key == mine[0]) else 0
            k = cur[0] ^ 1 if mode else cur[0]
            st = k_cycle(arga, mode, qv, k, *self._fi)
            if NEED_GROW <= st <= NEED_DRAWS:
                st = rerun(mode, st, qv, k)
            if mode != 0 and (st == OK or st >= ACTED):
                cur[0] = k
                # raw writes: every other cache keyed on the buffers misses (self._key, not the key read
                # before the kernel: a buffer grown in between replaced the tensors and so the key)
                key = self._key = mark(self._key)
            if st == (ACTED if mode else OK):  # the act wrote the Q buffer, at this key
                mine[0] = key
            return st

        keep = (x, y, action, reward, terminated, mask, active, q, eps, pool_t, pc, arg)  # the memory behind the addresses
        return CycleCalls(call, fos, ios, cur, art.end_lease, mine, keep)

    def _update_args(self, tr: Transition) -> tuple | None:
        """update's inputs as the kernel reads them: (state, next state, action, reward, terminated,
        the next-action mask's, next action's, active flags' and Q values' addresses (0: none), the
        converted tensors behind them), or None for the torch path."""
        n, tdt = self.N, self.tdt
        state, next_state, action, reward, terminated = tr.state, tr.next_state, tr.action, tr.reward, tr.terminated
        mask, q_values, active = tr.next_action_mask, tr.q_values, tr.active
        # The sense-act-learn loop's call (a Q-learning rule; the trainer's, with its active flags,
        # or the lean loop's, with the act's Q values), checked in few attribute reads: states of
        # the layout last accepted, in the weights' dtype; an [N] long action; N rewards in the
        # weights' dtype and N bool terminated flags (networks first, as TDFalcon._check_shape
        # takes them); N * A bool mask and Q values in the weights' dtype, N first (a transposed [A, N]
        # mask would be misread), and N bool active flags, each given or not; all contiguous on the
        # CPU. Anything else: _update_inputs.
        shape, nshape, na = self._upd_shape, self._n_shape, self._na_numel
        if (shape is not None and type(state) is torch.Tensor and type(next_state) is torch.Tensor and state.shape == shape
                and next_state.shape == shape and state.dtype is tdt and next_state.dtype is tdt and state.is_cpu and next_state.is_cpu
                and not state.requires_grad and not next_state.requires_grad and state.is_contiguous() and next_state.is_contiguous()
                and type(action) is torch.Tensor and action.shape == nshape and action.dtype is torch.long and action.is_cpu
                and action.is_contiguous() and type(reward) is torch.Tensor and reward.numel() == n and reward.dtype is tdt
                and reward.is_cpu and reward.is_contiguous() and type(terminated) is torch.Tensor and terminated.numel() == n
                and terminated.dtype is torch.bool and terminated.is_cpu and terminated.is_contiguous() and tr.next_action is None
                and (n == 1 or (reward.shape[0] == n and terminated.shape[0] == n))
                and (mask is None or (type(mask) is torch.Tensor and mask.dtype is torch.bool and mask.numel() == na
                                      and mask.shape[0] == n and mask.is_cpu and mask.is_contiguous()))
                and (q_values is None or (type(q_values) is torch.Tensor and q_values.dtype is tdt and q_values.numel() == na
                                          and q_values.shape[0] == n and q_values.is_cpu and q_values.is_contiguous()))
                and (active is None or (type(active) is torch.Tensor and active.numel() == n and active.dtype is torch.bool
                                        and active.is_cpu and active.is_contiguous() and (n == 1 or active.shape[0] == n)))):
            maddr = 0 if mask is None else mask.data_ptr()
            qaddr = 0 if q_values is None else q_values.data_ptr()
            aaddr = 0 if active is None else active.data_ptr()
            return state, next_state, action, reward, terminated, maddr, 0, aaddr, qaddr, None
        return self._update_inputs(tr)

    def _update_inputs(self, tr: Transition) -> tuple | None:
        """update's general checks and conversions (:meth:`_update_args`' result), or None for the
        torch path. Remembers an accepted call's state layout for the fast check."""
        n, a, d, tdt = self.N, self.A, self.D, self.tdt
        state, next_state, action, reward, terminated = tr.state, tr.next_state, tr.action, tr.reward, tr.terminated
        if not (self._query(state) and self._query(next_state) and type(reward) is torch.Tensor and type(terminated) is torch.Tensor):
            return None
        x = state if state.dtype is tdt and state.is_contiguous() else self._state(state)
        x2 = next_state if next_state.dtype is tdt and next_state.is_contiguous() else self._state(next_state)
        if x is None or x2 is None or x.numel() != n * d or x2.numel() != n * d:
            return None
        if type(action) is not torch.Tensor or action.shape != (n,):
            return None
        # raw host pointers below: a tensor on another device goes to the torch path (and its error)
        if not (action.is_cpu and reward.is_cpu and terminated.is_cpu):
            return None
        next_action_mask, next_action, active, q_values = tr.next_action_mask, tr.next_action, tr.active, tr.q_values
        for t in (next_action_mask, next_action, active, q_values):  # (a loop: a generator expression costs ~1 us)
            if t is not None and not (isinstance(t, torch.Tensor) and t.is_cpu):
                return None
        if action.dtype is not torch.long:
            if action.dtype.is_floating_point or action.dtype is torch.bool:
                return None
            action = action.long()
        if not action.is_contiguous():  # e.g. action[:, s] in update_sequence: the kernel reads raw memory
            action = action.contiguous()
        if not (laid_out(reward, n, n) and laid_out(terminated, n, n)):  # the torch path's rule (TDFalcon._check_shape)
            return None
        if reward.dtype is not tdt:
            if reward.dtype is torch.bool or reward.is_complex():
                return None  # the torch path raises (TDFalcon.check_transition): one rule for both backends
            reward = reward.to(tdt)
        if terminated.dtype is not torch.bool:
            terminated = as_bool_flags("terminated", terminated)
        maddr = naddr = aaddr = qaddr = 0
        if self.sarsa:
            if not isinstance(next_action, torch.Tensor) or next_action.shape != (n,) or next_action.dtype.is_floating_point \
                    or next_action.dtype is torch.bool:
                return None
            next_action = next_action.long().contiguous()
            naddr = next_action.data_ptr()
        elif next_action_mask is not None:
            if not laid_out(next_action_mask, n, n * a):
                return None
            if next_action_mask.dtype is not torch.bool:
                next_action_mask = as_bool_flags("next_action_mask", next_action_mask)
            if not next_action_mask.is_contiguous():
                next_action_mask = next_action_mask.contiguous()
            maddr = next_action_mask.data_ptr()
        if active is not None:
            if not laid_out(active, n, n):
                return None
            if active.dtype is not torch.bool:
                active = as_bool_flags("active", active)
            active = active.contiguous()
            aaddr = active.data_ptr()
        if q_values is not None:
            if not laid_out(q_values, n, n * a):
                return None
            if q_values.dtype is not tdt:
                if not q_values.is_floating_point():
                    return None  # the torch path raises, as for the reward above
                q_values = q_values.to(tdt)
            if not q_values.is_contiguous():
                q_values = q_values.contiguous()
            qaddr = q_values.data_ptr()
        if not reward.is_contiguous():
            reward = reward.contiguous()
        if not terminated.is_contiguous():
            terminated = terminated.contiguous()
        if not self.sarsa and state.shape == next_state.shape:
            self._upd_shape = state.shape  # (the fast check's; SARSA reads a next action, so never there)
        # the converted flags and values are returned too: their addresses must stay valid until the kernel ran
        return x, x2, action, reward, terminated, maddr, naddr, aaddr, qaddr, (next_action_mask, next_action, active, q_values)


FusedTDFalcon = NumbaBackend  # the name before the backend protocol (issue 14)


_LAZY_CLASS: Any = None


def _lazy_class() -> type:
    """A :class:`~torchrl_falcon.td_falcon.TDUpdate` subclass whose tensors are made on first access.

    Eight small tensors cost about 10 us to build, a quarter of a decision's budget, and the
    usual caller (the sense-act-learn loop) never reads them. Any field access (or repr,
    ==, dataclasses.asdict) materialises all of them; they are the kernel's result arrays
    (``fo``: q, target, td_error; ``io``: winner, resets, created, learned, clipped).
    """
    global _LAZY_CLASS
    from torchrl_falcon.fusion_art import LearnResult
    from torchrl_falcon.td_falcon import TDUpdate

    class LazyTDUpdate(TDUpdate):
        __doc__ = TDUpdate.__doc__

        def __init__(self, fo: np.ndarray, io: np.ndarray) -> None:
            object.__setattr__(self, "_raw", (fo, io))

        def totals(self) -> tuple[float, int, int, int]:
            raw = self.__dict__.get("_raw")
            if raw is None or raw[0].shape[1] != 1:
                return TDUpdate.totals(self)  # materialised, or several networks: the tensors' sums
            fo, io = raw  # one network: TDUpdate.totals' numbers from the raw arrays (same values)
            count = int(io[3, 0] != 0)
            return (abs(float(fo[2, 0])) if count else 0.0), count, int(io[2, 0] != 0), int(io[4, 0] != 0)

        def __getattr__(self, name: str) -> Any:
            # Only called when normal lookup fails: the dataclass fields before materialising.
            raw = self.__dict__.get("_raw")
            if raw is None or name.startswith("__"):
                raise AttributeError(name)
            fo, io = raw
            self.q, self.target, self.td_error = (torch.from_numpy(fo[i]) for i in range(3))
            flags = torch.from_numpy(io[2:5]).bool()
            self.clipped = flags[2]
            self.learn = LearnResult(winner=torch.from_numpy(io[0]), created=flags[0], learned=flags[1], resets=torch.from_numpy(io[1]))
            del self.__dict__["_raw"]
            return getattr(self, name)

    _LAZY_CLASS = LazyTDUpdate
    return LazyTDUpdate
