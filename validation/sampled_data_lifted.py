"""The sampled-data protocol's disturbances and figures as one LTI model at the PES rate
(lifting): exact second moments of the head position between PES samples, the
disturbance spectrum the convex redesign sees at the PES instants, and the H2 limits.

Over one PES period ``k`` the benchmark's loop (``docs/ieej2022.md``, "Loop timing") is
linear in the state ``s(k)`` at the PES instant, the controller outputs ``u(k) = [u_v;
u_m]`` (held over the period) and the period's ``M`` noise samples of every source
``w(k)`` (``M n_src`` values, each independent with variance 1/12, scaled here to unit
variance):

    s(k+1)  = A s(k) + B u(k) + G w(k)
    y(k)    = C s(k)                                   (head position at k T_s: the PES without the RRO)
    z_m(k)  = Cz[m] s(k) + Dzu[m] u(k) + Dzw[m] w(k)    (head position at k T_s + m T_s/M)
    p_m(k)  = Cp[m] s(k) + Dpu[m] u(k)                  (PZT displacement at the same instants)

with ``s = [x_vcm; x_pzt; x_Fmv; x_Fmp; x_sources]`` (the continuous plants ZOH at
``T_s/M``, the multirate filters at ``T_u``, the source filters at ``T_s/M``).
:func:`lifted_plant` builds it by composing the ``M`` sub-steps exactly as the
simulation steps them (:mod:`validation.sampled_data`), so it is the simulation's
model, not an approximation of it (tested against it).

A PES-rate controller closed around it (:func:`predicted_figures`) gives the stationary
covariance by a discrete Lyapunov equation, hence the expected mean square of the head
position over the sub-steps: the benchmark's figure of merit without the finite
window's randomness and without the RRO (which enters the PES only: its part is added
from the closed loop's response at the harmonics).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import control
import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

from dualservo.design.dualstage import DualStageDesign
from dualservo.design.h2 import H2Limit
from dualservo.design.plants import ModalPlant, PlantCase, continuous_ss
from dualservo.validation.bounds import NrroH2Limit
from dualservo.validation.sampled_data import SampledDataModel

__all__ = ["LiftedPlant", "lifted_plant", "dlyap", "controller_from_pes", "closed_loop_covariance", "PredictedFigures",
           "predicted_figures", "disturbance_psd", "sampled_data_h2_limits", "sampled_data_h2_limit",
           "SampledDataH2Limit", "LiftedResponses", "lifted_responses", "pes_nrro_weight"]

UNIFORM_VARIANCE = 1.0 / 12.0  # uniform noise on [-0.5, 0.5)


@dataclass(frozen=True)
class LiftedPlant:
    """The lifted model of the module docstring, at the PES sample time ``dt`` [s].

    Shapes: ``A (n, n)``, ``B (n, 2)`` (columns: VCM, PZT controller outputs), ``G (n,
    n_w)``, ``C (1, n)``, ``Cz, Cp (M, n)``, ``Dzu, Dpu (M, 2)``, ``Dzw (M, n_w)``; the
    noise inputs unit-variance white. ``n_plants``: the leading states that are the
    plants and their multirate filters (the rest are the disturbance sources');
    ``vcm_states``: the leading states that are the VCM's.
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    Cz: np.ndarray
    Dzu: np.ndarray
    Dzw: np.ndarray
    Cp: np.ndarray
    Dpu: np.ndarray
    dt: float
    n_plants: int
    vcm_states: int

    @property
    def steps_per_sample(self) -> int:
        return self.Cz.shape[0]


def _zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    Ad, Bd, _, _, _ = sig.cont2discrete((A, B, np.zeros((1, A.shape[0])), np.zeros((1, B.shape[1]))), h,
                                        method="zoh")
    return Ad, Bd


def lifted_plant(case: PlantCase, model: SampledDataModel, dt: float) -> LiftedPlant:
    """The lifted model of ``case`` (modal plants with their multirate inputs) under
    ``model``'s sources, at PES sample time ``dt`` [s].

    Raises
    ------
    ValueError
        A case that is not dual stage with modal plants and multirate inputs, or a
        sub-step count that does not hold the input steps.
    """
    vcm, pzt = case.vcm, case.pzt
    if not (isinstance(vcm, ModalPlant) and isinstance(pzt, ModalPlant) and vcm.multirate is not None
            and pzt.multirate is not None):
        raise ValueError("the lifted sampled-data model needs a dual-stage case of modal plants with multirate inputs")
    M = model.steps_per_sample
    R = vcm.multirate.ratio
    if pzt.multirate.ratio != R or M % R:
        raise ValueError(f"{M} sub-steps a period do not hold the {R} input steps of both actuators")
    h = dt / M
    blocks = []  # (A_h, B_h, C) of the plants at h
    for p in (vcm, pzt):
        Ac, Bc, Cc, _ = continuous_ss(replace(p, multirate=None))
        Ad, Bd = _zoh(Ac, Bc, h)
        blocks.append((Ad, Bd, Cc))
    filters: list[tuple[np.ndarray, ...]] = []
    for mr in (vcm.multirate, pzt.multirate):
        f = mr.input_filter
        if f is None:
            filters.append((np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))))
        else:
            filters.append(tuple(np.atleast_2d(np.asarray(x, float)) for x in (f.A, f.B, f.C, f.D)))
    sources = []
    for s in model.sources:
        Ac, Bc, Cc, Dc = sig.tf2ss(s.noise.num, s.noise.den)
        Ad, Bd, Cd, Dd, _ = sig.cont2discrete((Ac, Bc, Cc, Dc), h, method="zoh")
        sources.append((Ad, Bd[:, :1] * np.sqrt(UNIFORM_VARIANCE), Cd[:1],
                        Dd[:1, :1] * np.sqrt(UNIFORM_VARIANCE) * float(s.noise.feedthrough), s.at))
    sizes = [blocks[0][0].shape[0], blocks[1][0].shape[0], filters[0][0].shape[0], filters[1][0].shape[0]] + [
        src[0].shape[0] for src in sources]
    offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    n, n_src = int(offs[-1]), len(sources)
    nw = n_src * M
    cols = n + 2 + nw  # the basis [s(k); u(k); w(k)], w ordered (sub-step, source)
    sl = [slice(int(offs[i]), int(offs[i + 1])) for i in range(len(sizes))]
    X = np.zeros((n, cols))
    X[:, :n] = np.eye(n)
    held = [np.zeros((1, cols)), np.zeros((1, cols))]  # the multirate filters' held outputs
    unit_u = [np.zeros((1, cols)), np.zeros((1, cols))]
    unit_u[0][0, n], unit_u[1][0, n + 1] = 1.0, 1.0
    Cz, Cp = np.zeros((M, cols)), np.zeros((M, cols))
    per_input = M // R
    for j in range(M):
        if j % per_input == 0:  # the filters step on the held u(k) (docs/ieej2022.md, "Loop timing")
            for a, (Af, Bf, Cf, Df) in enumerate(filters):
                s_f = sl[2 + a]
                held[a] = Cf @ X[s_f] + Df @ unit_u[a]
                X[s_f] = Af @ X[s_f] + Bf @ unit_u[a]
        w_j = np.zeros((n_src, cols))  # this sub-step's noise samples
        for i in range(n_src):
            w_j[i, n + 2 + j * n_src + i] = 1.0
        at_head = np.zeros((1, cols))
        at_vcm = np.zeros((1, cols))
        for i, (_, _, Cs, Ds, at) in enumerate(sources):
            d = Cs @ X[sl[4 + i]] + Ds @ w_j[i:i + 1]
            if at == "vcm_input":
                at_vcm += d
            else:
                at_head += d
        y_v = blocks[0][2] @ X[sl[0]]
        y_p = blocks[1][2] @ X[sl[1]]
        Cz[j], Cp[j] = (y_v + y_p + at_head)[0], y_p[0]
        # the sub-step's update: plants on their held inputs, sources on their noise
        X[sl[0]] = blocks[0][0] @ X[sl[0]] + blocks[0][1] @ (held[0] + at_vcm)
        X[sl[1]] = blocks[1][0] @ X[sl[1]] + blocks[1][1] @ held[1]
        for i, (As, Bs, *_) in enumerate(sources):
            X[sl[4 + i]] = As @ X[sl[4 + i]] + Bs @ w_j[i:i + 1]
    A, B, G = X[:, :n], X[:, n:n + 2], X[:, n + 2:]
    # a diagonal similarity balancing A (the states span tracks, track/s and filter units)
    _, (t, _) = sla.matrix_balance(A, permute=False, separate=True)
    A, B, G = A * (t[None, :] / t[:, None]), B / t[:, None], G / t[:, None]
    Cz_s, Cp_s = Cz[:, :n] * t[None, :], Cp[:, :n] * t[None, :]
    return LiftedPlant(A, B, G, Cz_s[:1].copy(), Cz_s, Cz[:, n:n + 2], Cz[:, n + 2:], Cp_s, Cp[:, n:n + 2], dt,
                       int(offs[4]), int(offs[1]))


