"""Peaks narrower than the grid: design.lti.resolve_peaks against closed forms."""

import numpy as np
import pytest

from dualservo.design.lti import resolve_peaks

DT = 3.7879e-5


def _resonance(r: float, f0: float):
    """|1 / (1 - 2 r cos(t) z^-1 + r^2 z^-2)| on the unit circle, t = 2 pi f0 dt."""
    t = 2 * np.pi * f0 * DT

    def mag(f):
        z = np.exp(-2j * np.pi * np.asarray(f) * DT)
        return np.abs(1 / (1 - 2 * r * np.cos(t) * z + r * r * z * z))

    return mag


@pytest.mark.parametrize("r", [0.9998, 0.99999])
def test_a_peak_between_grid_points_is_found(r):
    """A pole at radius 0.9998 peaks within 1 Hz: a 30-Hz grid misses it by tens of
    dB, the refinement finds it within 1e-5 of a 1-mHz dense evaluation."""
    mag = _resonance(r, 4097.7)
    grid = np.linspace(10.0, 13000.0, 434)  # 30 Hz apart, none within 1 Hz of the peak
    dense = np.arange(4090.0, 4105.0, 1e-3)
    true_peak = float(np.max(mag(dense)))
    ps = resolve_peaks(mag, grid, top=2)
    assert np.max(mag(grid)) < true_peak / 5, "the grid should miss the peak for this test to mean anything"
    assert ps.peak == pytest.approx(true_peak, rel=1e-5), f"refined {ps.peak:.6g} vs dense {true_peak:.6g}"
    assert ps.f_hz[0] == pytest.approx(dense[np.argmax(mag(dense))], abs=2e-3)
    assert ps.grid_magnitude[0] == pytest.approx(np.max(mag(grid)))


def test_two_peaks_are_ranked_and_values_reused():
    m1, m2 = _resonance(0.9995, 1500.0), _resonance(0.9999, 6000.0)

    def mag(f):
        return m1(f) + m2(f)

    grid = np.linspace(10.0, 13000.0, 300)
    calls = []

    def counted(f):
        calls.append(np.size(f))
        return mag(f)

    ps = resolve_peaks(counted, grid, values=mag(grid), top=2, levels=4)
    assert len(calls) == 4 and grid.size not in calls  # the grid values were not recomputed
    assert ps.f_hz[0] == pytest.approx(6000.0, abs=0.05) and ps.f_hz[1] == pytest.approx(1500.0, abs=0.5)
    assert ps.magnitude[0] > ps.magnitude[1]
