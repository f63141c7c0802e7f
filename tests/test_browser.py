"""Every report opens in a real browser: Debian's Chromium, headless, driven by Playwright.

Runs ``dualservo run`` on ``problems/seed_reproduction.toml`` into a temporary folder,
then opens ``index.html`` and every ``*/report.html`` from disk: no console error, no
page error, no failed request, plotly loaded and every figure drawn, and a screenshot
that is not blank. ``make test`` installs Chromium (``apt-get install chromium``) when
it is missing; without it this test fails rather than skips.
"""

import io
import json
from pathlib import Path

import pytest
from PIL import Image

from dualservo.cli import main

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
# As the machine notes prescribe for root in a closed network: no sandbox, no GPU, and
# none of Chromium's own connections (updates, sync, field trials).
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TIMEOUT_MS = 30_000

# True once plotly has drawn every figure of the page (each div gets its <svg class="main-svg">).
_ALL_FIGURES_DRAWN = """() => {
    const divs = [...document.querySelectorAll('.plotly-graph-div')];
    return divs.every(d => d.querySelector('.main-svg') !== null);
}"""
_FIGURE_SIZES = """() => [...document.querySelectorAll('.plotly-graph-div')].map(d => {
    const r = d.querySelector('.main-svg').getBoundingClientRect();
    return [d.id, r.width, r.height];
})"""


@pytest.fixture(scope="session")
def reports(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("browser_reports")
    code = main(
        [
            "run",
            str(ROOT / "problems" / "seed_reproduction.toml"),
            "--out",
            str(out),
            "--quiet",
            "--jobs",
            "2",
        ]
    )
    assert code in (0, 1), f"dualservo run exited {code} on seed_reproduction.toml (2 is bad input)"
    return out


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists():
        pytest.fail(
            f"{CHROMIUM} not found: the browser test needs Debian's Chromium. `make test` installs "
            "it when run as root; otherwise `apt-get install --no-install-recommends chromium`."
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=TIMEOUT_MS
        )
        yield b
        b.close()


def _not_blank(png: bytes) -> tuple[bool, str]:
    """A page screenshot shows something: many colours and a fair share of non-white pixels."""
    im = Image.open(io.BytesIO(png)).convert("RGB")
    colours = im.getcolors(maxcolors=1 << 16)
    n_colours = len(colours) if colours is not None else 1 << 16
    grey = im.convert("L")
    inked = sum(grey.histogram()[:245]) / (im.width * im.height)
    return (
        n_colours >= 32 and inked >= 0.005,
        f"{n_colours} colours, {100 * inked:.2f} % of pixels not white",
    )


def _open(browser, path: Path, shot: Path) -> tuple[list[str], list[str], int]:
    """Open one page; return (problems found, links it holds, number of figures)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    problems: list[str] = []
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(TIMEOUT_MS)
    page.on(
        "console",
        lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
    )
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url} ({r.failure})"))
    try:
        page.goto(path.as_uri(), wait_until="load")
        plotly_loaded = page.evaluate("() => typeof window.Plotly === 'object'")
        if not plotly_loaded:
            problems.append("plotly.min.js did not load (window.Plotly undefined)")
        n_figures = page.locator(".plotly-graph-div").count()
        if n_figures and plotly_loaded:
            try:
                page.wait_for_function(_ALL_FIGURES_DRAWN)
            except PlaywrightTimeout:
                problems.append(
                    f"not every one of the {n_figures} figures was drawn within {TIMEOUT_MS} ms"
                )
            else:
                for div_id, w, h in page.evaluate(_FIGURE_SIZES):
                    if w < 100 or h < 100:
                        problems.append(f"figure {div_id} drawn {w:.0f} x {h:.0f} px")
        links = page.evaluate("() => [...document.querySelectorAll('a[href]')].map(a => a.href)")
        png = page.screenshot(full_page=True)
        shot.write_bytes(png)
        ok, why = _not_blank(png)
        if not ok:
            problems.append(f"blank screenshot: {why}")
    finally:
        page.close()
    return problems, links, n_figures


def test_every_report_renders_in_chromium(reports, browser, tmp_path):
    pages = [reports / "index.html", *sorted(reports.glob("*/report.html"))]
    assert len(pages) >= 2 and pages[0].is_file(), f"reports written: {sorted(reports.rglob('*'))}"
    found = {}
    for page in pages:
        name = str(page.relative_to(reports))
        problems, links, n_figures = _open(
            browser, page, tmp_path / (name.replace("/", "_") + ".png")
        )
        if page.name == "report.html" and n_figures == 0:
            problems.append("no plotly figure on a problem report")
        if page.name == "index.html":
            targets = [
                Path(link.removeprefix("file://")) for link in links if link.startswith("file://")
            ]
            reports_linked = sorted(t for t in targets if t.name == "report.html")
            if reports_linked != pages[1:]:
                problems.append(f"index links {reports_linked}, reports are {pages[1:]}")
        if problems:
            found[name] = problems
    assert not found, (
        "pages with problems (screenshots in "
        + str(tmp_path)
        + "):\n"
        + json.dumps(found, indent=1)
    )