def dlyap(A: np.ndarray, Q: np.ndarray, *, rtol: float = 1e-13) -> np.ndarray:
    """``X = A X A' + Q`` for a stable ``A`` by Smith's doubling (``X = sum_k A^k Q A'^k``,
    the sum's length doubled each step): every term positive semidefinite, so slow
    poles (a 3 Hz disturbance filter at ``T_s``: radius 0.99963) cost steps, not accuracy,
    where the bilinear method loses the solution."""
    X = np.array(Q, float)
    Ak = np.array(A, float)
    for _ in range(64):
        step = Ak @ X @ Ak.T
        X = X + step
        Ak = Ak @ Ak
        if np.linalg.norm(step) <= rtol * np.linalg.norm(X):
            return 0.5 * (X + X.T)
    raise ValueError("the Lyapunov sum did not converge (a closed-loop pole on or near the unit circle)")


def controller_from_pes(design: DualStageDesign) -> control.StateSpace:
    """``design``'s whole controller from the PES to ``[u_v; u_m]`` (the decoupled or
    parallel structure, RDOBs included), from :meth:`DualStageDesign.controller_side`
    with the PES entering as the output disturbance."""
    k = design.controller_side()  # inputs yv, ym, df, do, n; outputs uv_tot, um, pes, uv
    if not design.dual_stage:
        raise ValueError("the lifted sampled-data model is dual stage")
    A, B, C, D = (np.asarray(m, float) for m in (k.A, k.B, k.C, k.D))
    return control.ss(A, B[:, 3:4], C[[3, 1]], D[[3, 1]][:, 3:4], design.dt)


