"""Discrete LQG/LTR for SISO loops, seed report section 3, eq. (9)-(26).

The recipe: absorb the desired controller dynamics into a design plant model (DPM,
eq. (11)-(12)); design a steady-state Kalman *filter* for the DPM with input noise
``L w`` and measurement noise variance ``mu`` (eq. (13)-(15)); the target loop is the
Kalman filter loop (16); recover it with a cheap-control LQ regulator (17)-(19),
giving the controller (21) (filter form, ``x(k|k)``) or (25) (predictor form).

Sign and notation conventions, where the report is loose:

* eq. (19) prints ``K = -(R + B'PB)^-1 B'PA`` next to ``u = -K x`` (22); the two minus
  signs cannot both hold for a stabilising regulator. We use
  ``K = (R + B'PB)^-1 B'PA`` and ``u = -K x``.
* eq. (20)-(21) write ``(A_e - L K)`` where the derivation (22)-(23) gives
  ``(A_e - B_e K)``; with the report's choice ``L = B_e`` they coincide. We implement
  ``A_e - B_e K``.
* python-control's ``dlqe`` returns the *predictor* gain ``A M C' (C M C' + mu)^-1``;
  the report uses the *filter* gain ``F = M C' (C M C' + mu)^-1`` (15). We solve the
  DARE ourselves and return ``F``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import control
import numpy as np
import scipy.linalg as sla

from dualservo.design.errors import LtrConditionError, SolverError
from dualservo.design.lti import freqresp, series

__all__ = [
    "LtrDesign",
    "design_plant_model",
    "kalman_filter_gain",
    "cheap_control_gain",
    "target_feedback_loop",
    "lqg_controller",
    "transmission_zeros",
    "check_ltr_conditions",
    "lqg_ltr",
]


def design_plant_model(plant: control.StateSpace, desired: control.StateSpace) -> control.StateSpace:
    """DPM eq. (12): the desired controller dynamics (``u -> u_v``) in front of ``plant``.

    State ordering ``x_e = [x_v; x_c]`` as in (12).
    """
    if plant.dt != desired.dt:
        raise ValueError(f"sample times differ: plant {plant.dt}, desired {desired.dt}")
    Av, Bv, Cv, Dv = (np.asarray(m, float) for m in (plant.A, plant.B, plant.C, plant.D))
    Ac, Bc, Cc, Dc = (np.asarray(m, float) for m in (desired.A, desired.B, desired.C, desired.D))
    if np.any(Dv != 0):
        raise ValueError("the plant of a DPM must be strictly proper (eq. (10) has no D)")
    nv, nc = Av.shape[0], Ac.shape[0]
    Ae = np.block([[Av, Bv @ Cc], [np.zeros((nc, nv)), Ac]])
    Be = np.vstack([Bv @ Dc, Bc])
    Ce = np.hstack([Cv, np.zeros((Cv.shape[0], nc))])
    return control.ss(Ae, Be, Ce, np.zeros((1, 1)), plant.dt)


def _dare_residual(A, B, Q, R, X) -> np.ndarray:
    return A.T @ X @ A - X + Q - A.T @ X @ B @ np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)


def _dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, what: str) -> np.ndarray:
    """Stabilising solution of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q``.

    scipy's Schur-method solution is refined by Newton-Hewer iterations (a discrete
    Lyapunov solve per step, quadratic convergence): with the report's mu = 1e8 and
    R = 1e-13 the Schur solution alone is off in the 7th digit (SLICOT's, used by
    python-control, in the 6th), enough to move a lightly damped loop.
    """
    try:
        X = sla.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverError(f"{what}: the DARE has no stabilising solution ({exc})", "failed") from exc
    scale = max(float(np.linalg.norm(Q)), 1e-300)
    best, best_res = X, np.linalg.norm(_dare_residual(A, B, Q, R, X))
    for _ in range(8):
        K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
        Ak = A - B @ K
        if np.max(np.abs(np.linalg.eigvals(Ak))) >= 1:
            break
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sla.LinAlgWarning)  # judged by the residual below
            Xn = sla.solve_discrete_lyapunov(Ak.T, Q + K.T @ R @ K)
        Xn = 0.5 * (Xn + Xn.T)
        res = np.linalg.norm(_dare_residual(A, B, Q, R, Xn))
        if not np.isfinite(res) or res >= best_res:
            break
        X, best, best_res = Xn, Xn, res
    if not np.all(np.isfinite(best)) or best_res > 1e-8 * max(float(np.linalg.norm(best)), scale):
        raise SolverError(
            f"{what}: DARE residual {best_res:.2e} relative to {np.linalg.norm(best):.2e} is too large",
            "inaccurate",
        )
    return best


def kalman_filter_gain(
    A: np.ndarray, C: np.ndarray, L: np.ndarray, mu: float
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman filter, eq. (14)-(15).

    Parameters
    ----------
    A : (n, n) ndarray
    C : (1, n) ndarray
    L : (n, 1) ndarray
        Input-noise matrix (``E[w w'] = 1``).
    mu : float
        Measurement-noise variance ``E[v v']`` [track^2].

    Returns
    -------
    M : (n, n) ndarray
        A priori error covariance, solution of (14).
    F : (n, 1) ndarray
        Filter gain (15), ``x(k|k) = x(k|k-1) + F (y - C x(k|k-1))``.
    """
    if not mu > 0:
        raise ValueError(f"measurement-noise variance mu must be > 0, got {mu}")
    A, C, L = (np.atleast_2d(np.asarray(m, float)) for m in (A, C, L))
    M = _dare(A.T, C.T, L @ L.T, np.array([[mu]]), "Kalman filter (14)")
    F = M @ C.T / (C @ M @ C.T + mu)
    return M, F


