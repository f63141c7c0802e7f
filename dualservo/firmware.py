"""Firmware files from filters.json: ``filters.mat`` for MATLAB/Simulink users and
``filters.h`` (C99, every filter as second-order sections in double, Q15 and Q31).

The sections, the RDOB Q structure and the fixed-point format are
:mod:`design.fixed_point`'s (its docstring gives them); this module only writes them.
What the quantised coefficients do to ``|S|`` and the margins is
:mod:`validation.quantisation`'s.
"""

from __future__ import annotations

import io
import re
import textwrap

import numpy as np
import scipy.io

from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    FirmwareError,
    RdobBlock,
    SosBlock,
    block_grid,
    firmware_blocks,
    fixed_point,
    response_errors,
)

__all__ = ["matlab_name", "mat_bytes", "c_header"]

_C_TYPES = {"q15": "int16_t", "q31": "int32_t"}


# --------------------------------------------------------------------------- MATLAB


def matlab_name(name: str, taken: set[str] | None = None) -> str:
    """A valid MATLAB identifier for ``name``: characters outside ``[A-Za-z0-9_]`` become
    ``_``, a name not starting with a letter gets an ``x`` in front, it is cut to 63
    characters (``namelengthmax``), and ``_2``, ``_3``... make it unique within ``taken``."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", name)
    if not out or not out[0].isalpha():
        out = "x" + out
    out = out[:63]
    if taken is not None:
        base, i = out, 2
        while out in taken:
            suffix = f"_{i}"
            out, i = base[: 63 - len(suffix)] + suffix, i + 1
        taken.add(out)
    return out


def _mat_value(value, names: list):
    if isinstance(value, dict):
        taken: set[str] = set()
        out = {}
        for k, v in value.items():
            key = matlab_name(k, taken)
            if key != k:
                names.append(["field", key, k])
            out[key] = _mat_value(v, names)
        return out
    if isinstance(value, bool):
        return np.bool_(value)
    if isinstance(value, (int, float)):
        return float(value)
    if value is None:
        return np.zeros((0, 0))
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, str) for v in value):
            return np.array(value, dtype=object)
        try:
            if not any(isinstance(v, dict) for v in value):
                return np.array(value, float)
        except (TypeError, ValueError):
            pass  # ragged or mixed: a cell array
        cell = np.empty(len(value), dtype=object)
        cell[:] = [_mat_value(v, names) for v in value]
        return cell
    return value


def mat_bytes(filters_doc: dict, *, problem: str | None = None) -> bytes:
    """``filters.mat`` (MATLAB v5): filters.json as MATLAB structs.

    Variables: ``candidates`` (a struct with one field per candidate, each a struct with
    one field per block holding its realisation, coefficients, ``delay_samples`` and
    ``sample_time_s`` under the filters.json keys), ``sample_time_s``,
    ``sign_convention``, ``schema``, ``problem`` and ``name_map``, an ``n x 3`` cell
    ``{kind, matlab_name, filters_json_name}`` of every name :func:`matlab_name` changed.
    Coefficient lists become double matrices (``sos`` n x 6, ``A`` n x n...), so
    ``candidates.dual_stage_rdob.vcm_notches.sos`` reads as in filters.json.
    """
    names: list[list[str]] = []
    cands: dict = {}
    taken: set[str] = set()
    for cand, blocks in filters_doc["candidates"].items():
        key = matlab_name(cand, taken)
        if key != cand:
            names.append(["candidate", key, cand])
        taken_blocks: set[str] = set()
        cands[key] = {}
        for name, block in blocks.items():
            bkey = matlab_name(name, taken_blocks)
            if bkey != name:
                names.append(["block", bkey, name])
            value = _mat_value(block, names)
            for k in ("A", "B", "C", "D"):
                if k in value:
                    value[k] = np.atleast_2d(value[k])
            if "sos" in value:
                value["sos"] = np.asarray(value["sos"], float).reshape(-1, 6)
            cands[key][bkey] = value
    name_map = np.empty((len(names), 3), dtype=object)
    for i, row in enumerate(names):
        name_map[i] = row
    variables = {
        "candidates": cands,
        "sample_time_s": float(filters_doc["sample_time_s"]),
        "sign_convention": filters_doc.get("sign_convention", ""),
        "schema": float(filters_doc.get("schema", 1)),
        "problem": problem or filters_doc.get("problem", ""),
        "name_map": name_map,
    }
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, format="5", oned_as="row", do_compression=True)
    data = bytearray(buf.getvalue())
    # the v5 header's 116 text bytes carry a creation date; a fixed text keeps the file the same
    text = f"MATLAB 5.0 MAT-file, dualservo.firmware, filters.json of {problem or 'a problem'}"
    data[:116] = text.encode("ascii", "replace")[:116].ljust(116, b" ")
    return bytes(data)


# --------------------------------------------------------------------------- C header


def _c_ident(*parts: str) -> str:
    out = re.sub(r"[^A-Za-z0-9_]", "_", "_".join(("ds",) + parts))
    return re.sub("_+", "_", out)


def _c_double(x: float) -> str:
    x = float(x)
    if not np.isfinite(x):
        raise FirmwareError(f"cannot write the non-finite coefficient {x} to C")
    s = repr(x)
    return s if any(c in s for c in ".en") else s + ".0"


def _c_int(q: int, bits: int) -> str:
    if q == -(2**bits):
        return f"(-{2**bits - 1} - 1)"
    return str(int(q))


def _rows(rows, fmt_item) -> str:
    return (
        "{\n" + ",\n".join("    {" + ", ".join(fmt_item(v) for v in r) + "}" for r in rows) + "\n}"
    )


def _flat(values, fmt_item, per_line: int = 6) -> str:
    items = [fmt_item(v) for v in values]
    lines = [", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]
    return "{\n    " + ",\n    ".join(lines) + "\n}"


def _emit_sections(lines: list[str], ident: str, blk: SosBlock) -> None:
    n = len(blk.sections)
    macro = ident.upper()
    lines.append(f"#define {macro}_SECTIONS {n}")
    lines.append(f"#define {macro}_DELAY_SAMPLES {blk.delay_samples}")
    lines.append(f"static const double {ident}_gain = {_c_double(blk.gain)};")
    lines.append(f"static const double {ident}_sos[{n}][5] = {_rows(blk.sections, _c_double)};")
    for fmt, bits in FIXED_POINT_BITS.items():
        ctype = _C_TYPES[fmt]
        g, rows = blk.fixed(fmt)
        lines.append(f"static const {ctype} {ident}_gain_{fmt} = {_c_int(g.q.item(), bits)};")
        lines.append(f"static const int8_t {ident}_gain_shift_{fmt} = {g.shift};")
        lines.append(
            f"static const {ctype} {ident}_sos_{fmt}[{n}][5] = "
            f"{_rows([r.q for r in rows], lambda v, b=bits: _c_int(v, b))};"
        )
        lines.append(
            f"static const int8_t {ident}_shift_{fmt}[{n}] = "
            f"{_flat([r.shift for r in rows], str, 16)};"
        )


def _emit_taps(lines: list[str], ident: str, taps: np.ndarray) -> None:
    n = len(taps)
    lines.append(f"#define {ident.upper()}_TAPS {n}")
    lines.append(f"static const double {ident}_taps[{n}] = {_flat(taps, _c_double, 4)};")
    for fmt, bits in FIXED_POINT_BITS.items():
        fx = fixed_point(taps, bits)
        lines.append(
            f"static const {_C_TYPES[fmt]} {ident}_taps_{fmt}[{n}] = "
            f"{_flat(fx.q, lambda v, b=bits: _c_int(v, b), 8)};"
        )
        lines.append(f"static const int8_t {ident}_taps_shift_{fmt} = {fx.shift};")


def _emit_scalar(lines: list[str], ident: str, value: float) -> None:
    lines.append(f"static const double {ident} = {_c_double(value)};")
    for fmt, bits in FIXED_POINT_BITS.items():
        fx = fixed_point(value, bits)
        lines.append(f"static const {_C_TYPES[fmt]} {ident}_{fmt} = {_c_int(fx.q.item(), bits)};")
        lines.append(f"static const int8_t {ident}_shift_{fmt} = {fx.shift};")


def _emit_rdob(lines: list[str], ident: str, blk: RdobBlock) -> None:
    macro = ident.upper()
    h_taps = blk.q_taps if blk.h_taps is None else blk.h_taps
    h_note = "h = q (same taps and sections)" if blk.h_taps is None else "h: its own (*_h_*)"
    lines += [
        "/* Structure of eq. (36), not its expanded polynomial: with the DOB's input",
        " * w = P_n^-1 y_hat - z^-m u (Fig. 9, y_hat = -e),",
        " *   d_hat[k] = alpha^N (n_q/d_q){d_hat[k - DELAY_Q]}",
        " *            + (1 - alpha^N) (n_h/d_h){w[k - DELAY_H]},",
        " * i.e. Q = (1 - alpha^N) z^-DELAY_H (n_h/d_h) / (1 - alpha^N z^-DELAY_Q n_q/d_q).",
        " * n_q: FIR taps (*_q_taps) over a delay line; d_q: all-pole sections (*_q_den_*);",
        f" * {h_note}.",
        " * DHAT_LINE / W_LINE: ring-buffer lengths (d_hat[k] .. d_hat[k - DELAY_Q - taps + 1]).",
        " */",
        f"#define {macro}_PERIOD {blk.period}",
        f"#define {macro}_REL_DEGREE {blk.rel_degree}",
        f"#define {macro}_ADVANCE_Q {blk.advance_q}",
        f"#define {macro}_ADVANCE_H {blk.advance_h}",
        f"#define {macro}_DELAY_Q {blk.delay_q}",
        f"#define {macro}_DELAY_H {blk.delay_h}",
        f"#define {macro}_DHAT_LINE {blk.delay_q + len(blk.q_taps)}",
        f"#define {macro}_W_LINE {blk.delay_h + len(h_taps)}",
        f"static const double {ident}_alpha = {_c_double(blk.alpha)};",
    ]
    _emit_scalar(lines, f"{ident}_alpha_n", blk.alpha_n)
    _emit_scalar(lines, f"{ident}_one_minus_alpha_n", 1.0 - blk.alpha_n)
    _emit_taps(lines, f"{ident}_q", blk.q_taps)
    _emit_sections(lines, f"{ident}_q_den", blk.q_den)
    if blk.h_taps is not None:
        _emit_taps(lines, f"{ident}_h", blk.h_taps)
        _emit_sections(lines, f"{ident}_h_den", blk.h_den)


_HEADER_DOC = """\
/*
 * {guard_file}: every filter of problem "{problem}", generated by dualservo.firmware
 * from filters.json. Do not edit; regenerate with `dualservo run`.
 *
 * Sample time: {dt} s (every filter runs once per PES sample).
 * Signals (filters.json sign_convention):
{sign}
 *
 * Each block X of candidate C is  ds_C_X_gain * z^-DS_C_X_DELAY_SAMPLES * prod_i H_i(z),
 * applied in section order, with second-order sections (a0 = 1)
 *     H_i(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),
 *     y[n]   = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]   (direct form I),
 * stored as rows {{b0, b1, b2, a1, a2}} in ds_C_X_sos (double). Each numerator is scaled
 * to max|b| = 1 and its scale moved into the gain. Sections are not scaled for internal
 * headroom: a fixed-point implementation chooses its own signal scaling.
 *
 * Fixed point, Qf with f = 15 (int16_t, *_q15) or f = 31 (int32_t, *_q31): a coefficient c
 * is stored as an integer q and a shift s,  c ~= q * 2^(s - f).  s is the smallest integer
 * with |q| <= 2^f - 1 (one s per section in *_shift_qf[i], one per tap array, one per
 * scalar); q = c * 2^(f - s) rounded to nearest, ties away from zero, saturated to
 * [-2^f, 2^f - 1]. Stable sections have |a1| < 2, so s = 1 (Q14 / Q30 storage) is usual.
 * A section in fixed point, x and y in one Q format, accumulator at least 64 bits:
 *     acc  = b0q x[n] + b1q x[n-1] + b2q x[n-2] - a1q y[n-1] - a2q y[n-2]
 *     y[n] = sat((acc + 2^(f - s - 1)) >> (f - s))      (round to nearest, saturate)
 * The gain: g ~= gain_qf * 2^(gain_shift_qf - f), applied as (gain_qf * v) * 2^(gain_shift_qf - f).
 * The reference steps below assume an arithmetic right shift of negative values (as gcc,
 * clang and the usual DSP compilers do); the Q31 one drops 2 of each 62-bit product's
 * bits before summing (guard bits against int64 overflow), which can change y by 1 LSB.
 *
 * The RDOB Q filters (blocks *_rdob_q) are given by their structure, not as sections;
 * see their comment. The effect of Q15 / Q31 coefficients on each filter, on |S| and on
 * the margins is in result.json under "quantisation".
 */