def closed_loop_covariance(lp: LiftedPlant, K: control.StateSpace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop of ``lp`` and a PES-rate controller ``K`` (input the PES, outputs
    ``[u_v; u_m]``): its stationary state covariance ``X``, and the maps ``(Cz_cl,
    Dz_cl)`` stacked for the head position then the PZT displacement at the sub-steps,
    shapes ``(2M, n_cl)``, ``(2M, n_w)``.

    Raises
    ------
    ValueError
        The closed loop is not stable.
    """
    Ak, Bk, Ck, Dk = (np.atleast_2d(np.asarray(m, float)) for m in (K.A, K.B, K.C, K.D))
    nk = Ak.shape[0] if K.nstates else 0
    if nk == 0:
        Ak, Bk, Ck = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((2, 0))
    Acl = np.block([[lp.A + lp.B @ Dk @ lp.C, lp.B @ Ck], [Bk @ lp.C, Ak]])
    Bcl = np.vstack([lp.G, np.zeros((nk, lp.G.shape[1]))])
    rad = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rad < 1:
        raise ValueError(f"the closed loop is not stable (spectral radius {rad:.6f})")
    X = dlyap(Acl, Bcl @ Bcl.T)
    Cz = np.vstack([np.hstack([lp.Cz + lp.Dzu @ Dk @ lp.C, lp.Dzu @ Ck]),
                    np.hstack([lp.Cp + lp.Dpu @ Dk @ lp.C, lp.Dpu @ Ck])])
    Dz = np.vstack([lp.Dzw, np.zeros_like(lp.Dzw)])
    return X, Cz, Dz


@dataclass(frozen=True)
class PredictedFigures:
    """Expected figures of one case [track] from the lifted model (stationary, no RRO).

    ``head_position_3sigma``: ``3 sqrt(mean_m E z_m^2)`` over the sub-steps;
    ``head_position_3sigma_pes``: at the PES instants; ``pzt_3sigma``: the PZT
    displacement over the sub-steps; ``spectral_radius`` of the closed loop.
    """

    head_position_3sigma: float
    head_position_3sigma_pes: float
    pzt_3sigma: float
    spectral_radius: float


def predicted_figures(design: DualStageDesign, case: PlantCase, model: SampledDataModel, dt: float, *,
                      lifted: LiftedPlant | None = None) -> PredictedFigures:
    """The expected NRRO figures of ``design`` on ``case`` (closed loop by Lyapunov)."""
    lp = lifted_plant(case, model, dt) if lifted is None else lifted
    K = controller_from_pes(design)
    X, Cz, Dz = closed_loop_covariance(lp, K)
    var = np.einsum("ij,jk,ik->i", Cz, X, Cz) + np.einsum("ij,ij->i", Dz, Dz)
    M = lp.steps_per_sample
    Ak = np.asarray(K.A, float)
    Acl_rad = float(np.max(np.abs(np.linalg.eigvals(np.block([
        [lp.A + lp.B @ np.atleast_2d(np.asarray(K.D, float)) @ lp.C, lp.B @ np.atleast_2d(np.asarray(K.C, float))],
        [np.atleast_2d(np.asarray(K.B, float)) @ lp.C, Ak]])))))
    return PredictedFigures(3 * float(np.sqrt(np.mean(var[:M]))), 3 * float(np.sqrt(var[0])),
                            3 * float(np.sqrt(np.mean(var[M:]))), Acl_rad)


def disturbance_psd(case: PlantCase, model: SampledDataModel, dt: float, f_hz: np.ndarray) -> np.ndarray:
    """The PSD of the open-loop head-position disturbance at the PES instants (the VCM's
    response to the VCM-input sources plus the head-position sources, ``C s`` of the
    lifted model with ``u = 0``), normalised as :mod:`validation.spectral` does:
    variance ``(1/pi) int_0^pi Phi dw`` [track^2]. Exact for the sub-step noise (aliasing
    included), shape ``(n_f,)``."""
    lp = lifted_plant(case, model, dt)
    # with u = 0 the noise drives the VCM's and the sources' states only (the PZT's and the
    # multirate filters' stay at rest): the PSD is that of this part of the model
    keep = np.r_[0:lp.vcm_states, lp.n_plants:lp.A.shape[0]]
    A, G, C = lp.A[np.ix_(keep, keep)], lp.G[keep], lp.C[0, keep]
    W = G @ G.T
    z = np.exp(2j * np.pi * np.asarray(f_hz, float) * dt)
    n = A.shape[0]
    out = np.empty(z.size)
    for a in range(0, z.size, 256):
        zz = z[a:a + 256]
        # v = C (zI - A)^-1 for every z of the chunk, then Phi = v W v^H
        v = np.linalg.solve(np.transpose(zz[:, None, None] * np.eye(n) - A, (0, 2, 1)),
                            np.broadcast_to(C[:, None], (zz.size, n, 1)))[:, :, 0]
        out[a:a + 256] = np.real(np.einsum("fi,ij,fj->f", v, W, np.conj(v)))
    return out


def _lq_gain(lp: LiftedPlant, Q: np.ndarray, N: np.ndarray, R: np.ndarray) -> np.ndarray:
    """State feedback ``u = -K s`` minimising ``s'Qs + 2 s'N u + u'Ru``."""
    P = sla.solve_discrete_are(lp.A, lp.B, Q, R, s=N)
    return np.linalg.solve(R + lp.B.T @ P @ lp.B, lp.B.T @ P @ lp.A + N.T)


def _kalman_gain(lp: LiftedPlant, eps: float) -> np.ndarray:
    """The filter gain ``F`` of ``s(k|k) = s(k|k-1) + F (y - C s(k|k-1))`` for measurement
    noise ``eps`` [track] on ``y = C s`` (the benchmark's PES has none: ``eps`` regularises)."""
    V = np.array([[eps * eps]])
    S = sla.solve_discrete_are(lp.A.T, lp.C.T, lp.G @ lp.G.T, V)
    return S @ lp.C.T @ np.linalg.inv(lp.C @ S @ lp.C.T + V)


def _lqg(lp: LiftedPlant, K: np.ndarray, F: np.ndarray) -> control.StateSpace:
    """The LQG controller (filter form) from the PES to ``u = -K s(k|k)``: predictor
    state ``xb = s(k|k-1)``, ``s(k|k) = (I - F C) xb + F y``, ``xb+ = A s(k|k) + B u``."""
    A, B, C = lp.A, lp.B, lp.C
    Ik = np.eye(A.shape[0]) - F @ C
    return control.ss((A - B @ K) @ Ik, (A - B @ K) @ F, -K @ Ik, -K @ F, lp.dt)


def sampled_data_h2_limits(case: PlantCase, model: SampledDataModel, dt: float, *,
                           eps_track: tuple[float, ...] = (1e-4, 1e-5),
                           rho: float = 1e-12) -> dict[str, H2Limit]:
    """The least NRRO figures of any LTI PES-rate controller (two outputs ``u_v``,
    ``u_m``, held over ``T_s``, through the drive's multirate filters) on ``case``.

    ``"head_position"``: the least mean square of the head position over the sub-steps
    (the benchmark's figure of merit, the inter-sample motion included: the LQ cost
    ``(1/M) sum_m E z_m^2`` of the lifted model); ``"pes_instants"``: the least variance
    at the PES instants only (what a PES-rate H2 design minimises; also the least NRPE).
    Each by LQG controllers with measurement noise ``eps`` driven towards zero (the PES
    has none) and a control weight ``rho`` relative to the direct term (100 or 1e4 times
    it where the Riccati equation fails; ``H2Limit.rho`` the one used), their figures
    evaluated exactly on the other cost too (:func:`closed_loop_covariance`): achievable
    figures, upper bounds of the infimum that settle as ``eps`` falls (``history``:
    ``(eps, variance)``).
    """
    lp = lifted_plant(case, model, dt)
    M = lp.steps_per_sample
    gains, used = {}, {}
    for name, rows in (("head_position", slice(0, M)), ("pes_instants", slice(0, 1))):
        Cz, Dzu = lp.Cz[rows], lp.Dzu[rows]
        m = Cz.shape[0]
        R0 = Dzu.T @ Dzu / m
        scale = max(float(np.trace(R0)), float(np.linalg.norm(lp.C @ lp.B) ** 2))
        # at the PES instants alone R0 = 0 (y(k) has no direct term from u(k)): a near
        # cheap-control Riccati equation whose QZ reordering fails or not with the BLAS's
        # rounding; a larger control weight is tried then (any weight gives an achievable
        # controller, whose figure is evaluated exactly below; ``rho`` records the one used)
        for r in (rho, 100 * rho, 1e4 * rho):
            try:
                gains[name] = (rows, _lq_gain(lp, Cz.T @ Cz / m, Cz.T @ Dzu / m, R0 + r * scale * np.eye(2)))
                used[name] = r
                break
            except (ValueError, np.linalg.LinAlgError):
                continue
        else:
            raise ValueError(f"no LQ gain for the {name.replace('_', ' ')} cost (the Riccati equation failed)")
    hist: dict[str, list[tuple[float, float]]] = {name: [] for name in gains}
    for eps in eps_track:
        try:
            F = _kalman_gain(lp, eps)
        except (ValueError, np.linalg.LinAlgError):
            continue
        for name, (rows, K) in gains.items():
            try:
                X, Czc, Dzc = closed_loop_covariance(lp, _lqg(lp, K, F))
            except (ValueError, np.linalg.LinAlgError):
                continue
            var = np.einsum("ij,jk,ik->i", Czc[rows], X, Czc[rows]) + np.einsum("ij,ij->i", Dzc[rows], Dzc[rows])
            hist[name].append((eps, float(np.mean(var))))
    out = {}
    for name, h in hist.items():
        if not h:
            raise ValueError("no LQG controller stabilised the lifted plant")
        best = min(h, key=lambda x: x[1])
        out[name] = H2Limit(best[1], used[name], tuple(h))
    return out


@dataclass(frozen=True)
class LiftedResponses:
    """One case's lifted model in the frequency domain, for the exact stationary figures
    of any PES-rate design without forming its closed loop (:meth:`figures`).

    With ``d_m`` the open-loop head-position disturbance at sub-step ``m`` of a period
    (``d_0``: at the PES instant) and ``u = T(z) (d_0 - r)`` the controllers' response to
    the PES (``r`` the RRO, in the PES only), the head position at sub-step ``m`` is
    ``y_m = d_m + g_m (d_0 - r)`` with ``g_m = P_v,m T_v + P_p,m T_p`` (``P_a,m`` the
    lifted plant from ``u_a`` held over the period to the head position at sub-step
    ``m``), so its mean square is
    ``(1/pi) int (Phi_mm + 2 Re(g_m Phi_0m) + |g_m|^2 Phi_00) dw + sum_k |g_m|^2 |R_k|^2``.

    Attributes
    ----------
    f_hz, weights : (n_f,) ndarray
        The grid [Hz] and its quadrature weights ``dw / pi`` (trapezoid).
    phi00 : (n_f,) ndarray
        ``Phi_00``, the PES-instant disturbance PSD [track^2] (:func:`disturbance_psd`).
    phi0m, phimm : (n_f, M) ndarray
        Cross spectra ``sum_w H_0 conj(H_m)`` and ``|H_m|^2`` of the sub-step disturbances.
    pz : (n_f, M, 2) ndarray
        ``P_v,m``, ``P_p,m`` on the grid [track per input unit]; ``pp`` (n_f, M): the PZT
        displacement's ``P_p,m``.
    f_harm, rro_power : (n_k,) ndarray
        The RRO's harmonics [Hz] and ``|R_k|^2`` (both signs of each harmonic) [track^2].
    pz_harm, pp_harm : ndarray
        ``pz``, ``pp`` at the harmonics.
    pes_plants : tuple of (n_f,) ndarray
        ``(P_v,0, P_p,0)``: the PES-rate plants (the lifted models of ``design.plants.discretize``).
    pes_plants_harm : tuple of (n_k,) ndarray
    dt : float
    """

    f_hz: np.ndarray
    weights: np.ndarray
    phi00: np.ndarray
    phi0m: np.ndarray
    phimm: np.ndarray
    pz: np.ndarray
    pp: np.ndarray
    f_harm: np.ndarray
    rro_power: np.ndarray
    pz_harm: np.ndarray
    pp_harm: np.ndarray
    dt: float

    def controller_responses(self, design: DualStageDesign) -> tuple[dict, dict]:
        """``design.responses`` on the grid and at the harmonics (the same for every case
        on the same grid: pass them to :meth:`figures`)."""
        return design.responses(self.f_hz), design.responses(self.f_harm) if self.f_harm.size else {}

    @staticmethod
    def _gains(r: dict, pz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``g_m`` and the PZT's ``T_p`` (from the PES to ``u_m``) from the controllers'
        responses ``r`` (``cv``, ``cm``, ``pm_hat``, RDOBs included) and the plants'."""
        cv, cm, ph = r["cv"], r["cm"], r["pm_hat"]
        pv0, pp0 = pz[:, 0, 0], pz[:, 0, 1]
        s = 1 / (1 + pv0 * cv * (1 + ph * cm) + pp0 * cm)
        tv, tp = -cv * (1 + ph * cm) * s, -cm * s
        return pz[:, :, 0] * tv[:, None] + pz[:, :, 1] * tp[:, None], tp

    def figures(self, design: DualStageDesign, responses: tuple[dict, dict] | None = None) -> PredictedFigures:
        """The expected figures of ``design`` on this case, the RRO included [track];
        ``spectral_radius`` NaN (not computed here: the formula does not know whether
        the loop is stable). ``responses``: :meth:`controller_responses`, if at hand."""
        r, rh = self.controller_responses(design) if responses is None else responses
        g, tp = self._gains(r, self.pz)
        dens = self.phimm + 2 * np.real(g * self.phi0m) + np.abs(g) ** 2 * self.phi00[:, None]
        ms = self.weights @ dens  # (M,)
        pzt = self.weights @ (np.abs(self.pp * tp[:, None]) ** 2 * self.phi00[:, None])
        if self.f_harm.size:
            gh, tph = self._gains(rh, self.pz_harm)
            ms = ms + self.rro_power @ (np.abs(gh) ** 2)
            pzt = pzt + self.rro_power @ (np.abs(self.pp_harm * tph[:, None]) ** 2)
        return PredictedFigures(3 * float(np.sqrt(np.mean(ms))), 3 * float(np.sqrt(ms[0])),
                                3 * float(np.sqrt(np.mean(pzt))), float("nan"))

    def pes_weights(self) -> np.ndarray:
        """NRRO quadrature weights ``Phi_00 dw / pi`` [track^2 per unit |S|^2] on the grid:
        the PES-instant variance of a design is ``sum w |S|^2`` (the convex redesign's)."""
        return self.weights * self.phi00


def _responses(lp: LiftedPlant, f_hz: np.ndarray,
               chunk: int = 128) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``V(z) = [Cz; Cp] (zI - A)^-1`` times ``[G, B]`` plus the direct terms on ``f_hz``:
    the disturbance responses ``(n_f, M, n_w)`` reduced to spectra and the plant responses."""
    A, n, M = lp.A, lp.A.shape[0], lp.steps_per_sample
    rows = np.vstack([lp.Cz, lp.Cp])
    z = np.exp(2j * np.pi * np.asarray(f_hz, float) * lp.dt)
    phi0m = np.empty((z.size, M), complex)
    phimm = np.empty((z.size, M))
    pz = np.empty((z.size, M, 2), complex)
    pp = np.empty((z.size, M), complex)
    eye = np.eye(n)
    # hd_m = V_m G + D_m over the noise inputs; its spectra from W = G G', Y = G D', D D'
    # (the n_w = M n_src noise columns never formed a frequency)
    W, Y, DD = lp.G @ lp.G.T, lp.G @ lp.Dzw.T, lp.Dzw @ lp.Dzw.T
    for a in range(0, z.size, chunk):
        zz = z[a:a + chunk]
        Mt = np.transpose(zz[:, None, None] * eye - A, (0, 2, 1))  # (zI - A)^T
        V = np.transpose(np.linalg.solve(Mt, np.broadcast_to(rows.T, (zz.size, n, 2 * M))), (0, 2, 1))
        Vz = V[:, :M]
        VW, VY = Vz @ W, Vz @ Y  # (f, M, n), (f, M, M)
        # Phi_ab = V_a W V_b^H + V_a Y_b + conj(V_b Y_a) + DD_ab
        phimm[a:a + chunk] = np.real(np.einsum("fmn,fmn->fm", VW, np.conj(Vz))
                                     + 2 * np.real(np.einsum("fmm->fm", VY))) + np.diag(DD)[None]
        phi0m[a:a + chunk] = (np.einsum("fn,fmn->fm", VW[:, 0], np.conj(Vz)) + VY[:, 0, :]
                              + np.conj(VY[:, :, 0]) + DD[0][None])
        pz[a:a + chunk] = Vz @ lp.B + lp.Dzu[None]
        pp[a:a + chunk] = (V[:, M:] @ lp.B + lp.Dpu[None])[:, :, 1]
    return (phi0m, phimm), (pz, pp)


def lifted_responses(case: PlantCase, model: SampledDataModel, dt: float, period: int,
                     f_hz: np.ndarray) -> LiftedResponses:
    """:class:`LiftedResponses` of ``case`` on the grid ``f_hz`` [Hz] (from above 0 to
    Nyquist; it must resolve the lightly damped disturbance modes and closed-loop
    peaks), the RRO at the harmonics of ``period`` sectors."""
    lp = lifted_plant(case, model, dt)
    f = np.asarray(f_hz, float)
    w = 2 * np.pi * f * dt
    weights = np.zeros(f.size)
    weights[1:] += 0.5 * np.diff(w)
    weights[:-1] += 0.5 * np.diff(w)
    weights /= np.pi
    (phi0m, phimm), (pz, pp) = _responses(lp, f)
    seq = np.asarray(model.pes_sequence_track, float)
    if seq.size:
        X = np.fft.fft(seq) / period
        k = np.arange(1, (period + 1) // 2)
        power = 2 * np.abs(X[k]) ** 2  # both signs of each harmonic
        if period % 2 == 0:
            k, power = np.append(k, period // 2), np.append(power, np.abs(X[period // 2]) ** 2)
        f_harm = k / (period * dt)
        _, (pzh, pph) = _responses(lp, f_harm)
    else:
        f_harm, power = np.zeros(0), np.zeros(0)
        pzh, pph = np.zeros((0, lp.steps_per_sample, 2), complex), np.zeros((0, lp.steps_per_sample), complex)
    return LiftedResponses(f, weights, np.real(phi0m[:, 0]), phi0m, phimm, pz, pp, f_harm, power, pzh, pph, dt)


@dataclass(frozen=True)
class SampledDataH2Limit(NrroH2Limit):
    """:func:`sampled_data_h2_limits` as result.json's H2 limit: ``variance`` the least
    NRPE variance at the PES instants [track^2] (``bounds.nrpe_3sigma_pct``), and the
    least mean square of the head position over the sub-steps, the benchmark's figure
    of merit (``head_position_variance``, ``bounds.head_position_3sigma_pct``)."""

    head_position_variance: float = float("nan")

    @property
    def head_position_3sigma_pct(self) -> float:
        return float(100 * 3 * np.sqrt(self.head_position_variance))

    @property
    def note(self) -> str:
        return ("the lifted sampled-data model (validation.sampled_data_lifted): LQG controllers from the PES to "
                "both actuators, measurement noise driven to zero (the benchmark's PES has none), the fixed "
                "multirate filters kept; the NRPE at the PES instants, and the head position over every sub-step "
                f"{self.head_position_3sigma_pct:.3f} %TP (the benchmark's figure's own limit); the RRO (in the PES "
                "only) left out")


def sampled_data_h2_limit(case: PlantCase, model: SampledDataModel, dt: float) -> SampledDataH2Limit:
    """:func:`sampled_data_h2_limits` of ``case`` as one record."""
    lim = sampled_data_h2_limits(case, model, dt)
    pes, head = lim["pes_instants"], lim["head_position"]
    return SampledDataH2Limit(pes.variance, pes.rho, pes.history, exact=True, left_out=(),
                              head_position_variance=head.variance)


def pes_nrro_weight(case: PlantCase, model: SampledDataModel, dt: float, f_hz: np.ndarray) -> np.ndarray:
    """NRRO quadrature weights ``(1/pi) dw Phi_00`` on ``f_hz`` [track^2 per unit |S|^2]:
    the head position's variance at the PES instants of a design is ``sum w |S|^2``
    (:func:`disturbance_psd`; the convex redesign's objective, as
    :func:`dualservo.validation.spectral.nrro_weight` for a PES-rate drive)."""
    f = np.asarray(f_hz, float)
    w = 2 * np.pi * f * dt
    dw = np.zeros(w.size)
    dw[1:] += 0.5 * np.diff(w)
    dw[:-1] += 0.5 * np.diff(w)
    return dw * disturbance_psd(case, model, dt, f) / np.pi
