"""A drive's non-repeatable disturbances as a generalised plant, for the H2 limit
(``bounds.nrpe_3sigma_pct`` of result.json).

State ``[x_v; x_m; x_f1; ...; x_fn; x_s1; ...]``: the full-order VCM and PZT plants (ZOH,
input delays included), the ZOH-discretised flutter filters, each driven by its own
unit-variance white sequence held over the sample time (as ``validation.disturbances``
draws them), then the shaped parts given as transfer functions (force, sensor noise,
windage, in that order). The force disturbance enters the VCM input, the sensor noise
the PES, flutter and windage the head position:

    x+ = A x + B [u_v; u_m] + G w,    pes = C x + Dn w,
    w = [force, flutter_1..n, noise, force parts, noise parts, windage, windage parts],

each white and of unit variance (the white sources scaled by their sigmas).

``design.h2.h2_limit`` closes it with LQG controllers of vanishing control weight,
so the figure is the least NRPE3σ of any LTI controller on the nominal plant: a
bound every candidate is measured against, not a design. A shaped part given as a PSD
table has no state-space model: the limit leaves it out (still a lower bound, since
more noise cannot lower the least variance, but no longer the least) and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

from dualservo.design.h2 import GeneralizedPlant, H2Limit, h2_limit
from dualservo.validation.disturbances import DisturbanceModel, FilteredNoise, FlutterMode, Noise, Source

__all__ = ["NrroH2Limit", "benchmark_generalized_plant", "left_out_of_h2", "nrro_h2_limit"]


def _flutter_ss(modes: tuple[FlutterMode, ...], dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block-diagonal ``(A, B, C)`` of the flutter filters, one input per mode."""
    blocks = []
    for m in modes:
        w = 2 * np.pi * m.freq_hz
        A = np.array([[0.0, 1.0], [-w * w, -2 * m.damping * w]])
        B = np.array([[0.0], [m.peak_track * 2 * m.damping * w * w]])
        C = np.array([[1.0, 0.0]])
        Ad, Bd, Cd, Dd, _ = sig.cont2discrete((A, B, C, np.zeros((1, 1))), dt, method="zoh")
        blocks.append((Ad, Bd, Cd))
    if not blocks:
        return np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((1, 0))
    A = sla.block_diag(*[b[0] for b in blocks])
    B = sla.block_diag(*[b[1] for b in blocks])
    C = np.hstack([b[2] for b in blocks])
    return A, B, C


@dataclass(frozen=True)
class NrroH2Limit(H2Limit):
    """The H2 limit of a drive's disturbances: ``exact`` False when ``left_out`` names
    shaped parts (PSD tables) the generalised plant could not hold; the figure is then
    the least NRPE of the other sources alone, a lower bound that is not the least."""

    exact: bool = True
    left_out: tuple[str, ...] = ()

    @property
    def note(self) -> str:
        if self.exact:
            return "exact: every non-repeatable source on is in the generalised plant"
        return (f"not exact: {', '.join(self.left_out)} left out (a PSD table has no state-space model); "
                "a lower bound, not the least NRPE")


# The noise sources, in the order their shaped parts are appended to the generalised plant.
_NOISES: tuple[Source, ...] = ("force", "sensor_noise", "windage")


def left_out_of_h2(model: DisturbanceModel) -> tuple[str, ...]:
    """The shaped parts, as ``source.shaped[k]``, that the generalised plant leaves out."""
    return tuple(f"{name}.shaped[{k}]" for name in _NOISES if model.on(name)
                 for k, part in enumerate(getattr(model, name).shaped) if not isinstance(part, FilteredNoise))