def cheap_control_gain(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, R: float
) -> tuple[np.ndarray, np.ndarray]:
    """LQ regulator for ``J = 1/2 sum x'C'C x + R u^2``, eq. (17)-(19).

    Returns ``(P, K)`` with ``u = -K x`` (see the module note on the sign of (19)).
    """
    if not R > 0:
        raise ValueError(f"control weight R must be > 0, got {R}")
    A, B, C = (np.atleast_2d(np.asarray(m, float)) for m in (A, B, C))
    P = _dare(A, B, C.T @ C, np.array([[R]]), "cheap control (18)")
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K


def target_feedback_loop(dpm: control.StateSpace, F: np.ndarray) -> control.StateSpace:
    """Target loop eq. (16): ``G_TFL = C_e (zI - A_e)^-1 A_e F``."""
    A = np.asarray(dpm.A, float)
    return control.ss(A, A @ F, dpm.C, [[0.0]], dpm.dt)


def lqg_controller(
    dpm: control.StateSpace,
    F: np.ndarray,
    K: np.ndarray,
    *,
    form: Literal["filter", "predictor", "eq25"] = "filter",
) -> control.StateSpace:
    """The LQG controller from ``y`` to ``-u`` (so that ``u = G_LQG e`` with ``e = -y``).

    ``form="filter"`` is eq. (21), ``G = z K (zI - (I - F C)(A - B K))^-1 F``,
    realised as ``(Phi, F, K Phi, K F)`` with ``Phi = (I - F C)(A - B K)``.

    ``form="predictor"`` is the control of (26), ``u = -K x(k|k-1)`` with the
    predictor ``x(k+1|k) = A x(k|k-1) + B u + A F (y - C x(k|k-1))``:
    ``G = K (zI - A + B K + A F C)^-1 A F``. Eq. (25) as printed is not this: by the
    push-through identity ``Y (zI - X Y)^-1 X = (zI - Y X)^-1 Y X`` it equals (21)
    exactly (``form="eq25"`` builds it as printed, for the record).
    """
    A, B, C = (np.asarray(m, float) for m in (dpm.A, dpm.B, dpm.C))
    n = A.shape[0]
    I_FC = np.eye(n) - F @ C
    A_BK = A - B @ K
    if form == "filter":
        Phi = I_FC @ A_BK
        return control.ss(Phi, F, K @ Phi, K @ F, dpm.dt)
    if form == "eq25":
        return control.ss(A_BK @ I_FC, A_BK @ F, K @ I_FC, K @ F, dpm.dt)
    AF = A @ F
    return control.ss(A_BK - AF @ C, AF, K, np.zeros((1, 1)), dpm.dt)


def transmission_zeros(sys: control.StateSpace) -> np.ndarray:
    """Finite transmission zeros of a SISO system from its Rosenbrock pencil."""
    A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = A.shape[0]
    M = np.block([[A, B], [C, D]])
    N = np.zeros_like(M)
    N[:n, :n] = np.eye(n)
    w = sla.eigvals(M, N)
    w = w[np.isfinite(w)]
    return w[np.abs(w) < 1e12]


@dataclass(frozen=True)
class LtrConditions:
    """Theorem 1's conditions as computed: ``C B`` and the finite zeros of the DPM."""

    cb: float
    zeros: tuple[complex, ...]
    max_zero_modulus: float

    @property
    def satisfied(self) -> bool:
        return self.cb != 0.0 and self.max_zero_modulus <= 1.0 + 1e-9


