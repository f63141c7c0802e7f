"""Plotly figure factories. Pure: data in, ``plotly.graph_objects.Figure`` out."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

__all__ = ["bode", "magnitude", "lines", "histogram", "bars"]

_LAYOUT = dict(template="plotly_white", height=420, margin=dict(l=70, r=20, t=50, b=60), legend=dict(orientation="h", y=-0.2))


def _db(h: np.ndarray) -> np.ndarray:
    return 20 * np.log10(np.maximum(np.abs(h), 1e-300))


def bode(f_hz: np.ndarray, curves: Mapping[str, np.ndarray], title: str, *, log_x: bool = True) -> go.Figure:
    """Magnitude [dB] and phase [deg] against frequency [Hz]."""
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.06)
    for name, h in curves.items():
        fig.add_trace(go.Scatter(x=f_hz, y=_db(h), name=name, legendgroup=name, mode="lines"), row=1, col=1)
        fig.add_trace(
            go.Scatter(x=f_hz, y=np.degrees(np.angle(h)), name=name, legendgroup=name, showlegend=False, mode="lines"),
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
        fig.add_trace(go.Scatter(x=f_hz, y=_db(h), name=name, mode="lines"))
    for name, (fe, ye) in (envelopes or {}).items():
        fig.add_trace(go.Scatter(x=fe, y=ye, name=name, mode="lines", line=dict(dash="dash")))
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
        fig.add_trace(go.Scatter(x=x, y=y, name=name, mode="lines"))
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
