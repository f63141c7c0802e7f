"""Compiled inner loop of the closed-loop simulator (numba).

One candidate, many plant cases: every per-case array has the case index last so the
innermost loops run over cases and vectorise. The RDOB's ``z^-N`` delays are ring
buffers, never shift-register states.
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
def _iir(k, x_hist, y_hist, num, den, delay, nc, out):
    """out[c] = (num/den)(x delayed by ``delay``) at step k; x_hist holds x, y_hist the output.

    Ring buffers: x_hist (len >= delay + len(num)), y_hist (len >= len(den)).
    """
    Lx = x_hist.shape[0]
    Ly = y_hist.shape[0]
    for c in range(nc):
        out[c] = 0.0
    # one modulo per call, then a wrap by comparison: a division per tap costs about
    # as much as the tap's multiply-adds over all cases
    jj = (k - delay) % Lx
    nt = num.shape[0]
    j = 0
    # Four taps a pass: the same chain of multiply-adds in the same order as one tap a
    # pass, with a quarter of the loads and stores of out (the long zero-phase FIRs).
    while j + 4 <= nt:
        j1 = jj - 1 if jj >= 1 else jj - 1 + Lx
        j2 = j1 - 1 if j1 >= 1 else j1 - 1 + Lx
        j3 = j2 - 1 if j2 >= 1 else j2 - 1 + Lx
        g0, g1, g2, g3 = num[j], num[j + 1], num[j + 2], num[j + 3]
        for c in range(nc):
            out[c] = out[c] + g0 * x_hist[jj, c] + g1 * x_hist[j1, c] + g2 * x_hist[j2, c] + g3 * x_hist[j3, c]
        jj = j3 - 1 if j3 >= 1 else j3 - 1 + Lx
        j += 4
    while j < nt:
        g = num[j]
        for c in range(nc):
            out[c] += g * x_hist[jj, c]
        jj = jj - 1 if jj >= 1 else jj - 1 + Lx
        j += 1
    ii = (k - 1) % Ly
    for i in range(1, den.shape[0]):
        g = den[i]
        for c in range(nc):
            out[c] -= g * y_hist[ii, c]
        ii -= 1
        if ii < 0:
            ii += Ly
    ik = k % Ly
    for c in range(nc):
        y_hist[ik, c] = out[c]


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


@njit(cache=True, fastmath={"contract"})
def _rdob_step(k, yhat, u_hist, Ai, Bi, Ci, Di, xi, tmpi, aN, m, nq, dq, Dq, nh, dh, Dh,
               hw, hd, yq, yh, sq, sh, dhat, a_tmp, nc, same, hv):
    """Disturbance estimate d_hat[k] of one RDOB for all cases.

    w = P_n^-1 y_hat - z^-m u;  d_hat = aN (nq/dq) z^-Dq d_hat + (1 - aN) (nh/dh) z^-Dh w.
    hw, hd: ring buffers of w and d_hat (the z^-N delays); yq, yh: output histories of
    the two filters; u_hist: the applied input (len m + 1).
    """
    _ss_out(Ci, Di, xi, yhat, a_tmp, nc)
    _ss_update(Ai, Bi, xi, yhat, tmpi, nc)
    Lw = hw.shape[0]
    Lu = u_hist.shape[0]
    iw = k % Lw
    iu_m = (k - m) % Lu
    for c in range(nc):
        hw[iw, c] = a_tmp[c] - u_hist[iu_m, c]
    idk = k % hd.shape[0]
    if same:
        # One pass of the shared filter over v = aN d_hat(k - Dq) + (1 - aN) w(k - Dh).
        iv = k % hv.shape[0]
        jd = (k - Dq) % hd.shape[0]
        jw = (k - Dh) % Lw
        for c in range(nc):
            hv[iv, c] = aN * hd[jd, c] + (1.0 - aN) * hw[jw, c]
        _iir(k, hv, yq, nq, dq, 0, nc, sq)
        for c in range(nc):
            dhat[c] = sq[c]
            hd[idk, c] = dhat[c]
        return
    _iir(k, hd, yq, nq, dq, Dq, nc, sq)
    _iir(k, hw, yh, nh, dh, Dh, nc, sh)
    for c in range(nc):
        dhat[c] = aN * sq[c] + (1.0 - aN) * sh[c]
        hd[idk, c] = dhat[c]


@njit(cache=True, fastmath={"contract"}, nogil=True)
def _run_chunk(
    d_force, d_out, d_noise,
    pv_ptr, pv_cols, Av, Bv, Cv, pm_ptr, pm_cols, Am, Bm, Cm, has_pzt,
    Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
    v_on, Aiv, Biv, Civ, Div, v_aN, v_m, v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh,
    m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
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
    # Each RDOB's ring buffers, filter histories and input history (see _rdob_step).
    hwv = np.zeros((v_Dh + v_nh.shape[0], nc))
    hdv = np.zeros((v_Dq + v_nq.shape[0], nc))
    yqv = np.zeros((v_dq.shape[0], nc))
    yhv = np.zeros((v_dh.shape[0], nc))
    hwm = np.zeros((m_Dh + m_nh.shape[0], nc))
    hdm = np.zeros((m_Dq + m_nq.shape[0], nc))
    yqm = np.zeros((m_dq.shape[0], nc))
    yhm = np.zeros((m_dh.shape[0], nc))
    sq = np.zeros(nc)
    sh = np.zeros(nc)
    v_same = _same_filter(v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh, v_m)
    m_same = _same_filter(m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh, m_m)
    hvv = np.zeros((v_nq.shape[0], nc))
    hvm = np.zeros((m_nq.shape[0], nc))
    uvh = np.zeros((v_m + 1, nc))
    umh = np.zeros((m_m + 1, nc))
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
    atmp = np.zeros(nc)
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
                _rdob_step(k, neg, umh, Aim, Bim, Cim, Dim, xim, tim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh,
                           m_Dh, hwm, hdm, yqm, yhm, sq, sh, dm, atmp, nc, m_same, hvm)
                for c in range(nc):
                    um[c] -= dm[c]
            for c in range(nc):
                if abs(um[c]) > u_lim:
                    stats[8, c] += 1.0
                    if saturate:
                        um[c] = u_lim if um[c] > 0 else -u_lim
            iu = k % umh.shape[0]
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
            _rdob_step(k, neg, uvh, Aiv, Biv, Civ, Div, xiv, tiv, v_aN, v_m, v_nq, v_dq, v_Dq, v_nh, v_dh, v_Dh,
                       hwv, hdv, yqv, yhv, sq, sh, dv, atmp, nc, v_same, hvv)
            for c in range(nc):
                uv[c] -= dv[c]
        iu = k % uvh.shape[0]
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
    m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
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
            m_on, Aim, Bim, Cim, Dim, m_aN, m_m, m_nq, m_dq, m_Dq, m_nh, m_dh, m_Dh,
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