def check_ltr_conditions(dpm: control.StateSpace, *, raise_on_failure: bool = True) -> LtrConditions:
    """Theorem 1: ``det(C B) != 0`` and no finite zero in ``|z| > 1``."""
    cb = float((np.asarray(dpm.C) @ np.asarray(dpm.B)).item())
    z = transmission_zeros(dpm)
    zmax = float(np.max(np.abs(z))) if z.size else 0.0
    cond = LtrConditions(cb, tuple(complex(v) for v in z), zmax)
    if raise_on_failure and not cond.satisfied:
        if cb == 0.0:
            raise LtrConditionError(
                "LTR Theorem 1 needs det(C_e B_e) != 0 but C_e B_e = 0: the design plant model "
                "has relative degree > 1; add a direct feedthrough to the desired controller"
            )
        raise LtrConditionError(
            f"LTR Theorem 1 needs no zeros outside the unit circle; the design plant model has a "
            f"zero of modulus {zmax:.4g}: recovery would cancel it and lose internal stability"
        )
    return cond


@dataclass(frozen=True)
class LtrDesign:
    """Result of :func:`lqg_ltr`: what was asked (``mu``, ``R``, ``form``) and what was got.

    Attributes
    ----------
    dpm : control.StateSpace
        Design plant model (12).
    controller : control.StateSpace
        ``G_LQG`` from ``e`` to the DPM input ``u`` (eq. (21) or (25)).
    target_loop : control.StateSpace
        ``G_TFL`` (16).
    F, K, M, P : ndarray
        Filter gain (15), regulator gain (19), and the two DARE solutions.
    conditions : LtrConditions
        Theorem 1's conditions, as evaluated.
    recovery_error : float
        ``max_f |G_p G_LQG - G_TFL| / |G_TFL|`` over the check grid (Theorem 1, eq. (9)).
    """

    dpm: control.StateSpace
    controller: control.StateSpace
    target_loop: control.StateSpace
    F: np.ndarray
    K: np.ndarray
    M: np.ndarray
    P: np.ndarray
    mu: float
    R: float
    form: str
    conditions: LtrConditions
    recovery_error: float

    def loop(self) -> control.StateSpace:
        """``G_p G_LQG`` on the DPM itself."""
        return series(self.controller, self.dpm)


def lqg_ltr(
    dpm: control.StateSpace,
    *,
    mu: float,
    R: float,
    L: np.ndarray | None = None,
    form: Literal["filter", "predictor"] = "filter",
    check_grid_hz: np.ndarray | None = None,
) -> LtrDesign:
    """Discrete LQG/LTR on a SISO design plant model (section 3.2, steps 2-3).

    Parameters
    ----------
    dpm : control.StateSpace
        Design plant model, eq. (12) (see :func:`design_plant_model`).
    mu : float
        Measurement-noise variance, eq. (13).
    R : float
        Control weight of the cheap-control problem, eq. (17); recovery as ``R -> 0``.
    L : (n, 1) ndarray, optional
        Input-noise matrix; default ``B_e`` as in the report.
    form : {"filter", "predictor"}
        Controller (21) or (25).
    check_grid_hz : ndarray, optional
        Frequencies [Hz] on which the recovery error is measured (default: 400
        log-spaced points from 1 Hz to 0.99 Nyquist).

    Raises
    ------
    LtrConditionError
        When Theorem 1's conditions fail.
    SolverError
        When a DARE has no accurate stabilising solution.
    """
    conditions = check_ltr_conditions(dpm)
    A, B, C = (np.asarray(m, float) for m in (dpm.A, dpm.B, dpm.C))
    L = B if L is None else np.atleast_2d(np.asarray(L, float)).reshape(-1, 1)
    M, F = kalman_filter_gain(A, C, L, mu)
    P, K = cheap_control_gain(A, B, C, R)
    ctrl = lqg_controller(dpm, F, K, form=form)
    tfl = target_feedback_loop(dpm, F)
    if check_grid_hz is None:
        check_grid_hz = np.logspace(0, np.log10(0.99 / (2 * dpm.dt)), 400)
    g_loop = freqresp(dpm, check_grid_hz) * freqresp(ctrl, check_grid_hz)
    g_tfl = freqresp(tfl, check_grid_hz)
    err = float(np.max(np.abs(g_loop - g_tfl) / np.abs(g_tfl)))
    return LtrDesign(dpm, ctrl, tfl, F, K, M, P, float(mu), float(R), form, conditions, err)
