"""The decoupled-sensitivity structure of Fig. 3, eq. (7)-(8) (Mori et al., 1991).

The PZT controller ``C_m`` acts on the PES; the VCM controller ``C_v`` acts on the PES
plus the estimated PZT output ``P_m_hat u_m``. Then the open loop is (7)
``C_v P_v + C_v P_v P_m_hat C_m + C_m P_m`` and the sensitivity (8)
``1 / ((1 + C_v P_v)(1 + C_m P_m) + C_v P_v C_m (P_m_hat - P_m))``, which is the product
of the two loops' sensitivities when ``P_m_hat = P_m``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DecoupledSensitivity", "decoupled_sensitivity", "dual_stage_open_loop", "sensitivity"]


@dataclass(frozen=True)
class DecoupledSensitivity:
    """Frequency responses of the structure of Fig. 3 on a grid ``f_hz``.

    Attributes
    ----------
    exact : ndarray
        Eq. (8) with ``P_m_hat``, the sensitivity the DISO loop really has.
    product : ndarray
        ``S_v S_m``, the approximation of (8).
    vcm, pzt : ndarray
        ``1/(1 + C_v P_v)`` and ``1/(1 + C_m P_m)``.
    mismatch : ndarray
        ``C_v P_v C_m (P_m_hat - P_m)``, the term the approximation drops.
    """

    f_hz: np.ndarray
    exact: np.ndarray
    product: np.ndarray
    vcm: np.ndarray
    pzt: np.ndarray
    mismatch: np.ndarray

    @property
    def gap_db(self) -> np.ndarray:
        """``20 log10 |S_exact / S_product|``, how far (8)'s approximation is off [dB]."""
        return 20 * np.log10(np.abs(self.exact / self.product))


def dual_stage_open_loop(
    cv: np.ndarray, pv: np.ndarray, cm: np.ndarray, pm: np.ndarray, pm_hat: np.ndarray
) -> np.ndarray:
    """Eq. (7): ``C_v P_v + C_v P_v P_m_hat C_m + C_m P_m``."""
    return cv * pv + cv * pv * pm_hat * cm + cm * pm


def sensitivity(
    cv: np.ndarray,
    pv: np.ndarray,
    cm: np.ndarray | None = None,
    pm: np.ndarray | None = None,
    pm_hat: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. (8), ``1 / ((1 + C_v P_v)(1 + C_m P_m) + C_v P_v C_m (P_m_hat - P_m))``, from
    the frequency responses (all of one shape); single stage (``cm`` None):
    ``1 / (1 + C_v P_v)``."""
    lv = cv * pv
    if cm is None:
        return 1 / (1 + lv)
    if pm is None or pm_hat is None:
        raise ValueError("eq. (8) of a dual-stage loop needs pm and pm_hat with cm")
    return 1 / ((1 + lv) * (1 + cm * pm) + lv * cm * (pm_hat - pm))


def decoupled_sensitivity(
    f_hz: np.ndarray,
    cv: np.ndarray,
    pv: np.ndarray,
    cm: np.ndarray,
    pm: np.ndarray,
    pm_hat: np.ndarray,
) -> DecoupledSensitivity:
    """Eq. (8) and its product approximation from the loops' frequency responses."""
    lv, lm = cv * pv, cm * pm
    mismatch = lv * cm * (pm_hat - pm)
    exact = sensitivity(cv, pv, cm, pm, pm_hat)
    sv, sm = 1.0 / (1 + lv), 1.0 / (1 + lm)
    return DecoupledSensitivity(np.asarray(f_hz, float), exact, sv * sm, sv, sm, mismatch)
