"""Feedback controllers as decision variables: a model-based MIMO discrete LQG of both
actuators on the full-order plant and the benchmark's disturbance model.

The seed report designs each loop by SISO LQG/LTR on a low-order nominal model and
shapes the rest by hand (notches, lag, gains); its section 6 names "a direct MIMO
discrete LQG/LTR" as future work. Here the controller is the steady-state LQG of the
generalised plant of :mod:`design.h2` (the full-order VCM and PZT ZOH models, input
delays included, and the disturbance states: the flutter filters; force and sensor
noise white) for the cost ``E[pes^2 + rho_v u_v^2 + rho_m u_m^2]``. With vanishing
weights and the true noise it is the H2-optimal controller, whose variance is the H2
limit of result.json; its weights, and how far the Kalman filter distrusts the model,
are the decision variables of :mod:`design.feedback_tuning`:

* ``rho_vcm``, ``rho_pzt``: the control weights [track^2/A^2, track^2/V^2];
* ``noise_inflation``: the sensor-noise standard deviation the Kalman filter assumes,
  as a multiple of the true one (a slower, more robust filter);
* ``vcm_input_noise_A``, ``pzt_input_noise_V``: fictitious white noise at each
  actuator's input [A, V] added to the Kalman filter's process noise (the LTR recipe
  of Doyle and Stein, IEEE TAC 26 (1981) 4, which recovers the loop at the plant input
  as it grows, here used as a robustness knob against the plant set's mode shifts).

The MIMO controller ``u = K(z) e`` (``e = -pes``, ``u = [u_v, u_m]``) is realised in
the decoupled structure of Fig. 3 so that the loops read as Table 2 reads them:
``C_m = K_m`` and ``C_v = K_v / (1 + P_m_hat K_m)``, for then
``C_v (e + P_m_hat u_m) = K_v e`` exactly and the loop broken at the PES, eq. (7), is
``K_v P_v + K_m P_m`` whatever ``P_m_hat`` is; ``P_m_hat`` only decides how the one
controller is split into the two loops that are measured (and must leave
``1 + P_m_hat K_m`` minimum phase, else the split hides an unstable mode: the closed
loop's eigenvalues, which include it, then say so).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import control
import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

from dualservo.design.errors import DesignError
from dualservo.design.h2 import GeneralizedPlant
from dualservo.design.lqg_ltr import _dare
from dualservo.design.margin_set import siso_response

__all__ = [
    "ControlWeight",
    "LqgWeights",
    "MimoLqg",
    "mimo_lqg",
    "DecoupledController",
    "decoupled_controllers",
    "ClosedLoopVariance",
    "closed_loop_variance",
    "balanced_truncation",
    "closed_loop_truncation",
    "Reduction",
]


@dataclass(frozen=True)
class ControlWeight:
    """A frequency-weighted control cost ``rho |W(z) u_a|^2`` of the regulator.

    ``shape``: ``"high_pass"`` ``(1 + a)/2 (1 - z^-1)/(1 - a z^-1)`` (unit gain at
    Nyquist), ``"low_pass"`` ``(1 - a)/(1 - a z^-1)`` (unit gain at DC), ``a = exp(-2 pi
    f T)``; ``"band_pass"`` the bilinear (prewarped) image of
    ``2 zeta w s / (s^2 + 2 zeta w s + w^2)``, unit gain at ``freq_hz``. A high-pass
    weight keeps the VCM out of the band of its resonances, a low-pass one the PZT out
    of the low band (its stroke), a band-pass one an actuator off one resonance (a
    notch the regulator places itself).

    Attributes
    ----------
    actuator : {"vcm", "pzt"}
    shape : {"high_pass", "low_pass", "band_pass"}
    freq_hz : float
        Corner or centre frequency [Hz], below Nyquist.
    rho : float
        Weight [track^2/A^2 or track^2/V^2], >= 0 (0: off).
    damping : float
        ``zeta`` of a band-pass weight [-].
    """

    actuator: Literal["vcm", "pzt"]
    shape: Literal["high_pass", "low_pass", "band_pass"]
    freq_hz: float
    rho: float
    damping: float = 0.05

    def __post_init__(self) -> None:
        if self.actuator not in ("vcm", "pzt") or self.shape not in ("high_pass", "low_pass", "band_pass"):
            raise DesignError(f"a control weight acts on 'vcm' or 'pzt' with a high_pass, low_pass or band_pass "
                              f"shape, got {self.actuator!r}, {self.shape!r}")
        if not (np.isfinite(self.freq_hz) and self.freq_hz > 0 and np.isfinite(self.rho) and self.rho >= 0
                and self.damping > 0):
            raise DesignError(f"a control weight needs freq_hz > 0, rho >= 0 and damping > 0, got {self}")

    def filter(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C, D)`` of ``W(z)`` (SISO, discrete at ``dt``)."""
        if self.freq_hz >= 0.5 / dt:
            raise DesignError(f"a control weight at {self.freq_hz} Hz is not below Nyquist {0.5 / dt:.1f} Hz")
        if self.shape != "band_pass":
            a = float(np.exp(-2 * np.pi * self.freq_hz * dt))
            if self.shape == "high_pass":  # x+ = a x + u, W u = (1 + a)/2 (u + (a - 1) x)
                return (np.array([[a]]), np.array([[1.0]]), np.array([[(1 + a) / 2 * (a - 1)]]),
                        np.array([[(1 + a) / 2]]))
            return np.array([[a]]), np.array([[1 - a]]), np.array([[a]]), np.array([[1 - a]])
        w = 2 * np.pi * self.freq_hz
        num, den = [2 * self.damping * w, 0.0], [1.0, 2 * self.damping * w, w * w]
        bz, az = sig.bilinear(num, den, fs=w / (2 * np.tan(w * dt / 2)))  # prewarped at freq_hz
        A, B, C, D = sig.tf2ss(bz, az)
        return A, B, C, D


