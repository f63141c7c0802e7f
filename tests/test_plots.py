"""Report figures carry only the points their lines need (validation/plots.py)."""

import numpy as np
import pytest

from dualservo.design.grids import sensitivity_grid
from dualservo.validation import plots

from .conftest import DT


def _comb_db(f: np.ndarray) -> np.ndarray:
    """|1 - z^-N|/|1 - a^N z^-N| in dB, N = 220: a trench at every harmonic of 120 Hz."""
    zn = np.exp(-2j * np.pi * f * DT * 220)
    return 20 * np.log10(np.abs((1 - zn) / (1 - 0.999**220 * zn)) + 1e-12)


def _deviation(x, y, xs, ys, *, log_x):
    """Largest vertical distance of the kept polyline from the full data, in units of its
    y extent. Measured through the kept points' own float64 values: on a trench 100 dB
    deep within 0.01 Hz, float32's 1e-3 Hz at 13 kHz would alone move y by 10 dB (and
    the line by far less than a pixel)."""
    kept = np.argmin(np.abs(x[:, None] - xs[None, :].astype(float)), axis=0)
    np.testing.assert_allclose(ys, y[kept], rtol=1e-6, atol=1e-6 * np.ptp(y))
    u = np.log10(x) if log_x else x
    return np.max(np.abs(np.interp(u, u[kept], y[kept]) - y)) / np.ptp(y)


@pytest.mark.parametrize("log_x", [True, False])
def test_simplified_line_stays_within_the_tolerance(log_x):
    f = sensitivity_grid(DT, 220)  # the seed figures' grid: 5750 points, dense at the harmonics
    y = _comb_db(f)
    xs, ys = plots.screen_points(f, y, log_x=log_x)
    # the comb is the hard case: 25 grid points a trench, 110 trenches, most of them needed
    assert xs.dtype == np.float32 and xs.size < 0.6 * f.size, f"{xs.size} of {f.size} points kept"
    assert _deviation(f, y, xs, ys, log_x=log_x) <= plots.Y_TOLERANCE


def test_every_trench_keeps_its_depth():
    f = sensitivity_grid(DT, 220)
    y = _comb_db(f)
    xs, ys = plots.screen_points(f, y, log_x=False)
    harmonics = np.arange(1, 111) * 120.0
    for h in harmonics:
        near = np.abs(f - h) < 1.0
        assert ys[np.abs(xs - h) < 1.0].min() == pytest.approx(y[near].min(), abs=1e-3), f"trench at {h} Hz"


def test_smooth_curve_needs_few_points():
    f = np.logspace(0, 4, 5000)
    y = -40 * np.log10(f)  # a straight line on a log axis: its two ends
    xs, ys = plots.screen_points(f, y, log_x=True)
    assert xs.size == 2 and xs[0] == 1.0 and ys[-1] == pytest.approx(-160.0)


def test_data_that_cannot_be_simplified_is_kept_whole():
    x = np.array([3.0, 1.0, 2.0, 5.0])  # not ascending
    assert plots.screen_points(x, x)[0].size == 4
    y = np.array([1.0, np.nan, 2.0, 3.0])
    assert plots.screen_points(np.arange(4.0), y)[0].size == 4
