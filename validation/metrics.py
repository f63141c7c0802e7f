"""PES metrics by the benchmark's protocol (``hdd_benchmark.md``, "Evaluation"), in %TP.

Per sector ``s`` over the ``R`` whole revolutions kept: ``RPE(s)`` is the mean over
revolutions and ``NRPE = PES - RPE``. ``RPEpp = max RPE - min RPE``,
``TPEpp = max PES - min PES``, ``NRPE3sigma = 3 sqrt(mean_s var_s(NRPE))`` (per-sector
variance with ``R - 1`` in the denominator, as MATLAB's ``std``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from dualservo.validation.engine import SimulationResult

__all__ = ["PesMetrics", "SubstepMetrics", "case_metrics", "metrics_from_series", "worst_case", "METRIC_KEYS",
           "SUBSTEP_KEYS"]

METRIC_KEYS = (
    "nrpe_3sigma_pct", "rpe_pp_pct", "tpe_pp_pct", "pes_3sigma_pct",
    "pzt_stroke_peak_pct", "pzt_stroke_3sigma_pct", "pzt_saturated_samples",
)
_WORSE_IS_LARGER = METRIC_KEYS  # every metric: larger is worse


@dataclass(frozen=True)
class PesMetrics:
    """The benchmark metrics of one simulated case, in %TP (``hdd_benchmark.md``)."""

    nrpe_3sigma_pct: float
    rpe_pp_pct: float
    tpe_pp_pct: float
    pes_3sigma_pct: float
    pzt_stroke_peak_pct: float
    pzt_stroke_3sigma_pct: float
    pzt_saturated_samples: int

    def as_dict(self) -> dict:
        return asdict(self)


SUBSTEP_KEYS = (
    "head_position_3sigma_pct", "head_position_3sigma_nm", "pzt_stroke_peak_nm", "pzt_stroke_3sigma_nm",
    "head_position_3sigma_pes_instants_pct", "pzt_stroke_peak_pes_instants_nm",
)


@dataclass(frozen=True)
class SubstepMetrics(PesMetrics):
    """The metrics of a case judged between PES samples (the IEEJ 2022 benchmark's
    protocol, :data:`dualservo.validation.sampled_data.PROTOCOL`): the CONTRACT's keys,
    the PZT ones over every sub-step, and the benchmark's figures.

    ``head_position_3sigma_pct``, ``_nm``: 3 std of the head position over every
    sub-step of the window (the benchmark's figure of merit); ``pzt_stroke_peak_nm``,
    ``pzt_stroke_3sigma_nm``: the PZT figures in nm; ``*_pes_instants_*``: the same read
    at the PES instants only.
    """

    head_position_3sigma_pct: float
    head_position_3sigma_nm: float
    pzt_stroke_peak_nm: float
    pzt_stroke_3sigma_nm: float
    head_position_3sigma_pes_instants_pct: float
    pzt_stroke_peak_pes_instants_nm: float


def case_metrics(sim: SimulationResult) -> list[PesMetrics]:
    """Metrics of every case of a simulation."""
    R = sim.revolutions
    out = []
    for c in range(sim.stats.shape[1]):
        s1, s2 = sim.sector_sum[:, c], sim.sector_sq[:, c]
        rpe = s1 / R
        var = np.maximum(s2 - R * rpe**2, 0.0) / (R - 1)
        st = sim.stats[:, c]
        n = st[7]
        pes_var = max(st[3] / n - (st[2] / n) ** 2, 0.0) * n / (n - 1)
        ym_var = max(st[5] / n - (st[4] / n) ** 2, 0.0) * n / (n - 1)
        out.append(PesMetrics(
            nrpe_3sigma_pct=float(100 * 3 * np.sqrt(np.mean(var))),
            rpe_pp_pct=float(100 * (rpe.max() - rpe.min())),
            tpe_pp_pct=float(100 * (st[0] - st[1])),
            pes_3sigma_pct=float(100 * 3 * np.sqrt(pes_var)),
            pzt_stroke_peak_pct=float(100 * st[6]),
            pzt_stroke_3sigma_pct=float(100 * 3 * np.sqrt(ym_var)),
            pzt_saturated_samples=int(st[8]),
        ))
    return out


def metrics_from_series(pes: np.ndarray, pzt: np.ndarray, period: int, saturated: int = 0) -> PesMetrics:
    """The same metrics from recorded series (already trimmed to whole revolutions)."""
    R = pes.size // period
    rev = pes[: R * period].reshape(R, period)
    rpe = rev.mean(axis=0)
    var = rev.var(axis=0, ddof=1)
    return PesMetrics(
        float(100 * 3 * np.sqrt(var.mean())), float(100 * np.ptp(rpe)), float(100 * np.ptp(pes)),
        float(100 * 3 * np.std(pes, ddof=1)), float(100 * np.max(np.abs(pzt))), float(100 * 3 * np.std(pzt, ddof=1)),
        int(saturated),
    )


def worst_case(metrics: list[PesMetrics]) -> PesMetrics:
    """Element-wise worst (largest) over cases, of the type of the first (every
    metric: larger is worse)."""
    kind = type(metrics[0])
    d = {f.name: max(getattr(m, f.name) for m in metrics) for f in fields(kind)}
    d["pzt_saturated_samples"] = int(d["pzt_saturated_samples"])
    return kind(**d)
