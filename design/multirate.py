"""Multirate control input as a PES-rate LTI model (lifting).

A drive whose control input runs ``R`` times faster than its PES (``T_u = T_s / R``,
the IEEJ 2022 benchmark's ``Mr_f = 2``) is, seen from the single-rate controller,
still LTI at ``T_s``: the controller's output ``u(k)`` is held over the PES period by
the interpolator, filtered at ``T_u`` by an optional multirate filter ``F_m`` (whose
output each ``T_u`` step holds into the continuous plant), and the head position is
sampled at the PES instants. :func:`lift` folds the interpolation, the filter and the
plant into one discrete model at ``T_s``, so the single-rate simulator and the
frequency-domain code run a multirate drive unchanged.

The benchmark's loop timing (``docs/ieej2022.md``, "Loop timing"): at ``k T_s`` the
controller output ``u(k)`` is formed and the filter runs on it at ``k T_s`` and at
``k T_s + j T_u`` (``j = 1 .. R-1``) on the same held value (interpolator ``I_p`` a
hold); each filter output is held over ``T_u`` (the multirate hold ``H_m``).

Motion between PES samples: the lifted model can also give the plant output at
``M`` evenly spaced instants of every PES period (``outputs_per_period``), exactly for
the held input. The benchmark's figures are taken at ``T_s/20`` (its "continuous" time
step); a simulation at ``T_s`` that reads only the first output sees the PES instants
alone.

Lifting: Chen & Francis, *Optimal Sampled-Data Control Systems* (1995), ch. 8; the
hold's ZOH integrals by Van Loan's block exponential.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import control
import numpy as np

from dualservo.design.lti import zoh_integrals

__all__ = ["MultirateInput", "lift", "composite_at_input_rate"]


@dataclass(frozen=True)
class MultirateInput:
    """How a single-rate controller's output reaches a plant driven at ``T_s / ratio``.

    Attributes
    ----------
    ratio : int
        ``R = T_s / T_u`` [-], at least 1 (1 with no filter is the plain ZOH at ``T_s``).
    input_filter : control.StateSpace or None
        The multirate filter ``F_m``, SISO, discrete at ``T_u`` (checked against the
        ``T_s`` given to :func:`lift`, to 1e-9 relative); None: the interpolated input
        goes to the hold unfiltered.
    interpolation : {"hold"}
        How ``u(k)`` is spread over the ``R`` input steps of a PES period: held (the
        benchmark's interpolator ``I_p``).
    """

    ratio: int
    input_filter: control.StateSpace | None = None
    interpolation: Literal["hold"] = "hold"

    def __post_init__(self) -> None:
        if not (isinstance(self.ratio, (int, np.integer)) and self.ratio >= 1):
            raise ValueError(f"the input rate ratio T_s/T_u must be an integer >= 1, got {self.ratio!r}")
        if self.interpolation != "hold":
            raise ValueError(f"interpolation must be 'hold', got {self.interpolation!r}")
        f = self.input_filter
        if f is not None and (f.ninputs != 1 or f.noutputs != 1 or not f.dt):
            raise ValueError("the multirate filter must be a SISO discrete-time system")


def composite_at_input_rate(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, dt: float, multirate: MultirateInput
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The filter ``F_m`` in series with the plant ZOH-sampled at ``T_u = dt / R``.

    Parameters
    ----------
    A, B, C : ndarray, shapes (n, n), (n, 1), (1, n)
        Continuous, strictly proper plant.
    dt : float
        PES sample time ``T_s`` [s].
    multirate : MultirateInput

    Returns
    -------
    (Ab, Bb, Cb, Cu) : ndarrays
        ``z(j+1) = Ab z(j) + Bb v(j)``, ``y(j) = Cb z(j)`` at ``T_u``, state
        ``z = [x_plant; x_filter]``, input ``v`` the interpolated controller output;
        ``Cu`` (shape (1, n + n_f + 1)) gives the filter output ``u_c = Cu [z; v]``.
    """
    R = multirate.ratio
    tu = dt / R
    Phi, Gam = zoh_integrals(A, B, tu)
    n = A.shape[0]
    f = multirate.input_filter
    if f is None:
        Af, Bf, Cf, Df = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
    else:
        if not np.isclose(float(f.dt), tu, rtol=1e-9, atol=0.0):
            raise ValueError(f"the multirate filter's sample time {f.dt} s is not T_s/R = {tu} s")
        Af, Bf, Cf, Df = (np.atleast_2d(np.asarray(m, float)) for m in (f.A, f.B, f.C, f.D))
        Af, Bf, Cf = Af.reshape(f.nstates, f.nstates), Bf.reshape(f.nstates, 1), Cf.reshape(1, f.nstates)
    nf = Af.shape[0]
    Ab = np.block([[Phi, Gam @ Cf], [np.zeros((nf, n)), Af]])
    Bb = np.vstack([Gam @ Df, Bf])
    Cb = np.hstack([C, np.zeros((1, nf))])
    Cu = np.hstack([np.zeros((1, n)), Cf, Df])
    return Ab, Bb, Cb, Cu


def lift(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    dt: float,
    multirate: MultirateInput,
    *,
    outputs_per_period: int = 1,
) -> control.StateSpace:
    """The plant with its multirate input, as one discrete LTI model at ``T_s = dt``.

    With ``z = [x_plant; x_filter]`` at the PES instants and ``u(k)`` the controller's
    output, held over the period: ``z(k+1) = Ab^R z(k) + (sum_{i<R} Ab^i) Bb u(k)``
    (:func:`composite_at_input_rate`), and output ``m`` (``m = 0 .. M-1``) is the plant
    output at ``k T_s + m T_s / M = k T_s + r T_u + tau`` (``0 <= tau < T_u``):
    ``y = C (e^{A tau} x_r + int_0^tau e^{A s} ds B u_c,r)`` with ``x_r`` the plant state
    after ``r`` input steps and ``u_c,r`` the filter output held over step ``r``.

    Parameters
    ----------
    A, B, C : ndarray, shapes (n, n), (n, 1), (1, n)
        Continuous plant, strictly proper (no feedthrough, no input delay: the
        benchmark's plants are pure modal sums).
    dt : float
        PES sample time ``T_s`` [s].
    multirate : MultirateInput
    outputs_per_period : int
        ``M`` [-]: 1 gives the PES-rate SISO model (``D = 0``) the
        simulator and the loop analysis use; ``M > 1`` the plant output at ``M``
        instants of each period, the first the PES instant.

    Returns
    -------
    control.StateSpace
        Sample time ``dt``, state ``[x_plant; x_filter]``, one input, ``M`` outputs.

    Raises
    ------
    ValueError
        ``dt`` not positive, ``M`` not a positive integer, a filter at
        another rate, or a lifted model that is not finite.
    """
    if not dt > 0:
        raise ValueError(f"sample time must be > 0 s, got {dt}")
    R = multirate.ratio
    M = outputs_per_period
    if not (isinstance(M, (int, np.integer)) and M >= 1):
        raise ValueError(f"outputs_per_period must be a positive integer, got {M!r}")
    A, B, C = (np.atleast_2d(np.asarray(m, float)) for m in (A, B, C))
    n = A.shape[0]
    Ab, Bb, Cb, Cu = composite_at_input_rate(A, B, C, dt, multirate)
    nz = Ab.shape[0]
    # Period map: the state after r input steps, z_r = P_r z + G_r u (P_0 = I, G_0 = 0).
    P = [np.eye(nz)]
    G = [np.zeros((nz, 1))]
    for _ in range(R):
        P.append(Ab @ P[-1])
        G.append(Ab @ G[-1] + Bb)
    x_of_z = np.hstack([np.eye(n), np.zeros((n, nz - n))])
    # ZOH integrals over tau = j T_s/(M R), j = 0 .. M-1, from the one of the smallest
    # step: (Phi, Gam)_{j+1} = (Phi_1 Phi_j, Phi_1 Gam_j + Gam_1), exact in exact arithmetic.
    step = zoh_integrals(A, B, dt / (M * R))
    subs = [(np.eye(n), np.zeros((n, 1)))]
    for _ in range(1, M):
        subs.append((step[0] @ subs[-1][0], step[0] @ subs[-1][1] + step[1]))
    rows_C, rows_D = [], []
    for m in range(M):
        # instant m T_s/M = r T_u + tau, in integers: m R = r M + j, tau = j T_s/(M R)
        r, j = divmod(m * R, M)
        if j == 0:  # an input-step boundary: the plant output reads the state alone
            rows_C.append(Cb @ P[r])
            rows_D.append(Cb @ G[r])
            continue
        Phi_j, Gam_j = subs[j]
        # u_c,r = Cu [z_r; u] with z_r = P_r z + G_r u
        cu_z = Cu[:, :nz] @ P[r]
        cu_u = Cu[:, :nz] @ G[r] + Cu[:, nz:]
        rows_C.append(C @ (Phi_j @ x_of_z @ P[r] + Gam_j @ cu_z))
        rows_D.append(C @ (Phi_j @ x_of_z @ G[r] + Gam_j @ cu_u))
    Cl = np.vstack(rows_C)
    Dl = np.vstack(rows_D)
    Al, Bl = P[R], G[R]
    if not all(np.all(np.isfinite(x)) for x in (Al, Bl, Cl, Dl)):
        raise ValueError(f"the lifted model at T_s = {dt:g} s, R = {R} is not finite")
    return control.ss(Al, Bl, Cl, Dl, dt)
