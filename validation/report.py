"""HTML report pages: sections of text, tables and plotly figures.

Every page references ``plotly.min.js`` once per reports folder (``../plotly.min.js``
from a problem page) so it reads offline without inlining the library in every file.
"""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path

import plotly
import plotly.graph_objects as go

__all__ = ["Page", "plotly_js_path", "fmt"]

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1180px;margin:2em auto;\
padding:0 1em;color:#222}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:1em 0;font-size:.9em}\
td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}
th{background:#f4f4f4}td.l,th.l{text-align:left}.fail{background:#fde2e2}.pass{background:#e5f6e5}
.caption{font-size:.9em;color:#444;margin:.2em 0 1.5em}\
.note{background:#fff8e1;padding:.6em 1em;border-left:4px solid #f0c000}
code{background:#f4f4f4;padding:0 .2em}
"""


def plotly_js_path() -> Path:
    """The ``plotly.min.js`` shipped inside the plotly package."""
    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def fmt(x, digits: int = 4) -> str:
    """Format a number for a table cell (``-`` for None/NaN)."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    try:
        xf = float(x)
    except (TypeError, ValueError):
        return html.escape(str(x))
    if xf != xf:
        return "-"
    if xf == 0:
        return "0"
    if abs(xf) >= 1e5 or abs(xf) < 1e-3:
        return f"{xf:.{digits}g}"
    return f"{xf:.{digits}g}" if abs(xf) < 1 else f"{xf:.{max(digits - len(str(int(abs(xf)))), 1)}f}"


@dataclass
class Page:
    """An HTML page built section by section."""

    title: str
    js_src: str = "../plotly.min.js"
    parts: list[str] = field(default_factory=list)
    n_figures: int = 0

    def heading(self, text: str) -> None:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")

    def text(self, text: str, *, raw: bool = False, note: bool = False) -> None:
        body = text if raw else html.escape(text)
        cls = ' class="note"' if note else ""
        self.parts.append(f"<p{cls}>{body}</p>")

    def table(self, header: list[str], rows: list[list], *, left: int = 1, row_class: list[str] | None = None) -> None:
        out = ["<table><tr>"]
        out += [f'<th class="l">{html.escape(h)}</th>' if i < left else f"<th>{html.escape(h)}</th>"
                for i, h in enumerate(header)]
        out.append("</tr>")
        for r, row in enumerate(rows):
            cls = f' class="{row_class[r]}"' if row_class and row_class[r] else ""
            out.append(f"<tr{cls}>")
            for i, cell in enumerate(row):
                c = cell if isinstance(cell, str) else fmt(cell)
                out.append(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>")
            out.append("</tr>")
        out.append("</table>")
        self.parts.append("".join(out))

    def figure(self, fig: go.Figure, caption: str) -> None:
        self.n_figures += 1
        div = fig.to_html(full_html=False, include_plotlyjs=False, div_id=f"fig{self.n_figures}",
                          config={"displaylogo": False, "responsive": True})
        self.parts.append(div + f'<p class="caption">Figure {self.n_figures}. {html.escape(caption)}</p>')

    def render(self) -> str:
        return (
            "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(self.title)}</title><style>{_CSS}</style>"
            f"<script src='{self.js_src}'></script></head><body>"
            f"<h1>{html.escape(self.title)}</h1>" + "\n".join(self.parts) + "</body></html>"
        )
