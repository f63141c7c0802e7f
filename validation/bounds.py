"""The benchmark's non-repeatable disturbances as a generalised plant, for the H2 limit
(``bounds.nrpe_3sigma_pct`` of result.json).

State ``[x_v; x_m; x_f1; ...; x_f9]``: the full-order VCM and PZT plants (ZOH, input
delays included) and the nine ZOH-discretised flutter filters, each driven by its own
unit-variance white sequence held over the sample time (as ``validation.disturbances``
draws them). The force disturbance enters the VCM input, the sensor noise the PES:

    x+ = A x + B [u_v; u_m] + G w,    pes = C x + Dn w,
    w = [force, flutter_1..9, noise] / their sigmas.

``design.h2.h2_limit`` closes it with LQG controllers of vanishing control weight,
so the figure is the least NRPE3σ of any LTI controller on the nominal plant: a
bound every candidate is measured against, not a design.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.linalg as sla
import scipy.signal as sig

from dualservo.design.h2 import GeneralizedPlant, H2Limit, h2_limit
from dualservo.validation.disturbances import DisturbanceModel

__all__ = ["benchmark_generalized_plant", "nrro_h2_limit"]


def _flutter_ss(modes, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def benchmark_generalized_plant(
    pv: control.StateSpace, pm: control.StateSpace | None, model: DisturbanceModel
) -> GeneralizedPlant:
    """The generalised plant of the module docstring (``pm`` None: single stage)."""
    dt = pv.dt
    on = set(model.sources)
    plants = [pv] + ([pm] if pm is not None else [])
    for p in plants:
        if np.any(np.asarray(p.D) != 0):
            raise ValueError("the H2 limit needs strictly proper plants (a one-sample delay or more)")
    Ap = sla.block_diag(*[np.asarray(p.A) for p in plants])
    Bp = sla.block_diag(*[np.asarray(p.B) for p in plants])
    Cp = np.hstack([np.asarray(p.C) for p in plants])
    Af, Bf, Cf = _flutter_ss(model.flutter if "flutter" in on else (), dt)
    nf = Af.shape[0]
    n = Ap.shape[0] + nf
    A = sla.block_diag(Ap, Af) if nf else Ap
    B = np.vstack([Bp, np.zeros((nf, Bp.shape[1]))])
    n_fl = Bf.shape[1]
    G = np.zeros((n, 1 + n_fl + 1))
    nv = np.asarray(pv.A).shape[0]
    if "force" in on:
        G[:nv, 0] = np.asarray(pv.B)[:, 0] * model.force_sigma
    if nf:
        G[Ap.shape[0]:, 1:1 + n_fl] = Bf
    C = np.hstack([Cp, Cf]) if nf else Cp
    Dn = np.zeros((1, G.shape[1]))
    sigma_n = model.sensor_noise_sigma_track if "sensor_noise" in on else 0.0
    if sigma_n <= 0:
        raise ValueError("the H2 limit needs sensor noise > 0 (a noise-free measurement has no finite limit)")
    Dn[0, -1] = sigma_n
    return GeneralizedPlant(A, B, G, C, Dn)


def nrro_h2_limit(pv: control.StateSpace, pm: control.StateSpace | None, model: DisturbanceModel) -> H2Limit:
    """The least NRPE variance of any LTI controller on the nominal plant(s)."""
    return h2_limit(benchmark_generalized_plant(pv, pm, model))
