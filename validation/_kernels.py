"""Compiled inner loop of the closed-loop simulator (numba).

One candidate, many plant cases: every per-case array has the case index last so the
innermost loops run over cases and vectorise. The RDOB's ``z^-N`` delays are ring
buffers, never shift-register states.

The RDOB filters' numerators act on signals delayed by ``D_q >= 1`` and ``D_h >= 0``
samples (``z^-(N - m)`` less the zero-phase advance), so their FIR parts are computed
a block of up to ``D_q`` (and ``D_h + 1``) outputs ahead (:func:`_fir_ahead`): the same
multiply-adds in the same order as one output a sample, bit for bit, with each row
loaded serving four outputs. Only the short recursive parts (the denominators) run
sample by sample. The rings a block reads are mirrored (each sample written twice,
``R`` rows apart) so that the rows of any ``R`` consecutive samples are contiguous;
ring lengths are powers of two, a row found with a mask instead of a division.

Every operation of a case is the one the simulator did before the blocks (commit
008f18d), in the same order; ``tests/test_engine.py`` checks the results bit for bit
against that engine's.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

__all__ = ["simulate_chunks"]


@njit(cache=True, fastmath={"contract"})
def _ss_out(C, D, x, u, out, nc):
    """out[c] = C x[:, c] + D u[c]"""
    n = C.shape[0]
    for c in range(nc):
        out[c] = D * u[c]
    for i in range(n):
        g = C[i]
        if g != 0.0:
            for c in range(nc):
                out[c] += g * x[i, c]


@njit(cache=True, fastmath={"contract"})
def _ss_update(A, B, x, u, tmp, nc):
    """x <- A x + B u (shared matrices)."""
    n = A.shape[0]
    # The case index innermost, contiguous: the loops over c vectorise.
    for i in range(n):
        b = B[i]
        for c in range(nc):
            tmp[i, c] = b * u[c]
        for j in range(n):
            a = A[i, j]
            if a != 0.0:
                for c in range(nc):
                    tmp[i, c] += a * x[j, c]
    for i in range(n):
        for c in range(nc):
            x[i, c] = tmp[i, c]


@njit(cache=True, fastmath={"contract"})
def _plant_out(C, x, out, nc):
    """out[c] = C[:, c] . x[:, c] (per-case matrices, D = 0)."""
    n = C.shape[0]
    for c in range(nc):
        out[c] = 0.0
    for i in range(n):
        for c in range(nc):
            out[c] += C[i, c] * x[i, c]


@njit(cache=True, fastmath={"contract"})
def _plant_update(ptr, cols, A, B, x, u, tmp, nc):
    """x <- A x + B u with per-case matrices; A in compressed rows over the cases'
    common pattern: row i holds A[ptr[i]:ptr[i + 1], c] at columns cols[ptr[i]:ptr[i + 1]].

    The benchmark's plants are modal (2 x 2 blocks): 23 of the VCM's 144 entries.
    """
    n = B.shape[0]
    for i in range(n):
        for c in range(nc):
            tmp[i, c] = B[i, c] * u[c]
        for p in range(ptr[i], ptr[i + 1]):
            j = cols[p]
            for c in range(nc):
                tmp[i, c] += A[p, c] * x[j, c]
    for i in range(n):
        for c in range(nc):
            x[i, c] = tmp[i, c]


@njit(cache=True, fastmath={"contract"})
def _fir_ahead(x, top, num, out, nb, nc):
    """out[b, c] = sum_j num[j] x[top + b - j, c] for the ``nb`` outputs of a block.

    Each output is one chain of multiply-adds in tap order ``j = 0, 1, ...`` starting
    from 0, the operations of computing it alone (bit for bit). Four outputs a pass
    share the rows they read (11 rows loaded for 32 multiply-adds, against 9 for 8
    one output at a time), which keeps the loop on the multiply-add units rather than
    the loads; each group of four runs through all the taps before the next (taps
    outermost over the groups ran at half the speed).
    """
    nt = num.shape[0]
    for b in range(nb):
        for c in range(nc):
            out[b, c] = 0.0
    nb4 = nb - nb % 4
    for b in range(0, nb4, 4):
        j = 0
        while j + 8 <= nt:
            g0, g1, g2, g3 = num[j], num[j + 1], num[j + 2], num[j + 3]
            g4, g5, g6, g7 = num[j + 4], num[j + 5], num[j + 6], num[j + 7]
            r = top + b - j  # tap j of output b; output b + i reads rows r + i - 0..7
            for c in range(nc):
                x0, x1, x2, x3 = x[r + 3, c], x[r + 2, c], x[r + 1, c], x[r, c]
                x4, x5, x6, x7 = x[r - 1, c], x[r - 2, c], x[r - 3, c], x[r - 4, c]
                x8, x9, x10 = x[r - 5, c], x[r - 6, c], x[r - 7, c]
                out[b, c] = (out[b, c] + g0 * x3 + g1 * x4 + g2 * x5 + g3 * x6 + g4 * x7 + g5 * x8 + g6 * x9
                             + g7 * x10)
                out[b + 1, c] = (out[b + 1, c] + g0 * x2 + g1 * x3 + g2 * x4 + g3 * x5 + g4 * x6 + g5 * x7
                                 + g6 * x8 + g7 * x9)
                out[b + 2, c] = (out[b + 2, c] + g0 * x1 + g1 * x2 + g2 * x3 + g3 * x4 + g4 * x5 + g5 * x6
                                 + g6 * x7 + g7 * x8)
                out[b + 3, c] = (out[b + 3, c] + g0 * x0 + g1 * x1 + g2 * x2 + g3 * x3 + g4 * x4 + g5 * x5
                                 + g6 * x6 + g7 * x7)
            j += 8
        _fir_taps(x, top, num, out, b, b + 4, j, nc)
    for b in range(nb4, nb):
        j = 0
        while j + 8 <= nt:
            g0, g1, g2, g3 = num[j], num[j + 1], num[j + 2], num[j + 3]
            g4, g5, g6, g7 = num[j + 4], num[j + 5], num[j + 6], num[j + 7]
            r = top + b - j
            for c in range(nc):
                out[b, c] = (out[b, c] + g0 * x[r, c] + g1 * x[r - 1, c] + g2 * x[r - 2, c] + g3 * x[r - 3, c]
                             + g4 * x[r - 4, c] + g5 * x[r - 5, c] + g6 * x[r - 6, c] + g7 * x[r - 7, c])
            j += 8
        _fir_taps(x, top, num, out, b, b + 1, j, nc)


@njit(cache=True, fastmath={"contract"})
def _fir_taps(x, top, num, out, b0, b1, j0, nc):
    """The taps from ``j0`` on of outputs ``b0 <= b < b1``, one a pass (those left over
    from the passes of eight)."""
    for j in range(j0, num.shape[0]):
        g = num[j]
        for b in range(b0, b1):
            r = top + b - j
            for c in range(nc):
                out[b, c] += g * x[r, c]


@njit(cache=True, fastmath={"contract"}, inline="always")
def _put(ring, t, v, nc):
    """Write ``v`` as time ``t`` of a mirrored ring (rows ``t mod R`` and ``t mod R + R``)."""
    half = ring.shape[0] >> 1
    i = t & (half - 1)
    for c in range(nc):
        ring[i, c] = v[c]
        ring[i + half, c] = v[c]


@njit(cache=True, inline="always")
def _window_top(ring, t_last, nb):
    """Row of the first of ``nb`` consecutive times ending at ``t_last`` in a mirrored
    ring: the rows of times ``t_last - s`` are ``row(t_last) - s`` for ``0 <= s < R``."""
    half = ring.shape[0] >> 1
    return (t_last & (half - 1)) + half - (nb - 1)


@njit(cache=True, fastmath={"contract"}, inline="always")
def _recursion(k, fir, b, num_out, den, y_hist, nc):
    """num_out[c] = fir[b, c] - sum_{i >= 1} den[i] y[k - i, c]; y[k] = num_out
    (y_hist a ring of power-of-two length >= len(den))."""
    mask = y_hist.shape[0] - 1
    for c in range(nc):
        num_out[c] = fir[b, c]
    for i in range(1, den.shape[0]):
        g = den[i]
        ii = (k - i) & mask
        for c in range(nc):
            num_out[c] -= g * y_hist[ii, c]
    ik = k & mask
    for c in range(nc):
        y_hist[ik, c] = num_out[c]


@njit(cache=True)
def _same_filter(nq, dq, Dq, nh, dh, Dh, m):
    """True when h is q (the report's Q filter): then ``Dq = Dh + m`` and, by
    linearity, ``d_hat = F(aN z^-Dq d_hat + (1 - aN) z^-Dh w)`` needs one filter F."""
    if nq.shape[0] != nh.shape[0] or dq.shape[0] != dh.shape[0] or Dq != Dh + m:
        return False
    for i in range(nq.shape[0]):
        if nq[i] != nh[i]:
            return False
    for i in range(dq.shape[0]):
        if dq[i] != dh[i]:
            return False
    return True


# One RDOB's sample, in three parts (the compiled loop calls them in turn):
#     w = P_n^-1 y_hat - z^-m u;  d_hat = aN (nq/dq) z^-Dq d_hat + (1 - aN) (nh/dh) z^-Dh w,
# the block part once every ``block`` samples. (Inlining them, inline="always", ran no
# faster and took a third longer to compile.)


@njit(cache=True, fastmath={"contract"})
def _rdob_w(k, yhat, Ai, Bi, Ci, Di, xi, tmpi, m, hw, u_hist, w, nc):
    """w[k] = P_n^-1 y_hat - u[k - m] into the mirrored ring ``hw`` (and ``w``); ``xi``
    the inverse's state, ``tmpi`` its scratch; u_hist the applied input."""
    _ss_out(Ci, Di, xi, yhat, w, nc)
    _ss_update(Ai, Bi, xi, yhat, tmpi, nc)
    iu_m = (k - m) & (u_hist.shape[0] - 1)
    for c in range(nc):
        w[c] = w[c] - u_hist[iu_m, c]
    _put(hw, k, w, nc)


@njit(cache=True, fastmath={"contract"})
def _rdob_block(k, aN, Dq, Dh, block, same, nq, nh, hw, hd, hv, fq, fh, nc):
    """The FIR parts fq, fh of the ``block`` outputs from ``k`` on (``k`` a multiple of
    ``block``, a power of two ``<= Dq`` and ``<= Dh + 1``: their inputs are known now).
    hw, hd: mirrored rings of w and d_hat (the z^-N delays), hv that of the shared
    filter's input ``v = aN d_hat(t - Dq) + (1 - aN) w(t - Dh)``, filled here."""
    last = k + block - 1
    if same:
        mask_d, mask_w = (hd.shape[0] >> 1) - 1, (hw.shape[0] >> 1) - 1
        half_v = hv.shape[0] >> 1
        for t in range(k, last + 1):
            jd, jw, iv = (t - Dq) & mask_d, (t - Dh) & mask_w, t & (half_v - 1)
            for c in range(nc):
                v = aN * hd[jd, c] + (1.0 - aN) * hw[jw, c]
                hv[iv, c] = v
                hv[iv + half_v, c] = v
        _fir_ahead(hv, _window_top(hv, last, block), nq, fq, block, nc)
    else:
        _fir_ahead(hd, _window_top(hd, last - Dq, block), nq, fq, block, nc)
        _fir_ahead(hw, _window_top(hw, last - Dh, block), nh, fh, block, nc)


@njit(cache=True, fastmath={"contract"})
def _rdob_dhat(k, aN, block, same, dq, dh, yq, yh, fq, fh, hd, sq, sh, dhat, nc):
    """d_hat[k] from the block's FIR parts and the filters' recursions (output histories
    yq, yh), into ``dhat`` and the ring ``hd``; sq, sh scratch."""
    b = k & (block - 1)
    _recursion(k, fq, b, sq, dq, yq, nc)
    if same:
        for c in range(nc):
            dhat[c] = sq[c]
    else:
        _recursion(k, fh, b, sh, dh, yh, nc)
        for c in range(nc):
            dhat[c] = aN * sq[c] + (1.0 - aN) * sh[c]
    _put(hd, k, dhat, nc)


@njit(cache=True)
def _ring_rows(span):
    """The power-of-two length of a ring holding ``span`` consecutive samples (>= 1)."""
    r = 1
    while r < span:
        r *= 2
    return r


@njit(cache=True)
def _rdob_buffers(nq, dq, Dq, nh, dh, Dh, m, block, nc):
    """One RDOB's rings and histories, zero (the loop starts at rest): the mirrored
    rings of w, d_hat and the shared filter's input, long enough for a block's reads
    (``D + taps + block`` samples); the filters' output histories; the block outputs;
    the input history (``m + 1`` samples)."""
    hw = np.zeros((2 * _ring_rows(Dh + nh.shape[0] + block), nc))
    hd = np.zeros((2 * _ring_rows(Dq + nq.shape[0] + block), nc))
    hv = np.zeros((2 * _ring_rows(nq.shape[0] + block), nc))
    yq = np.zeros((_ring_rows(dq.shape[0]), nc))
    yh = np.zeros((_ring_rows(dh.shape[0]), nc))
    fq = np.zeros((block, nc))
    fh = np.zeros((block, nc))
    uh = np.zeros((_ring_rows(m + 1), nc))
    return hw, hd, hv, yq, yh, fq, fh, uh


@njit(cache=True, fastmath={"contract"}, nogil=True)
def _run_chunk(
    d_force, d_out, d_noise,
    pv_ptr, pv_cols, Av, Bv, Cv, pm_ptr, pm_cols, Am, Bm, Cm, has_pzt,
    Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
    v_on, Aiv, Biv, Civ, Div, v_aN, v_m, v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh,
    v_block,
    m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
    m_block,
    u_lim, k0, n_sec, saturate,
    sec_sum, sec_sq, stats, rec_on, rec_pes, rec_ym, rec_uv, rec_um,
):
    nc = Av.shape[1]
    n = d_force.shape[0]
    # States of the plants, controllers, P_m_hat and RDOB inverses, each with its scratch
    # for the update x <- A x + B u.
    xv = np.zeros((Bv.shape[0], nc))
    tv = np.zeros_like(xv)
    xm = np.zeros((Bm.shape[0], nc))
    tm = np.zeros_like(xm)
    xcv = np.zeros((Acv.shape[0], nc))
    tcv = np.zeros_like(xcv)
    xcm = np.zeros((Acm.shape[0], nc))
    tcm = np.zeros_like(xcm)
    xph = np.zeros((Aph.shape[0], nc))
    tph = np.zeros_like(xph)
    xiv = np.zeros((Aiv.shape[0], nc))
    tiv = np.zeros_like(xiv)
    xim = np.zeros((Aim.shape[0], nc))
    tim = np.zeros_like(xim)
    # Each RDOB's rings, filter histories, block outputs and input history (_rdob_buffers).
    v_same = _same_filter(v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh, v_m)
    m_same = _same_filter(m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh, m_m)
    hwv, hdv, hvv, yqv, yhv, fqv, fhv, uvh = _rdob_buffers(v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh, v_m, v_block, nc)
    hwm, hdm, hvm, yqm, yhm, fqm, fhm, umh = _rdob_buffers(m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh, m_m, m_block, nc)
    sq = np.zeros(nc)  # scratch of the RDOB parts: the two filters' outputs, and w
    sh = np.zeros(nc)
    w = np.zeros(nc)
    # Signals of the current sample, one per case.
    yv = np.zeros(nc)
    ym = np.zeros(nc)
    e = np.zeros(nc)
    ev = np.zeros(nc)
    neg = np.zeros(nc)
    uv = np.zeros(nc)
    um = np.zeros(nc)
    uv_tot = np.zeros(nc)
    ymh = np.zeros(nc)
    dv = np.zeros(nc)
    dm = np.zeros(nc)
    for k in range(n):
        _plant_out(Cv, xv, yv, nc)
        if has_pzt:
            _plant_out(Cm, xm, ym, nc)
        for c in range(nc):
            pes = yv[c] + ym[c] + d_out[k] + d_noise[k]
            e[c] = -pes
            if not (abs(pes) < 1e6):
                stats[9, c] = 1.0
        if has_pzt:
            _ss_out(Ccm, Dcm, xcm, e, um, nc)
            _ss_update(Acm, Bcm, xcm, e, tcm, nc)
            if m_on:
                for c in range(nc):
                    neg[c] = -e[c]
                _rdob_w(k, neg, Aim, Bim, Cim, Dim, xim, tim, m_m, hwm, umh, w, nc)
                if k & (m_block - 1) == 0:
                    _rdob_block(k, m_aN, m_Dq, m_Dh, m_block, m_same, m_nq, m_nh, hwm, hdm, hvm, fqm, fhm, nc)
                _rdob_dhat(k, m_aN, m_block, m_same, m_dq, m_dh, yqm, yhm, fqm, fhm, hdm, sq, sh, dm, nc)
                for c in range(nc):
                    um[c] -= dm[c]
            for c in range(nc):
                if abs(um[c]) > u_lim:
                    stats[8, c] += 1.0
                    if saturate:
                        um[c] = u_lim if um[c] > 0 else -u_lim
            iu = k & (umh.shape[0] - 1)
            for c in range(nc):
                umh[iu, c] = um[c]
            _ss_out(Cph, Dph, xph, um, ymh, nc)
            _ss_update(Aph, Bph, xph, um, tph, nc)
            for c in range(nc):
                ev[c] = e[c] + ymh[c]
        else:
            for c in range(nc):
                ev[c] = e[c]
        _ss_out(Ccv, Dcv, xcv, ev, uv, nc)
        _ss_update(Acv, Bcv, xcv, ev, tcv, nc)
        if v_on:
            for c in range(nc):
                neg[c] = -ev[c]
            _rdob_w(k, neg, Aiv, Biv, Civ, Div, xiv, tiv, v_m, hwv, uvh, w, nc)
            if k & (v_block - 1) == 0:
                _rdob_block(k, v_aN, v_Dq, v_Dh, v_block, v_same, v_nq, v_nh, hwv, hdv, hvv, fqv, fhv, nc)
            _rdob_dhat(k, v_aN, v_block, v_same, v_dq, v_dh, yqv, yhv, fqv, fhv, hdv, sq, sh, dv, nc)
            for c in range(nc):
                uv[c] -= dv[c]
        iu = k & (uvh.shape[0] - 1)
        for c in range(nc):
            uvh[iu, c] = uv[c]
            uv_tot[c] = uv[c] + d_force[k]
        _plant_update(pv_ptr, pv_cols, Av, Bv, xv, uv_tot, tv, nc)
        if has_pzt:
            _plant_update(pm_ptr, pm_cols, Am, Bm, xm, um, tm, nc)
        if rec_on:
            for c in range(rec_pes.shape[0]):
                rec_pes[c, k] = -e[c]
                rec_ym[c, k] = ym[c]
                rec_uv[c, k] = uv[c]
                rec_um[c, k] = um[c]
        if k >= k0:
            s = (k - k0) % n_sec
            for c in range(nc):
                p = -e[c]
                sec_sum[s, c] += p
                sec_sq[s, c] += p * p
                if p > stats[0, c]:
                    stats[0, c] = p
                if p < stats[1, c]:
                    stats[1, c] = p
                stats[2, c] += p
                stats[3, c] += p * p
                y = ym[c]
                stats[4, c] += y
                stats[5, c] += y * y
                if abs(y) > stats[6, c]:
                    stats[6, c] = abs(y)
                stats[7, c] += 1.0


def simulate_chunks(
    n_chunks, bounds,
    d_force, d_out, d_noise,
    pv_ptr, pv_cols, Av, Bv, Cv, pm_ptr, pm_cols, Am, Bm, Cm, has_pzt,
    Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
    v_on, Aiv, Biv, Civ, Div, v_aN, v_m, v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh,
    v_block,
    m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
    m_block,
    u_lim, k0, n_sec, saturate, sec_sum, sec_sq, stats, n_rec, rec_pes, rec_ym, rec_uv, rec_um,
):
    """Run the cases split into ``n_chunks`` contiguous chunks, one thread each.

    ``stats`` rows: 0 max PES, 1 min PES, 2 sum PES, 3 sum PES^2, 4 sum y_m, 5 sum y_m^2,
    6 max |y_m|, 7 kept samples, 8 saturated samples, 9 diverged flag. The first
    ``n_rec`` cases (in chunk 0) are recorded sample by sample.

    The chunk loop releases the GIL, so Python threads run the chunks in parallel; a
    numba ``prange`` over chunks ran no faster and doubled the first compilation
    (11 s against 6 s here), which every fresh install pays once.
    """

    def run(ch: int) -> None:
        a, b = int(bounds[ch]), int(bounds[ch + 1])
        # Each chunk accumulates into arrays of its own: neighbouring chunks' columns of
        # one array share cache lines, written every sample by both cores.
        own_sum, own_sq, own_stats = (np.ascontiguousarray(x[:, a:b]) for x in (sec_sum, sec_sq, stats))
        _run_chunk(
            d_force, d_out, d_noise,
            pv_ptr, pv_cols,
            np.ascontiguousarray(Av[:, a:b]), np.ascontiguousarray(Bv[:, a:b]), np.ascontiguousarray(Cv[:, a:b]),
            pm_ptr, pm_cols,
            np.ascontiguousarray(Am[:, a:b]), np.ascontiguousarray(Bm[:, a:b]), np.ascontiguousarray(Cm[:, a:b]),
            has_pzt,
            Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
            v_on, Aiv, Biv, Civ, Div, v_aN, v_m, v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh,
    v_block,
            m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
    m_block,
            u_lim, k0, n_sec, saturate,
            own_sum, own_sq, own_stats, ch == 0 and n_rec > 0,
            rec_pes, rec_ym, rec_uv, rec_um,
        )
        sec_sum[:, a:b], sec_sq[:, a:b], stats[:, a:b] = own_sum, own_sq, own_stats

    if n_chunks == 1:
        run(0)
        return
    with ThreadPoolExecutor(max_workers=n_chunks) as pool:
        for f in [pool.submit(run, ch) for ch in range(n_chunks)]:
            f.result()  # re-raises a chunk's exception
