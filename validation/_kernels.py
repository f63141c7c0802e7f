"""Compiled inner loop of the closed-loop simulator (numba).

One candidate, many plant cases: every per-case array has the case index last so the
innermost loops run over cases and vectorise. The RDOB's ``z^-N`` delays are ring
buffers, never shift-register states.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["simulate_chunks"]


@njit(cache=True, fastmath=False)
def _ss_out(C, D, x, u, out, nc):
    """out[c] = C x[:, c] + D u[c]"""
    n = C.shape[0]
    for c in range(nc):
        acc = D * u[c]
        for i in range(n):
            acc += C[i] * x[i, c]
        out[c] = acc


@njit(cache=True, fastmath=False)
def _ss_update(A, B, x, u, tmp, nc):
    """x <- A x + B u (shared matrices)."""
    n = A.shape[0]
    for i in range(n):
        for c in range(nc):
            acc = B[i] * u[c]
            for j in range(n):
                acc += A[i, j] * x[j, c]
            tmp[i, c] = acc
    for i in range(n):
        for c in range(nc):
            x[i, c] = tmp[i, c]


@njit(cache=True, fastmath=False)
def _plant_out(C, x, out, nc):
    """out[c] = C[:, c] . x[:, c] (per-case matrices, D = 0)."""
    n = C.shape[0]
    for c in range(nc):
        acc = 0.0
        for i in range(n):
            acc += C[i, c] * x[i, c]
        out[c] = acc


@njit(cache=True, fastmath=False)
def _plant_update(A, B, x, u, tmp, nc):
    """x <- A x + B u with per-case A[i, j, c], B[i, c]."""
    n = A.shape[0]
    for i in range(n):
        for c in range(nc):
            acc = B[i, c] * u[c]
            for j in range(n):
                acc += A[i, j, c] * x[j, c]
            tmp[i, c] = acc
    for i in range(n):
        for c in range(nc):
            x[i, c] = tmp[i, c]


@njit(cache=True, fastmath=False)
def _rdob_step(k, yhat, u_hist, Ai, Bi, Ci, Di, xi, tmpi, aN, N, m, adv, nq, dq, hw, hv, hd, dhat, a_tmp, nc):
    """Disturbance estimate d_hat[k] of one RDOB for all cases.

    w = P_n^-1 y_hat - z^-m u;  v = aN z^-(N-adv) d_hat + (1 - aN) z^-(N-m-adv) w;
    d_hat = (nq / dq) v. Ring buffers: hw (len >= N-m-adv+1), hv (len nq), hd (len >= N-adv+1),
    u_hist (len m+1, the applied input).
    """
    _ss_out(Ci, Di, xi, yhat, a_tmp, nc)
    _ss_update(Ai, Bi, xi, yhat, tmpi, nc)
    Lw = hw.shape[0]
    Lv = hv.shape[0]
    Ld = hd.shape[0]
    Lu = u_hist.shape[0]
    iw = k % Lw
    iu_m = (k - m) % Lu
    for c in range(nc):
        hw[iw, c] = a_tmp[c] - u_hist[iu_m, c]
    iv = k % Lv
    iw_d = (k - (N - m - adv)) % Lw
    id_d = (k - (N - adv)) % Ld
    for c in range(nc):
        hv[iv, c] = aN * hd[id_d, c] + (1.0 - aN) * hw[iw_d, c]
    for c in range(nc):
        dhat[c] = 0.0
    for j in range(nq.shape[0]):
        jj = (k - j) % Lv
        g = nq[j]
        for c in range(nc):
            dhat[c] += g * hv[jj, c]
    for i in range(1, dq.shape[0]):
        ii = (k - i) % Ld
        g = dq[i]
        for c in range(nc):
            dhat[c] -= g * hd[ii, c]
    idk = k % Ld
    for c in range(nc):
        hd[idk, c] = dhat[c]


@njit(cache=True, fastmath=False)
def _run_chunk(
    d_force, d_out, d_noise,
    Av, Bv, Cv, Am, Bm, Cm, has_pzt,
    Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
    v_on, Aiv, Biv, Civ, Div, v_aN, v_N, v_m, v_adv, v_nq, v_dq, v_lw, v_ld,
    m_on, Aim, Bim, Cim, Dim, m_aN, m_N, m_m, m_adv, m_nq, m_dq, m_lw, m_ld,
    u_lim, k0, n_sec, saturate,
    sec_sum, sec_sq, stats, rec_on, rec_pes, rec_ym, rec_uv, rec_um,
):
    nc = Av.shape[2]
    n = d_force.shape[0]
    xv = np.zeros((Av.shape[0], nc)); tv = np.zeros_like(xv)
    xm = np.zeros((Am.shape[0], nc)); tm = np.zeros_like(xm)
    xcv = np.zeros((Acv.shape[0], nc)); tcv = np.zeros_like(xcv)
    xcm = np.zeros((Acm.shape[0], nc)); tcm = np.zeros_like(xcm)
    xph = np.zeros((Aph.shape[0], nc)); tph = np.zeros_like(xph)
    xiv = np.zeros((Aiv.shape[0], nc)); tiv = np.zeros_like(xiv)
    xim = np.zeros((Aim.shape[0], nc)); tim = np.zeros_like(xim)
    hwv = np.zeros((v_lw, nc)); hvv = np.zeros((v_nq.shape[0], nc)); hdv = np.zeros((v_ld, nc))
    hwm = np.zeros((m_lw, nc)); hvm = np.zeros((m_nq.shape[0], nc)); hdm = np.zeros((m_ld, nc))
    uvh = np.zeros((v_m + 1, nc)); umh = np.zeros((m_m + 1, nc))
    yv = np.zeros(nc); ym = np.zeros(nc); e = np.zeros(nc); ev = np.zeros(nc); neg = np.zeros(nc)
    uv = np.zeros(nc); um = np.zeros(nc); uv_tot = np.zeros(nc); ymh = np.zeros(nc)
    dv = np.zeros(nc); dm = np.zeros(nc); atmp = np.zeros(nc)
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
                _rdob_step(k, neg, umh, Aim, Bim, Cim, Dim, xim, tim, m_aN, m_N, m_m, m_adv, m_nq, m_dq,
                           hwm, hvm, hdm, dm, atmp, nc)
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
            _rdob_step(k, neg, uvh, Aiv, Biv, Civ, Div, xiv, tiv, v_aN, v_N, v_m, v_adv, v_nq, v_dq,
                       hwv, hvv, hdv, dv, atmp, nc)
            for c in range(nc):
                uv[c] -= dv[c]
        iu = k % uvh.shape[0]
        for c in range(nc):
            uvh[iu, c] = uv[c]
            uv_tot[c] = uv[c] + d_force[k]
        _plant_update(Av, Bv, xv, uv_tot, tv, nc)
        if has_pzt:
            _plant_update(Am, Bm, xm, um, tm, nc)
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


@njit(cache=True, parallel=True)
def simulate_chunks(
    n_chunks, bounds,
    d_force, d_out, d_noise,
    Av, Bv, Cv, Am, Bm, Cm, has_pzt,
    Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
    v_on, Aiv, Biv, Civ, Div, v_aN, v_N, v_m, v_adv, v_nq, v_dq, v_lw, v_ld,
    m_on, Aim, Bim, Cim, Dim, m_aN, m_N, m_m, m_adv, m_nq, m_dq, m_lw, m_ld,
    u_lim, k0, n_sec, saturate, sec_sum, sec_sq, stats, n_rec, rec_pes, rec_ym, rec_uv, rec_um,
):
    """Run the cases split into ``n_chunks`` contiguous chunks in parallel.

    ``stats`` rows: 0 max PES, 1 min PES, 2 sum PES, 3 sum PES^2, 4 sum y_m, 5 sum y_m^2,
    6 max |y_m|, 7 kept samples, 8 saturated samples, 9 diverged flag. The first
    ``n_rec`` cases (in chunk 0) are recorded sample by sample.
    """
    for ch in prange(n_chunks):
        a, b = bounds[ch], bounds[ch + 1]
        rec_on = ch == 0 and n_rec > 0
        _run_chunk(
            d_force, d_out, d_noise,
            np.ascontiguousarray(Av[:, :, a:b]), np.ascontiguousarray(Bv[:, a:b]), np.ascontiguousarray(Cv[:, a:b]),
            np.ascontiguousarray(Am[:, :, a:b]), np.ascontiguousarray(Bm[:, a:b]), np.ascontiguousarray(Cm[:, a:b]),
            has_pzt,
            Acv, Bcv, Ccv, Dcv, Acm, Bcm, Ccm, Dcm, Aph, Bph, Cph, Dph,
            v_on, Aiv, Biv, Civ, Div, v_aN, v_N, v_m, v_adv, v_nq, v_dq, v_lw, v_ld,
            m_on, Aim, Bim, Cim, Dim, m_aN, m_N, m_m, m_adv, m_nq, m_dq, m_lw, m_ld,
            u_lim, k0, n_sec, saturate,
            sec_sum[:, a:b], sec_sq[:, a:b], stats[:, a:b], rec_on,
            rec_pes, rec_ym, rec_uv, rec_um,
        )
