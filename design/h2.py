"""The H2 limit: the least PES variance any LTI controller reaches on a plant under
given stochastic disturbances (``bounds.nrpe_3sigma_pct`` of result.json).

The generalised plant ``x+ = A x + B u + G w``, ``pes = C x + d_n w`` (``w`` white,
unit variance) is closed by the LQG controller for ``E[pes^2] + rho |u|^2``; its exact
closed-loop variance is evaluated with a discrete Lyapunov equation, and ``rho`` is
driven towards zero until the variance stops falling. The infimum is approached from
above, so the value reported is an achievable upper bound of the limit within the
stated tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from dualservo.design.lqg_ltr import _dare

__all__ = ["GeneralizedPlant", "H2Limit", "h2_limit", "lqg_closed_loop_variance"]


@dataclass(frozen=True)
class GeneralizedPlant:
    """``x+ = A x + B u + G w``, ``pes = C x + Dn w``; ``w`` unit-variance white."""

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    C: np.ndarray
    Dn: np.ndarray


@dataclass(frozen=True)
class H2Limit:
    """The least NRPE variance of any LTI controller (``variance`` [track^2]), the control
    weight ``rho`` at which the continuation stopped, and its ``(rho, variance)`` history."""

    variance: float  # [track^2]
    rho: float
    history: tuple[tuple[float, float], ...]  # (rho, variance)

    @property
    def three_sigma_pct(self) -> float:
        return float(100 * 3 * np.sqrt(self.variance))


def lqg_closed_loop_variance(p: GeneralizedPlant, rho: float) -> float:
    """Exact ``E[pes^2]`` of the plant closed by the LQG controller for weight ``rho``.

    Kalman filter (filter form) on ``y = pes`` with process noise ``G w`` and
    measurement noise ``Dn w`` (their cross-covariance ``G Dn'`` included), LQ gain
    for ``C'C`` and ``rho I``, control ``u = -K x(k|k)``.
    """
    A, B, G, C, Dn = p.A, p.B, p.G, p.C, p.Dn
    n, m = B.shape
    Qw = G @ G.T
    Rv = Dn @ Dn.T
    S = G @ Dn.T  # cross-covariance of process and measurement noise
    # Decorrelate: x+ = (A - S Rv^-1 C) x + B u + S Rv^-1 y + (G w - S Rv^-1 Dn w)
    Rinv = np.linalg.inv(Rv)
    Abar = A - S @ Rinv @ C
    Qbar = Qw - S @ Rinv @ S.T
    Qbar = 0.5 * (Qbar + Qbar.T)
    M = _dare(Abar.T, C.T, Qbar, Rv, "H2 limit: Kalman")
    F = M @ C.T @ np.linalg.inv(C @ M @ C.T + Rv)  # filter gain
    P = _dare(A, B, C.T @ C, rho * np.eye(m), "H2 limit: LQ")
    K = np.linalg.solve(rho * np.eye(m) + B.T @ P @ B, B.T @ P @ A)
    # Controller (filter form): xh(k|k) = xb + F (y - C xb); u = -K xh;
    # xb(k+1) = A xh + B u + S Rv^-1 (y - C xh)  (predictor with the noise correlation)
    L = S @ Rinv
    # State [x; xb]; y = C x + Dn w
    I = np.eye(n)
    # xh = (I - F C) xb + F y
    # u = -K ((I - F C) xb + F y)
    # xb+ = (A - B K - L C)((I - F C) xb + F y) + L y
    Ac = A - B @ K - L @ C
    top_x = A - B @ K @ F @ C
    top_b = -B @ K @ (I - F @ C)
    bot_x = (Ac @ F + L) @ C
    bot_b = Ac @ (I - F @ C)
    Acl = np.block([[top_x, top_b], [bot_x, bot_b]])
    Bcl = np.vstack([G - B @ K @ F @ Dn, (Ac @ F + L) @ Dn])
    Ccl = np.hstack([C, np.zeros_like(C)])
    rad = np.max(np.abs(np.linalg.eigvals(Acl)))
    if rad >= 1:
        return float("inf")
    X = sla.solve_discrete_lyapunov(Acl, Bcl @ Bcl.T)
    return float((Ccl @ X @ Ccl.T + Dn @ Dn.T).item())


def h2_limit(p: GeneralizedPlant, *, rhos: np.ndarray | None = None, rtol: float = 1e-4) -> H2Limit:
    """Drive ``rho`` down a log sequence until the closed-loop variance settles."""
    scale = float(np.linalg.norm(p.C @ p.B) ** 2) or 1.0
    rhos = np.logspace(0, -14, 29) * scale if rhos is None else rhos
    hist = []
    best = (np.inf, np.nan)
    for r in rhos:
        try:
            v = lqg_closed_loop_variance(p, float(r))
        except (ValueError, np.linalg.LinAlgError):
            continue
        hist.append((float(r), v))
        if v < best[0]:
            best = (v, float(r))
        if len(hist) >= 4 and all(abs(hist[-1][1] - h[1]) <= rtol * hist[-1][1] for h in hist[-4:-1]):
            break
    if not np.isfinite(best[0]):
        raise ValueError("no LQG controller stabilised the generalised plant")
    return H2Limit(best[0], best[1], tuple(hist))