@dataclass(frozen=True)
class LqgWeights:
    """The decision variables of the MIMO LQG (see the module docstring).

    The regulator's cost is ``E[pes^2 + rho_v u_v^2 + rho_m u_m^2 + sum_i rho_i |W_i(z) u|^2]``
    with the frequency-weighted terms ``shaping`` (each adds its filter's states to the
    controller).

    Attributes
    ----------
    rho_vcm, rho_pzt : float
        Control weights on ``u_v^2`` [track^2/A^2] and ``u_m^2`` [track^2/V^2], > 0.
    noise_inflation : float
        Sensor-noise standard deviation the Kalman filter assumes over the true one [-], > 0.
    vcm_input_noise_A, pzt_input_noise_V : float
        Standard deviations of fictitious white noise at the actuator inputs [A], [V], >= 0.
    shaping : tuple of ControlWeight
        Frequency-weighted control costs.
    """

    rho_vcm: float
    rho_pzt: float
    noise_inflation: float = 1.0
    vcm_input_noise_A: float = 0.0
    pzt_input_noise_V: float = 0.0
    shaping: tuple[ControlWeight, ...] = ()

    def __post_init__(self) -> None:
        for name in ("rho_vcm", "rho_pzt", "noise_inflation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise DesignError(f"LQG weight {name} must be finite and > 0, got {v}")
        for name in ("vcm_input_noise_A", "pzt_input_noise_V"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise DesignError(f"LQG weight {name} must be finite and >= 0, got {v}")

    def as_dict(self) -> dict:
        return {"rho_vcm": self.rho_vcm, "rho_pzt": self.rho_pzt, "noise_inflation": self.noise_inflation,
                "vcm_input_noise_A": self.vcm_input_noise_A, "pzt_input_noise_V": self.pzt_input_noise_V,
                "shaping": [{"actuator": w.actuator, "shape": w.shape, "freq_hz": w.freq_hz, "rho": w.rho,
                             "damping": w.damping} for w in self.shaping]}


@dataclass(frozen=True)
class MimoLqg:
    """A MIMO LQG design: what was asked (``weights``, the design ``plant``) and what came.

    Attributes
    ----------
    weights : LqgWeights
    plant : GeneralizedPlant
        The design model (nominal full-order plants and disturbance states).
    controller : control.StateSpace
        ``K(z)`` from ``e = -pes`` [track] to ``[u_v, u_m]`` [A, V] (filter form:
        ``u(k)`` uses ``pes(k)``), order ``n_x``.
    F : (n_x, 1) ndarray
        Kalman filter gain, ``x(k|k) = x(k|k-1) + F (pes - C x(k|k-1))``.
    K : (2, n_x) ndarray
        Regulator gain, ``u = -K x(k|k)``.
    M, P : (n_x, n_x) ndarray
        The filter's and the regulator's DARE solutions.
    """

    weights: LqgWeights
    plant: GeneralizedPlant
    controller: control.StateSpace
    F: np.ndarray
    K: np.ndarray
    M: np.ndarray
    P: np.ndarray

    @property
    def order(self) -> int:
        return int(self.controller.nstates)


def mimo_lqg(plant: GeneralizedPlant, weights: LqgWeights, dt: float) -> MimoLqg:
    """The steady-state LQG of ``plant`` for ``weights`` (module docstring).

    Parameters
    ----------
    plant : GeneralizedPlant
        ``x+ = A x + B u + G w``, ``pes = C x + Dn w`` (:func:`validation.bounds.benchmark_generalized_plant`
        forms the benchmark's), ``u = [u_v, u_m]``.
    weights : LqgWeights
    dt : float
        Sample time [s].

    Returns
    -------
    MimoLqg

    Raises
    ------
    SolverError
        A DARE without an accurate stabilising solution.
    """
    A, B, G, C, Dn = plant.A, plant.B, plant.G, plant.C, plant.Dn
    n, m = B.shape
    if m != 2:
        raise DesignError(f"the MIMO LQG needs two actuator inputs (VCM, PZT), the plant has {m}")
    # Kalman filter of the plant (filter form, the noises' cross-covariance decorrelated)
    c = weights.noise_inflation
    q = np.array([weights.vcm_input_noise_A, weights.pzt_input_noise_V])
    W = G @ G.T + B @ np.diag(q * q) @ B.T
    V = (c * c) * (Dn @ Dn.T)
    S = c * (G @ Dn.T)  # zero for the benchmark's (the sensor noise drives no state)
    Vinv = np.linalg.inv(V)
    Wbar = W - S @ Vinv @ S.T
    M = _dare((A - S @ Vinv @ C).T, C.T, 0.5 * (Wbar + Wbar.T), V, "MIMO LQG: Kalman filter")
    F = M @ C.T @ np.linalg.inv(C @ M @ C.T + V)
    L = S @ Vinv
    # regulator of the plant and the weight filters: cost |Cz xa + Dz u|^2
    Aw, Bw, Cz_w, Dz_w = _weight_filters(weights, dt)
    nw = Aw.shape[0]
    Aa = np.block([[A, np.zeros((n, nw))], [np.zeros((nw, n)), Aw]])
    Ba = np.vstack([B, Bw])
    Cz = np.block([[C, np.zeros((1, nw))], [np.zeros((Cz_w.shape[0], n)), Cz_w]])
    Dz = np.vstack([np.zeros((1, m)), Dz_w])
    Q, R, N = Cz.T @ Cz, Dz.T @ Dz, Cz.T @ Dz
    RiN = np.linalg.solve(R, N.T)
    P = _dare(Aa - Ba @ RiN, Ba, 0.5 * (Q - N @ RiN + (Q - N @ RiN).T), R, "MIMO LQG: regulator")
    K = np.linalg.solve(R + Ba.T @ P @ Ba, Ba.T @ P @ (Aa - Ba @ RiN)) + RiN
    Kx, Kw = K[:, :n], K[:, n:]
    # controller state (xb, x_w), input y = pes:
    #   x(k|k) = (I - F C) xb + F y,  u = -Kx x(k|k) - Kw x_w,
    #   xb+ = (A - L C) x(k|k) + B u + L y,  x_w+ = Aw x_w + Bw u
    I_FC = np.eye(n) - F @ C
    Cu = np.hstack([-Kx @ I_FC, -Kw])
    Du = -Kx @ F
    Ak = np.block([[(A - L @ C) @ I_FC, np.zeros((n, nw))], [np.zeros((nw, n)), Aw]]) + Ba @ Cu
    By = np.vstack([(A - L @ C) @ F + L, np.zeros((nw, 1))]) + Ba @ Du
    ctrl = control.ss(Ak, -By, Cu, -Du, dt)  # from e = -y
    return MimoLqg(weights, plant, ctrl, F, K, M, P)


def _weight_filters(w: LqgWeights, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The regulator's cost outputs beyond ``pes``, ``z = Cz x_w + Dz u``, and the weight
    filters' states, ``x_w+ = Aw x_w + Bw u`` (see :class:`LqgWeights`)."""
    rows_d = [np.sqrt(w.rho_vcm) * np.array([1.0, 0.0]), np.sqrt(w.rho_pzt) * np.array([0.0, 1.0])]
    blocks = [(cw, cw.filter(dt)) for cw in w.shaping if cw.rho > 0]
    nw = sum(f[0].shape[0] for _, f in blocks)
    Aw, Bw = np.zeros((nw, nw)), np.zeros((nw, 2))
    Cz = np.zeros((2 + len(blocks), nw))
    Dz = np.zeros((2 + len(blocks), 2))
    Dz[:2] = rows_d
    j = 0
    for i, (cw, (A, B, C, D)) in enumerate(blocks):
        k = A.shape[0]
        col = 0 if cw.actuator == "vcm" else 1
        r = np.sqrt(cw.rho)
        Aw[j:j + k, j:j + k] = A
        Bw[j:j + k, col] = B[:, 0]
        Cz[2 + i, j:j + k] = r * C[0]
        Dz[2 + i, col] = r * D.item()
        j += k
    return Aw, Bw, Cz, Dz


@dataclass(frozen=True)
class ClosedLoopVariance:
    """Exact stationary variances of a generalised plant closed by a controller.

    Attributes
    ----------
    pes : float
        ``E[pes^2]`` [track^2] (inf for an unstable loop).
    outputs : tuple of float
        ``E[(r x)^2]`` of each extra output row ``r`` asked for (e.g. the PZT displacement) [track^2].
    spectral_radius : float
        Of the closed loop's state matrix.
    """

    pes: float
    outputs: tuple[float, ...]
    spectral_radius: float

    @property
    def pes_3sigma_pct(self) -> float:
        return float(300 * np.sqrt(self.pes))


def closed_loop_variance(plant: GeneralizedPlant, controller: control.StateSpace,
                         output_rows: tuple[np.ndarray, ...] = ()) -> ClosedLoopVariance:
    """The exact variances of ``plant`` closed by ``controller`` (from ``e = -pes`` to
    ``u``): one discrete Lyapunov equation of the closed loop
    ``x+ = (A - B D_k C) x + B C_k x_k + (G - B D_k D_n) w``,
    ``x_k+ = -B_k C x + A_k x_k - B_k D_n w``.

    Parameters
    ----------
    plant : GeneralizedPlant
    controller : control.StateSpace
        From ``e`` [track] to the plant's inputs.
    output_rows : tuple of (n_x,) ndarray
        Further outputs ``r x`` of the plant's state whose variance is wanted (the PZT
        displacement, for the stroke).
    """
    A, B, G, C, Dn = plant.A, plant.B, plant.G, plant.C, plant.Dn
    Ak, Bk, Ck, Dk = (np.asarray(m, float) for m in (controller.A, controller.B, controller.C, controller.D))
    nk = Ak.shape[0]
    Ak, Bk, Ck = Ak.reshape(nk, nk), Bk.reshape(nk, -1), Ck.reshape(-1, nk)
    Acl = np.block([[A - B @ Dk @ C, B @ Ck], [-Bk @ C, Ak]])
    Bcl = np.vstack([G - B @ Dk @ Dn, -Bk @ Dn])
    rad = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if rad >= 1:
        return ClosedLoopVariance(float("inf"), tuple(float("inf") for _ in output_rows), rad)
    X = sla.solve_discrete_lyapunov(Acl, Bcl @ Bcl.T)
    pad = np.zeros(nk)
    Cp = np.concatenate([C[0], pad])
    pes = float(Cp @ X @ Cp + (Dn @ Dn.T).item())
    outs = tuple(float(np.concatenate([r, pad]) @ X @ np.concatenate([r, pad])) for r in output_rows)
    return ClosedLoopVariance(pes, outs, rad)


@dataclass(frozen=True)
class DecoupledController:
    """One loop's controller of the decoupled structure (Fig. 3) split from a MIMO
    controller ``K = [K_v; K_m]`` (from ``e`` to ``[u_v, u_m]``): ``loop = "pzt"`` is
    ``C_m = K_m`` (input ``e``), ``loop = "vcm"`` is ``C_v = K_v (1 + P_m_hat K_m)^-1``
    (input ``e_v = e + P_m_hat u_m``). Used as :class:`design.dualstage.DualStageDesign`'s
    ``vcm`` and ``pzt``; :meth:`ss` is the realisation the closed loop and the simulator
    use, :meth:`response_evaluator` the response in closed form (from ``K``'s)."""

    mimo: control.StateSpace
    pm_hat: control.StateSpace
    loop: Literal["vcm", "pzt"]
    name: str = ""
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def export_note(self) -> str:
        """How the block is implemented (filters.json)."""
        if self.loop == "pzt":
            return "C_m = K_m, the PZT row of the MIMO LQG K (from e)"
        return ("C_v = K_v (1 + P_m_hat K_m)^-1, from e_v: the VCM row of the MIMO LQG K with P_m_hat fed back "
                "around K_m; its first states are K's, shared with C_m (a firmware runs K once, u = K e)")

    def ss(self) -> control.StateSpace:
        if "ss" not in self._cache:
            cv, cm = decoupled_controllers(self.mimo, self.pm_hat)
            self._cache["ss"] = cv if self.loop == "vcm" else cm
        return self._cache["ss"]

    def response_evaluator(self) -> Callable[[np.ndarray], np.ndarray]:
        """``f_hz -> C(e^{j 2 pi f T})``: ``K_m``, or ``K_v / (1 + P_m_hat K_m)``, from
        the evaluators of ``K``'s two rows and of ``P_m_hat``
        (:func:`design.margin_set.siso_response`)."""
        if "response" not in self._cache:
            kv, km = (siso_response(self.mimo[i, 0]) for i in (0, 1))
            if self.loop == "pzt":
                self._cache["response"] = km
            else:
                ph = siso_response(self.pm_hat)

                def cv(f_hz: np.ndarray) -> np.ndarray:
                    return kv(f_hz) / (1 + ph(f_hz) * km(f_hz))

                self._cache["response"] = cv
        return self._cache["response"]


def decoupled_controllers(mimo: control.StateSpace, pm_hat: control.StateSpace
                          ) -> tuple[control.StateSpace, control.StateSpace]:
    """``(C_v, C_m)`` of the decoupled structure from ``K = [K_v; K_m]`` (see
    :class:`DecoupledController`).

    ``C_v`` in the states ``(x_K, x_P)``: ``e = e_v - P_m_hat u_m`` fed back around
    ``K_m`` (``P_m_hat`` strictly proper, so no algebraic loop),
    ``u_v = K_v e``.

    Raises
    ------
    DesignError
        ``P_m_hat`` with a direct feedthrough, or ``K`` not one input and two outputs.
    """
    Ak, Bk, Ck, Dk = (np.asarray(m, float) for m in (mimo.A, mimo.B, mimo.C, mimo.D))
    if Dk.shape != (2, 1):
        raise DesignError(f"a MIMO controller here has one input (e) and two outputs (u_v, u_m), got {Dk.shape}")
    Ap, Bp, Cp, Dp = (np.asarray(m, float) for m in (pm_hat.A, pm_hat.B, pm_hat.C, pm_hat.D))
    if np.any(Dp != 0):
        raise DesignError("P_m_hat must be strictly proper (eq. (5) has a one-sample delay)")
    n, npp = Ak.shape[0], Ap.shape[0]
    Ap, Bp, Cp = Ap.reshape(npp, npp), Bp.reshape(npp, 1), Cp.reshape(1, npp)
    A = np.block([[Ak, -Bk @ Cp], [Bp @ Ck[1:2], Ap - Bp @ Dk[1:2] @ Cp]])
    B = np.vstack([Bk, Bp @ Dk[1:2]])
    C = np.hstack([Ck[0:1], -Dk[0:1] @ Cp])
    cv = control.ss(A, B, C, Dk[0:1], mimo.dt)
    cm = control.ss(Ak, Bk, Ck[1:2], Dk[1:2], mimo.dt)
    del n
    return cv, cm


@dataclass(frozen=True)
class Reduction:
    """A balanced truncation: the order kept, the Hankel singular values, and the bound
    ``2 sum_{i > order} sigma_i`` on the H-infinity norm of the error."""

    order: int
    hankel: np.ndarray
    error_bound: float
    system: control.StateSpace


def balanced_truncation(sys: control.StateSpace, order: int) -> Reduction:
    """Square-root balanced truncation of a stable discrete system (Laub, Heath, Paige
    and Ward, IEEE TAC 32 (1987) 115; the error bound of Enns and Glover).

    Raises
    ------
    DesignError
        An unstable ``sys`` (a controller with poles on or outside the unit circle must
        be split first), or an order out of range.
    """
    A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = A.shape[0]
    if not 0 < order <= n:
        raise DesignError(f"a reduced order must be 1..{n}, got {order}")
    rad = float(np.max(np.abs(np.linalg.eigvals(A))))
    if rad >= 1:
        raise DesignError(f"balanced truncation needs a stable system; its spectral radius is {rad:.6f}")
    Wc = sla.solve_discrete_lyapunov(A, B @ B.T)
    Wo = sla.solve_discrete_lyapunov(A.T, C.T @ C)
    Lc = _psd_factor(Wc)
    Lo = _psd_factor(Wo)
    U, s, Vt = np.linalg.svd(Lo.T @ Lc)
    S1 = np.diag(s[:order] ** -0.5)
    T = Lc @ Vt[:order].T @ S1  # (n, r)
    Ti = S1 @ U[:, :order].T @ Lo.T  # (r, n)
    red = control.ss(Ti @ A @ T, Ti @ B, C @ T, D, sys.dt)
    return Reduction(order, s, float(2 * np.sum(s[order:])), red)


def closed_loop_truncation(controller: control.StateSpace, vcm_plant: control.StateSpace,
                           pzt_plant: control.StateSpace, order: int) -> Reduction:
    """Frequency-weighted balanced truncation of ``controller`` (from ``e = -pes`` to
    ``[u_v, u_m]``) for the closed loop it sits in (Enns, 23rd IEEE CDC (1984) 127;
    the weighting of Anderson and Liu, IEEE TAC 34 (1989) 802).

    A change ``Delta`` of the controller (an error added to ``u``) reaches the PES
    through ``G = (1 + P K)^-1 P``, ``P = [P_v, P_m]`` the nominal plants: the closed
    loop stays stable while ``|G Delta| < 1`` at every frequency. The controller's
    states are balanced between its own controllability Gramian and the observability
    Gramian of ``G K`` (the controller's block), so that the states truncated are those
    least seen *through the closed loop*; an open-loop balancing
    (:func:`balanced_truncation`) keeps states the loop does not need and drops the ones
    near its crossovers. No stability guarantee: the caller checks every case's closed
    loop, and ``error_bound`` is Enns' (a guide, not a bound).
    """
    Ak, Bk, Ck, Dk = (np.asarray(m, float) for m in (controller.A, controller.B, controller.C, controller.D))
    n = Ak.shape[0]
    if not 0 < order <= n:
        raise DesignError(f"a reduced order must be 1..{n}, got {order}")
    if float(np.max(np.abs(np.linalg.eigvals(Ak)))) >= 1:
        raise DesignError("the closed-loop weighted truncation needs a stable controller")
    Ap = sla.block_diag(np.asarray(vcm_plant.A, float), np.asarray(pzt_plant.A, float))
    Bp = sla.block_diag(np.asarray(vcm_plant.B, float), np.asarray(pzt_plant.B, float))
    Cp = np.hstack([np.asarray(vcm_plant.C, float), np.asarray(pzt_plant.C, float)])
    npl = Ap.shape[0]
    # closed loop of P and K with an input w added to u, output pes: y = G w
    Acl = np.block([[Ap - Bp @ Dk @ Cp, Bp @ Ck], [-Bk @ Cp, Ak]])
    Bw = np.vstack([Bp, np.zeros((n, 2))])
    Ccl = np.hstack([Cp, np.zeros((1, n))])
    # the cascade e -> K -> u -> G -> pes, states (x_K, x_cl)
    Ac = np.block([[Ak, np.zeros((n, npl + n))], [Bw @ Ck, Acl]])
    Cc = np.hstack([np.zeros((1, n)), Ccl])
    Wo = sla.solve_discrete_lyapunov(Ac.T, Cc.T @ Cc)[:n, :n]
    Wc = sla.solve_discrete_lyapunov(Ak, Bk @ Bk.T)
    Lc, Lo = _psd_factor(Wc), _psd_factor(Wo)
    U, s, Vt = np.linalg.svd(Lo.T @ Lc)
    if s[order - 1] <= s[0] * 1e-15:
        raise DesignError(f"the controller has fewer than {order} states the closed loop sees")
    S1 = np.diag(s[:order] ** -0.5)
    T = Lc @ Vt[:order].T @ S1
    Ti = S1 @ U[:, :order].T @ Lo.T
    red = control.ss(Ti @ Ak @ T, Ti @ Bk, Ck @ T, Dk, controller.dt)
    return Reduction(order, s, float(2 * np.sum(s[order:])), red)


def _psd_factor(X: np.ndarray) -> np.ndarray:
    """``L`` with ``X = L L'`` for a symmetric positive semidefinite ``X`` (eigenvalues
    clipped at 0: a Cholesky factor fails on the numerically singular Gramians of
    nearly unobservable flutter states)."""
    w, V = np.linalg.eigh(0.5 * (X + X.T))
    return V * np.sqrt(np.clip(w, 0.0, None))[None, :]


def with_harmonics(plant: GeneralizedPlant, harmonics_hz: np.ndarray, power: np.ndarray, dt: float, *,
                   bandwidth_hz: float = 2.0) -> GeneralizedPlant:
    """``plant`` with the repeatable runout at ``harmonics_hz`` modelled for the Kalman
    filter: each harmonic a narrow-band process (a damped rotation by ``2 pi f T``, pole
    radius ``exp(-2 pi bandwidth_hz T)``) of variance ``power`` [track^2] added to the
    PES, so that the LQG places the internal model of each (a notch of ``S`` there)
    where the RDOBs do not reach.

    Parameters
    ----------
    plant : GeneralizedPlant
    harmonics_hz, power : (n_k,) ndarray
        Frequencies [Hz] and RRO powers [track^2] of the harmonics modelled.
    dt : float
        Sample time [s].
    bandwidth_hz : float
        Half-power bandwidth of each process [Hz].
    """
    f = np.atleast_1d(np.asarray(harmonics_hz, float))
    p = np.atleast_1d(np.asarray(power, float))
    if f.shape != p.shape or np.any(p < 0) or np.any(f <= 0) or np.any(f >= 0.5 / dt):
        raise DesignError("harmonics need one power >= 0 each, at frequencies inside (0, Nyquist)")
    r = float(np.exp(-2 * np.pi * bandwidth_hz * dt))
    n, nk = plant.A.shape[0], f.size
    Ah = np.zeros((2 * nk, 2 * nk))
    Gh = np.zeros((2 * nk, 2 * nk))
    Ch = np.zeros((1, 2 * nk))
    for i, (fi, pi) in enumerate(zip(f, p)):
        th = 2 * np.pi * fi * dt
        Ah[2 * i:2 * i + 2, 2 * i:2 * i + 2] = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        # stationary variance of each coordinate: q / (1 - r^2) = power
        Gh[2 * i:2 * i + 2, 2 * i:2 * i + 2] = np.sqrt(pi * (1 - r * r)) * np.eye(2)
        Ch[0, 2 * i] = 1.0
    nw = plant.G.shape[1]
    A = sla.block_diag(plant.A, Ah)
    B = np.vstack([plant.B, np.zeros((2 * nk, plant.B.shape[1]))])
    G = np.block([[plant.G, np.zeros((n, 2 * nk))], [np.zeros((2 * nk, nw)), Gh]])
    C = np.hstack([plant.C, Ch])
    Dn = np.hstack([plant.Dn, np.zeros((1, 2 * nk))])
    return GeneralizedPlant(A, B, G, C, Dn)