"""

_STEPS = """\
/* Reference section steps (direct form I); state s[4] = {x[n-1], x[n-2], y[n-1], y[n-2]}. */
static inline double ds_sos_step_f64(const double c[5], double s[4], double x)
{
    double y = c[0] * x + c[1] * s[0] + c[2] * s[1] - c[3] * s[2] - c[4] * s[3];
    s[1] = s[0];
    s[0] = x;
    s[3] = s[2];
    s[2] = y;
    return y;
}

static inline int16_t ds_sos_step_q15(const int16_t c[5], int8_t shift, int16_t s[4], int16_t x)
{
    int sh = 15 - shift;
    int64_t acc = (int64_t)c[0] * x + (int64_t)c[1] * s[0] + (int64_t)c[2] * s[1]
                - (int64_t)c[3] * s[2] - (int64_t)c[4] * s[3];
    int64_t y = (acc + ((int64_t)1 << (sh - 1))) >> sh;
    int16_t out = (int16_t)(y > INT16_MAX ? INT16_MAX : (y < INT16_MIN ? INT16_MIN : y));
    s[1] = s[0];
    s[0] = x;
    s[3] = s[2];
    s[2] = out;
    return out;
}

static inline int32_t ds_sos_step_q31(const int32_t c[5], int8_t shift, int32_t s[4], int32_t x)
{
    int sh = 31 - shift - 2;
    int64_t acc = (((int64_t)c[0] * x) >> 2) + (((int64_t)c[1] * s[0]) >> 2)
                + (((int64_t)c[2] * s[1]) >> 2) - (((int64_t)c[3] * s[2]) >> 2)
                - (((int64_t)c[4] * s[3]) >> 2);
    int64_t y = (acc + ((int64_t)1 << (sh - 1))) >> sh;
    int32_t out = (int32_t)(y > INT32_MAX ? INT32_MAX : (y < INT32_MIN ? INT32_MIN : y));
    s[1] = s[0];
    s[0] = x;
    s[3] = s[2];
    s[2] = out;
    return out;
}
"""


def c_header(filters_doc: dict, *, problem: str | None = None) -> str:
    """``filters.h``: a C99 header with every block of filters.json (format in its comment
    and in :mod:`design.fixed_point`). Deterministic: the same document gives the same
    text.

    A block :func:`design.fixed_point.firmware_blocks` refuses is left out with a comment
    saying why.

    Raises
    ------
    FirmwareError
        For two blocks whose C names coincide.
    """
    problem = problem or filters_doc.get("problem", "") or "problem"
    blocks, refused = firmware_blocks(filters_doc, strict=False)
    guard = _c_ident("filters", problem).upper() + "_H"
    sign = "\n".join(
        " *   " + line for line in textwrap.wrap(filters_doc.get("sign_convention", ""), 84)
    )
    lines = [
        _HEADER_DOC.format(
            guard_file="filters.h",
            problem=problem,
            dt=_c_double(filters_doc["sample_time_s"]),
            sign=sign,
        ),
        f"#ifndef {guard}",
        f"#define {guard}",
        "",
        "#include <stdint.h>",
        "",
        f"#define DS_SAMPLE_TIME_S {_c_double(filters_doc['sample_time_s'])}",
        "",
        _STEPS,
    ]
    seen: dict[str, str] = {}
    for cand, cblocks in blocks.items():
        lines.append(f"/* ======== candidate {cand} ======== */")
        for name, blk in cblocks.items():
            ident = _c_ident(cand, name)
            if ident.upper() in seen:
                raise FirmwareError(
                    f"{cand}.{name} and {seen[ident.upper()]} both map to the C name {ident}"
                )
            seen[ident.upper()] = f"{cand}.{name}"
            src = filters_doc["candidates"][cand][name]
            what = ", ".join(f"{k} {src[k]}" for k in ("equation", "input", "note") if k in src)
            lines.append("")
            lines.append(
                f'/* {cand} / {name}: filters.json realisation "{src["realisation"]}"'
                + (f"; {what}" if what else "")
                + " */"
            )
            f = block_grid(float(filters_doc["sample_time_s"]), {name: blk})
            for fmt in FIXED_POINT_BITS:
                e = response_errors(blk, src, f, fmt)
                lines.append(
                    f"/*   {fmt}: max|H_q/H - 1| = {e['max_rel_response_error']:.3g} "
                    f"at {e['at_hz']:.6g} Hz, max|H_q - H|/max|H| = "
                    f"{e['max_error_rel_peak']:.3g} */"
                )
            if isinstance(blk, RdobBlock):
                _emit_rdob(lines, ident, blk)
            else:
                _emit_sections(lines, ident, blk)
        for name, reason in refused.get(cand, {}).items():
            lines += ["", f"/* {cand} / {name}: NOT EXPORTED. {reason} */"]
        lines.append("")
    lines += [f"#endif /* {guard} */", ""]
    return "\n".join(lines)

