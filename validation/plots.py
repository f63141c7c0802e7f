"""Plotly figure factories. Pure: data in, ``plotly.graph_objects.Figure`` out.

Every line trace carries only the points its drawing needs (:func:`screen_points`):
the frequency grids of the seed figures have thousands of points, most of them on
smooth stretches a line through far fewer draws to the same pixels, and the dense
ones around the RRO harmonics, whose trenches must stay.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

__all__ = ["bode", "magnitude", "lines", "histogram", "bars", "screen_points"]

_LAYOUT = dict(
    template="plotly_white", height=420, margin=dict(l=70, r=20, t=50, b=60), legend=dict(orientation="h", y=-0.2)
)
# How far a simplified line may pass from the full one, as a fraction of the trace's
# y extent: 1/2000 is under 0.2 px on the reports' plot areas (about 220-310 px tall),
# and still under 2 px when zoomed tenfold.
Y_TOLERANCE = 5e-4


def screen_points(
    x: np.ndarray, y: np.ndarray, *, log_x: bool = False, log_y: bool = False, tolerance: float = Y_TOLERANCE
) -> tuple[np.ndarray, np.ndarray]:
    """The points of a line trace needed to draw it to within ``tolerance``.

    Ramer-Douglas-Peucker simplification in the plot's own coordinates (``log10`` on a
    log axis, where plotly draws straight segments) with the vertical distance: a
    point is kept when the segment between the points kept either side of it would pass
    more than ``tolerance`` times the y extent of the trace away from it. Peaks and
    trenches, however narrow, keep their extreme points; smooth stretches keep a few.
    The kept points are returned as float32 (7 significant digits, beyond any screen).

    Parameters
    ----------
    x : (n,) ndarray
        Abscissae, ascending (frequency [Hz], time [s], ...).
    y : (n,) ndarray
        Ordinates, in the unit plotted (dB, deg, %TP, ...).
    log_x, log_y : bool
        Whether the x and y axes are logarithmic.
    tolerance : float
        Largest vertical distance of the simplified line from every point, as a fraction
        of the trace's y extent on its axis [-].

    Returns
    -------
    x, y : (m,) ndarray of float32
        The kept points, ``m <= n``, the first and last always among them. A trace that
        is not ascending in ``x`` or not finite everywhere is returned whole.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or x.shape != y.shape or (log_x and not np.all(x > 0)) or (log_y and not np.all(y > 0)):
        return x.astype(np.float32), y.astype(np.float32)
    u = np.log10(x) if log_x else x
    v = np.log10(y) if log_y else y
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v)) and np.all(np.diff(u) >= 0)):
        return x.astype(np.float32), y.astype(np.float32)
    keep = np.zeros(x.size, bool)
    keep[[0, -1]] = True
    tol = tolerance * float(np.ptp(v))
    stack = [(0, x.size - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        du = u[j] - u[i]
        t = (u[i + 1 : j] - u[i]) / du if du > 0 else np.zeros(j - i - 1)
        dev = np.abs(v[i + 1 : j] - (v[i] + t * (v[j] - v[i])))
        k = int(np.argmax(dev))
        if dev[k] > tol:
            m = i + 1 + k
            keep[m] = True
            stack += [(i, m), (m, j)]
    return x[keep].astype(np.float32), y[keep].astype(np.float32)


def _line(x: np.ndarray, y: np.ndarray, *, log_x: bool, log_y: bool = False, **trace) -> go.Scatter:
    xs, ys = screen_points(x, y, log_x=log_x, log_y=log_y)
    return go.Scatter(x=xs, y=ys, mode="lines", **trace)


def _db(h: np.ndarray) -> np.ndarray:
    return 20 * np.log10(np.maximum(np.abs(h), 1e-300))


def bode(f_hz: np.ndarray, curves: Mapping[str, np.ndarray], title: str, *, log_x: bool = True) -> go.Figure:
    """Magnitude [dB] and phase [deg] against frequency [Hz]."""
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.06)
    for name, h in curves.items():
        fig.add_trace(_line(f_hz, _db(h), log_x=log_x, name=name, legendgroup=name), row=1, col=1)
        fig.add_trace(
            _line(f_hz, np.degrees(np.angle(h)), log_x=log_x, name=name, legendgroup=name, showlegend=False),
            row=2, col=1,
        )
    fig.update_yaxes(title_text="magnitude [dB]", row=1, col=1)
    fig.update_yaxes(title_text="phase [deg]", row=2, col=1)
    fig.update_xaxes(title_text="frequency [Hz]", type="log" if log_x else "linear", row=2, col=1)
    fig.update_xaxes(type="log" if log_x else "linear", row=1, col=1)
    fig.update_layout(title=title, **{**_LAYOUT, "height": 560})
    return fig


def magnitude(
    f_hz: np.ndarray,
    curves: Mapping[str, np.ndarray],
    title: str,
    *,
    log_x: bool = True,
    y_title: str = "magnitude [dB]",
    x_range: Sequence[float] | None = None,
    envelopes: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> go.Figure:
    """Magnitudes [dB] against frequency [Hz]; ``envelopes`` are (f, dB) limit curves."""
    fig = go.Figure()
    for name, h in curves.items():
        fig.add_trace(_line(f_hz, _db(h), log_x=log_x, name=name))
    for name, (fe, ye) in (envelopes or {}).items():
        fig.add_trace(_line(fe, ye, log_x=log_x, name=name, line=dict(dash="dash")))
    fig.update_xaxes(title_text="frequency [Hz]", type="log" if log_x else "linear")
    if x_range is not None:
        fig.update_xaxes(range=list(np.log10(x_range)) if log_x else list(x_range))
    fig.update_yaxes(title_text=y_title)
    fig.update_layout(title=title, **_LAYOUT)
    return fig


def lines(
    x: np.ndarray, curves: Mapping[str, np.ndarray], title: str, *, x_title: str, y_title: str, log_x: bool = False,
    log_y: bool = False,
) -> go.Figure:
    """Plain line plot of real data."""
    fig = go.Figure()
    for name, y in curves.items():
        fig.add_trace(_line(x, y, log_x=log_x, log_y=log_y, name=name))
    fig.update_xaxes(title_text=x_title, type="log" if log_x else "linear")
    fig.update_yaxes(title_text=y_title, type="log" if log_y else "linear")
    fig.update_layout(title=title, **_LAYOUT)
    return fig


def histogram(samples: Mapping[str, np.ndarray], title: str, *, x_title: str, limit: float | None = None,
              bins: int = 80) -> go.Figure:
    """Histograms binned here on common edges (the page carries counts, not samples)."""
    fig = go.Figure()
    finite = [np.asarray(s)[np.isfinite(s)] for s in samples.values()]
    lo = min((float(f.min()) for f in finite if f.size), default=-1.0)
    hi = max((float(f.max()) for f in finite if f.size), default=1.0)
    if limit is not None:
        lo, hi = min(lo, -limit), max(hi, limit)
    edges = np.linspace(lo, hi, bins + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    for name, s in zip(samples, finite):
        counts, _ = np.histogram(s, edges)
        fig.add_trace(go.Bar(x=centres, y=counts, name=name, opacity=0.6, width=float(edges[1] - edges[0])))
    if limit is not None:
        for v in (-limit, limit):
            fig.add_vline(x=v, line_dash="dash", annotation_text="stroke limit")
    fig.update_layout(barmode="overlay", title=title, **_LAYOUT)
    fig.update_xaxes(title_text=x_title)
    fig.update_yaxes(title_text="samples")
    return fig


def bars(labels: Sequence[str], series: Mapping[str, Sequence[float]], title: str, *, y_title: str) -> go.Figure:
    fig = go.Figure()
    for name, vals in series.items():
        fig.add_trace(go.Bar(x=list(labels), y=list(vals), name=name))
    fig.update_layout(barmode="group", title=title, **_LAYOUT)
    fig.update_yaxes(title_text=y_title)
    return fig