def _filtered(noise: Noise, dt: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    return [part.state_space(dt) for part in noise.shaped if isinstance(part, FilteredNoise)]


def benchmark_generalized_plant(
    pv: control.StateSpace, pm: control.StateSpace | None, model: DisturbanceModel
) -> GeneralizedPlant:
    """The generalised plant of the module docstring (``pm`` None: single stage).

    Raises
    ------
    ValueError
        A plant with direct feedthrough, or a noise-free measurement (no white sensor
        noise and no shaped part reaching the PES directly): no finite limit.
    """
    dt = pv.dt
    plants = [pv] + ([pm] if pm is not None else [])
    for p in plants:
        if np.any(np.asarray(p.D) != 0):
            raise ValueError("the H2 limit needs strictly proper plants (a one-sample delay or more)")
    Ap = sla.block_diag(*[np.asarray(p.A) for p in plants])
    Bp = sla.block_diag(*[np.asarray(p.B) for p in plants])
    Cp = np.hstack([np.asarray(p.C) for p in plants])
    Af, Bf, Cf = _flutter_ss(model.flutter if model.on("flutter") else (), dt)
    nf = Af.shape[0]
    n = Ap.shape[0] + nf
    A = sla.block_diag(Ap, Af) if nf else Ap
    B = np.vstack([Bp, np.zeros((nf, Bp.shape[1]))])
    n_fl = Bf.shape[1]
    G = np.zeros((n, 1 + n_fl + 1))
    nv = np.asarray(pv.A).shape[0]
    bv = np.asarray(pv.B)[:, 0]
    if model.on("force"):
        G[:nv, 0] = bv * model.force_sigma
    if nf:
        G[Ap.shape[0]:, 1:1 + n_fl] = Bf
    C = np.hstack([Cp, Cf]) if nf else Cp
    Dn = np.zeros((1, G.shape[1]))
    Dn[0, -1] = model.sensor_noise.sigma if model.on("sensor_noise") else 0.0
    A, B, G, C, Dn = _with_shaped_parts(A, B, G, C, Dn, model, dt, nv, bv)
    if not float((Dn @ Dn.T).item()) > 0:
        raise ValueError("the H2 limit needs sensor noise > 0 (a noise-free measurement has no finite limit)")
    return GeneralizedPlant(A, B, G, C, Dn)


def _with_shaped_parts(
    A: np.ndarray, B: np.ndarray, G: np.ndarray, C: np.ndarray, Dn: np.ndarray, model: DisturbanceModel, dt: float,
    nv: int, bv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The generalised plant ``(A, B, G, C, Dn)`` with the transfer-function parts (and
    the white windage) appended: their states after the others, their unit-variance
    inputs after ``w``; ``nv`` states of the VCM first, ``bv`` its input column."""
    # (A_k, B_k, C_k, D_k, source): "force" enters the VCM input, the others the PES
    blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Source]] = []
    for name in _NOISES:
        noise = getattr(model, name)
        if not model.on(name):
            continue
        if name == "windage" and noise.sigma > 0:
            blocks.append((np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[noise.sigma]]), name))
        blocks += [(*ss, name) for ss in _filtered(noise, dt)]
    for Ak, Bk, Ck, Dk, name in blocks:
        n, nk, m = A.shape[0], Ak.shape[0], G.shape[1]
        A = np.block([[A, np.zeros((n, nk))], [np.zeros((nk, n)), Ak]])
        B = np.vstack([B, np.zeros((nk, B.shape[1]))])
        G = np.block([[G, np.zeros((n, 1))], [np.zeros((nk, m)), Bk]])
        C = np.hstack([C, np.zeros((1, nk))])
        Dn = np.hstack([Dn, np.zeros((1, 1))])
        if name == "force":
            # u_force = C_k x_k + D_k w_k added to the VCM input: x_v+ += b_v (C_k x_k + D_k w_k)
            A[:nv, n:] = np.outer(bv, Ck)
            G[:nv, m] = bv * Dk[0, 0]
        else:
            C[0, n:] = Ck
            Dn[0, m] = Dk[0, 0]
    return A, B, G, C, Dn


def nrro_h2_limit(pv: control.StateSpace, pm: control.StateSpace | None, model: DisturbanceModel) -> NrroH2Limit:
    """The least NRPE variance of any LTI controller on the nominal plant(s) [track^2],
    with the shaped parts it had to leave out (PSD tables) named.

    Parameters
    ----------
    pv, pm : control.StateSpace
        Discrete nominal VCM [track/A] and PZT [track/V] plants at the PES sample time
        (``pm`` None: single stage), strictly proper.
    model : DisturbanceModel
        The disturbances; the RRO is not part of the NRPE.

    Returns
    -------
    NrroH2Limit
        The limit, ``exact`` False when PSD-table parts are left out.
    """
    lim = h2_limit(benchmark_generalized_plant(pv, pm, model))
    left = left_out_of_h2(model)
    return NrroH2Limit(lim.variance, lim.rho, lim.history, exact=not left, left_out=left)
