"""The IEEJ 2022 problems' figures as the tables of README.md and docs/ieej2022.md, read
from the result.json files a run wrote (nothing here computes a figure).

    dualservo run problems/ieej2022_example.toml problems/ieej2022_redesign.toml --out DIR
    python benchmarks/ieej2022_tables.py [DIR]        (default: reports/)

Per candidate: every case's head-position 3 sigma [%TP] (the benchmark's figure of
merit) and its peak PZT displacement [nm] by the benchmark's protocol, the worst case;
then whether the closed loop is stable on every case and the least margins over the nine
cases (``worst_margins``: the VCM loop, the PZT loop, the loop broken at the PES) with
the case that has them; and the redesign's sampled-data H2 limit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PROBLEMS = ("ieej2022_example", "ieej2022_redesign")


def _margin(w: dict) -> str:
    if not w:
        return "-"
    return (f"GM {w['gain_margin_db']:.2f} dB at {w['gain_margin_hz']:.0f} Hz ({w.get('gain_margin_case', '?')}), "
            f"PM {w['phase_margin_deg']:.1f} deg at {w['phase_margin_hz']:.0f} Hz ({w.get('phase_margin_case', '?')})")


def tables(root: Path) -> str:
    lines = []
    results = {p: json.loads((root / p / "result.json").read_text()) for p in PROBLEMS if (root / p).is_dir()}
    cands = [(p, c) for p, r in results.items() for c in r["candidates"]]
    if not cands:
        raise SystemExit(f"no result.json of {', '.join(PROBLEMS)} under {root}")
    head = "| case | " + " | ".join(f"{c['name']} 3σ [%TP] | PZT peak [nm]" for _, c in cands) + " |"
    lines += [head, "|" + "---|" * (1 + 2 * len(cands))]
    for i in range(max(len(c["case_metrics"]) for _, c in cands)):
        row = [str(i + 1)]
        for _, c in cands:
            m = c["case_metrics"][i]
            row += [f"{m['head_position_3sigma_pct']:.3f}", f"{m['pzt_stroke_peak_nm']:.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    row = ["worst"]
    for _, c in cands:
        w = c["worst_case"]
        row += [f"**{w['head_position_3sigma_pct']:.3f}**", f"{w['pzt_stroke_peak_nm']:.2f}"]
    lines += ["| " + " | ".join(row) + " |", ""]
    for p, c in cands:
        wm = c.get("worst_margins", {})
        lines.append(f"- `{p}` / `{c['name']}`: stable on every case: {c['closed_loop_stable']} "
                     f"(unstable: {c['unstable_cases'] or 'none'}); least over the cases: VCM loop "
                     f"{_margin(wm.get('vcm', {}))}; PZT loop {_margin(wm.get('pzt', {}))}; loop broken at the "
                     f"PES {_margin(wm.get('pes', {}))}; flags {c.get('flags') or 'none'}")
    red = results.get("ieej2022_redesign")
    if red is not None:
        b = red["bounds"]
        lines.append(f"- sampled-data H2 limit (ieej2022_redesign, nominal case): head position over every sub-step "
                     f"{b['head_position_3sigma_pct']:.3f} %TP, NRPE at the PES instants "
                     f"{b['nrpe_3sigma_pct']:.3f} %TP")
    for p, r in results.items():
        t = r["timings_s"]
        lines.append(f"- `{p}` timings [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    return "\n".join(lines)


if __name__ == "__main__":
    print(tables(Path(sys.argv[1] if len(sys.argv) > 1 else "reports")))
