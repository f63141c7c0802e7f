"""Firmware files from filters.json: ``filters.mat`` for MATLAB/Simulink users (with
each block's ``SOSMatrix`` / ``ScaleValues`` for ``dsp.BiquadFilter``) and ``filters.h``
(C99: every filter in double, in CMSIS-DSP's biquad layouts -- ``q15``, ``q31``,
``f32`` direct form I, ``f32`` direct form II transposed -- and, for the sections near
``z = 1``, as delta-operator sections in Q15 / Q31).

The sections, the RDOB Q structure and the fixed-point forms are
:mod:`design.fixed_point`'s (its docstring gives them), CMSIS's arithmetic
:mod:`design.cmsis`'s; this module only writes them. What the quantised coefficients do
to ``|S|``, the margins and the simulated loops is :mod:`validation.quantisation`'s.
"""

from __future__ import annotations

import io
import re
import textwrap

import numpy as np
import scipy.io

from dualservo.design.cmsis import DELTA_GUARD_BITS
from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    FORMS,
    FirmwareError,
    FixedPoint,
    RdobBlock,
    SosBlock,
    block_grid,
    doc_response,
    firmware_blocks,
    fixed_point,
    response_errors,
)

__all__ = ["matlab_name", "mat_bytes", "c_header", "biquad_filter_arrays", "fir_coefficients"]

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


def biquad_filter_arrays(blk: SosBlock) -> tuple[np.ndarray, np.ndarray]:
    """``(SOSMatrix, ScaleValues)`` of MATLAB's ``dsp.BiquadFilter`` for ``blk``: rows
    ``[b0 b1 b2 1 a1 a2]`` (MATLAB's sign, as scipy's) and the gain before the first
    section followed by ones (``n + 1`` values). The pure delay is not in them."""
    sos = np.column_stack([blk.sections[:, :3], np.ones(len(blk.sections)), blk.sections[:, 3:]])
    return sos, np.concatenate([[blk.gain], np.ones(len(blk.sections))])


def _biquad_fields(blk: SosBlock | RdobBlock) -> dict[str, np.ndarray]:
    if isinstance(blk, SosBlock):
        sos, scale = biquad_filter_arrays(blk)
        return {"SOSMatrix": sos, "ScaleValues": scale[:, None]}
    out = {}
    for part, den in zip(("q_den", "h_den"), blk.dens):
        sos, scale = biquad_filter_arrays(den)
        out[f"{part}_SOSMatrix"], out[f"{part}_ScaleValues"] = sos, scale[:, None]
    return out


def mat_bytes(filters_doc: dict, *, problem: str | None = None) -> bytes:
    """``filters.mat`` (MATLAB v5): filters.json as MATLAB structs.

    Variables: ``candidates`` (a struct with one field per candidate, each a struct with
    one field per block holding its realisation, coefficients, ``delay_samples`` and
    ``sample_time_s`` under the filters.json keys), ``sample_time_s``,
    ``sign_convention``, ``schema``, ``problem`` and ``name_map``, an ``n x 3`` cell
    ``{kind, matlab_name, filters_json_name}`` of every name :func:`matlab_name` changed.
    Coefficient lists become double matrices (``sos`` n x 6, ``A`` n x n...), so
    ``candidates.dual_stage_rdob.vcm_notches.sos`` reads as in filters.json.

    Each block also holds ``SOSMatrix`` (n x 6) and ``ScaleValues`` ((n + 1) x 1), what
    ``dsp.BiquadFilter('SOSMatrix', ..., 'ScaleValues', ...)`` takes
    (:func:`biquad_filter_arrays`; its ``delay_samples`` comes on top); an RDOB Q block,
    kept by its structure, holds them for its all-pole parts as ``q_den_SOSMatrix``,
    ``q_den_ScaleValues`` (and ``h_den_*``). A block
    :func:`design.fixed_point.firmware_blocks` refuses has neither.
    """
    fw, _ = firmware_blocks(filters_doc, strict=False)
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
            if name in fw.get(cand, {}):
                value.update(_biquad_fields(fw[cand][name]))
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

_C_TYPES = {"q15": "int16_t", "q31": "int32_t"}


def _c_ident(*parts: str) -> str:
    out = re.sub(r"[^A-Za-z0-9_]", "_", "_".join(("ds",) + parts))
    return re.sub("_+", "_", out)


def _c_double(x: float) -> str:
    x = float(x)
    if not np.isfinite(x):
        raise FirmwareError(f"cannot write the non-finite coefficient {x} to C")
    s = repr(x)
    return s if any(c in s for c in ".en") else s + ".0"


def _c_float(x: float) -> str:
    """A float32 literal that reads back as the same float32."""
    x32 = np.float32(x) + np.float32(0.0)  # -0.0 written as 0
    if not np.isfinite(x32):
        raise FirmwareError(f"cannot write the coefficient {x} as a float32")
    return np.format_float_scientific(x32, unique=True, trim="0") + "f"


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


def _int_array(ctype: str, ident: str, values, bits: int, per_line: int) -> str:
    return f"static const {ctype} {ident}[{len(values)}] = {_flat(values, lambda v: _c_int(v, bits), per_line)};"


def fir_coefficients(fx: FixedPoint, fmt: str) -> np.ndarray:
    """``pCoeffs`` of ``arm_fir_q15`` / ``arm_fir_q31``: the taps' integers time reversed
    (``{b[n-1], ..., b[0]}``); for q15 a zero is put in front until the count is even
    and at least 4 (``arm_fir_init_q15``'s condition: a leading zero is a trailing tap
    ``b[n] = 0``)."""
    rev = np.asarray(fx.q, np.int64)[::-1]
    if fmt == "q15":
        pad = max(4 - rev.size, rev.size % 2)
        rev = np.concatenate([np.zeros(pad, np.int64), rev])
    return rev


def _emit_scale(lines: list[str], ident: str, fmt: str, fx: FixedPoint) -> None:
    """``arm_scale_q15`` / ``_q31``'s ``(scaleFract, shift)`` for one scalar."""
    bits = FIXED_POINT_BITS[fmt]  # type: ignore[index]
    # arm_scale_q15 shifts right by 15 - shift, arm_scale_q31 by -(shift + 1): within 0..31
    low, high = (-16, 15) if fmt == "q15" else (-32, 30)
    if not low <= fx.shift <= high:
        lines.append(f"/*   WARNING: shift {fx.shift} is outside arm_scale_{fmt}'s {low}..{high}: "
                     "apply this scale in two steps. */")
    lines.append(f"static const {_C_TYPES[fmt]} {ident}_scale_fract = {_c_int(int(fx.q), bits)};")
    lines.append(f"static const int8_t {ident}_scale_shift = {fx.shift};")


def _emit_df1(lines: list[str], ident: str, fmt: str, stages) -> None:
    macro = ident.upper()
    n = len(stages.index)
    bits = stages.frac_bits
    lines.append(f"#define {macro}_NUM_STAGES {n}")
    lines.append(f"#define {macro}_POST_SHIFT {stages.post_shift}")
    lines.append(_int_array(_C_TYPES[fmt], f"{ident}_coeffs", stages.coeffs, bits, 6 if fmt == "q15" else 5))


def _emit_sections(lines: list[str], ident: str, blk: SosBlock) -> None:
    n = len(blk.sections)
    macro = ident.upper()
    lines.append(f"#define {macro}_SECTIONS {n}")
    lines.append(f"#define {macro}_DELAY_SAMPLES {blk.delay_samples}")
    lines.append(f"static const double {ident}_gain = {_c_double(blk.gain)};")
    lines.append(f"static const double {ident}_sos[{n}][5] = {_rows(blk.sections, _c_double)};")
    f32 = blk.f32_stages().ravel()
    lines.append("/*   CMSIS f32, gain in the first stage: arm_biquad_casd_df1_inst_f32 and")
    lines.append("     arm_biquad_cascade_df2T_instance_f32 (the same {b0, b1, b2, a1, a2}). */")
    for kind in ("df1", "df2T"):
        lines.append(f"static const float {ident}_{kind}_f32_coeffs[{f32.size}] = {_flat(f32, _c_float, 5)};")
    for fmt in FIXED_POINT_BITS:
        plain = blk.fixed(fmt, "df1")  # type: ignore[arg-type]
        lines.append(f"/*   CMSIS {fmt}, every section direct form I: arm_scale_{fmt}, then "
                     f"arm_biquad_casd_df1_inst_{fmt}. */")
        _emit_scale(lines, f"{ident}_{fmt}", fmt, plain.scale)
        _emit_df1(lines, f"{ident}_df1_{fmt}", fmt, plain.df1)
    if not blk.near_one:
        return
    lines.append(f"/*   Sections {list(blk.near_one)} have a root near z = 1: in {', '.join(FIXED_POINT_BITS)} "
                 f"they are realised as delta")
    lines.append("     sections (ds_delta_*_step), the others as CMSIS stages (*_rest_df1_*): the form")
    lines.append("     result.json's q15 / q31 figures are of. Scale as above, then the rest, then the delta"
                 " sections. */")
    lines.append(f"#define {macro}_DELTA_SECTIONS {len(blk.near_one)}")
    for fmt, bits in FIXED_POINT_BITS.items():
        fx = blk.fixed(fmt, "delta")
        if fx.df1.index:
            _emit_df1(lines, f"{ident}_rest_df1_{fmt}", fmt, fx.df1)
        lines.append(_int_array(_C_TYPES[fmt], f"{ident}_delta_{fmt}_coeffs", fx.delta.coeffs.ravel(), bits, 5))
        lines.append(f"static const int8_t {ident}_delta_{fmt}_shifts[{fx.delta.shifts.size}] = "
                     f"{_flat(fx.delta.shifts.ravel(), str, 5)};")


def _emit_taps(lines: list[str], ident: str, taps: np.ndarray) -> None:
    n = len(taps)
    lines.append(f"#define {ident.upper()}_TAPS {n}")
    lines.append(f"static const double {ident}_taps[{n}] = {_flat(taps, _c_double, 4)};")
    lines.append(f"/*   CMSIS arm_fir_instance_q15 / _q31 / _f32: pCoeffs time reversed; the q15 array has "
                 f"leading zeros to an even count >= 4; the output of arm_fir_qf times 2^{ident}_taps_shift_qf. */")
    rev32 = np.asarray(taps, float)[::-1]
    lines.append(f"static const float {ident}_fir_f32_coeffs[{n}] = {_flat(rev32, _c_float, 4)};")
    for fmt, bits in FIXED_POINT_BITS.items():
        fx = fixed_point(taps, bits)
        lines.append(_int_array(_C_TYPES[fmt], f"{ident}_fir_{fmt}_coeffs", fir_coefficients(fx, fmt), bits, 8))
        lines.append(f"static const int8_t {ident}_taps_shift_{fmt} = {fx.shift};")
        # the integers' own gain bound: arm_fir's output can reach sum|q| 2^-f of full scale
        lines.append(f"/*   {fmt}: sum|coeffs| * 2^-{bits} = {float(np.sum(np.abs(fx.q))) * 2.0**-bits:.4g} "
                     f"(arm_fir_{fmt}'s gain bound before the 2^shift). */")


def _emit_scalar(lines: list[str], ident: str, value: float) -> None:
    lines.append(f"static const double {ident} = {_c_double(value)};")
    for fmt, bits in FIXED_POINT_BITS.items():
        _emit_scale(lines, f"{ident}_{fmt}", fmt, fixed_point(value, bits))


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
        " * n_q: FIR taps (*_q_taps, *_q_fir_*) over a delay line; d_q: all-pole sections (*_q_den_*);",
        f" * {h_note}. alpha^N and 1 - alpha^N: each its own constant (arm_scale pairs).",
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
    if blk.h_taps is not None and blk.h_den is not None:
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
 * Each block X of candidate C is  gain * z^-DS_C_X_DELAY_SAMPLES * prod_i H_i(z),  sections
 *     H_i(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),
 * each numerator scaled to max|b| = 1 and its scale moved into the gain. Sections are not
 * scaled for internal headroom: a fixed-point implementation chooses its own signal scaling.
 *
 * double (scipy's and MATLAB's sign, a0 = 1):  ds_C_X_gain, ds_C_X_sos[i] = {{b0, b1, b2, a1, a2}},
 *     y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2].
 *
 * CMSIS-DSP (arm_math.h; q15_t = int16_t, q31_t = int32_t, float32_t = float). CMSIS's sign:
 *     y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] + a1 y[n-1] + a2 y[n-2],
 * i.e. its a1, a2 are the NEGATIVES of the double arrays' a1, a2.
 *   ds_C_X_df1_q15_coeffs  pCoeffs of arm_biquad_casd_df1_inst_q15, {{b0, 0, b1, b2, a1, a2}} per stage,
 *                          with DS_C_X_DF1_Q15_POST_SHIFT (postShift) and DS_C_X_DF1_Q15_NUM_STAGES:
 *       arm_biquad_cascade_df1_init_q15(&S, DS_C_X_DF1_Q15_NUM_STAGES, ds_C_X_df1_q15_coeffs,
 *                                       state_q15 /[4 * stages]/, DS_C_X_DF1_Q15_POST_SHIFT);
 *   ds_C_X_df1_q31_coeffs  pCoeffs of arm_biquad_casd_df1_inst_q31, {{b0, b1, b2, a1, a2}} per stage,
 *                          with DS_C_X_DF1_Q31_POST_SHIFT;
 *   ds_C_X_df1_f32_coeffs, ds_C_X_df2T_f32_coeffs  pCoeffs of arm_biquad_casd_df1_inst_f32 and of
 *                          arm_biquad_cascade_df2T_instance_f32, {{b0, b1, b2, a1, a2}}, gain in stage 0.
 *   A fixed-point coefficient is c = coeff * 2^(postShift - f) (f = 15 or 31), rounded to nearest,
 *   ties away from zero; postShift is the least >= 0 that holds every coefficient of the block.
 *   The gain, applied first in fixed point, is arm_scale_q15(src, ds_C_X_q15_scale_fract,
 *   ds_C_X_q15_scale_shift, dst, n) (value fract * 2^(shift - 15); q31 likewise, 2^(shift - 31)).
 *   ds_biquad_df1_q15_step / _q31_step below compute, sample by sample, exactly the bits of
 *   arm_biquad_cascade_df1_q15 / _q31 (the generic C and Cortex-M DSP-extension paths;
 *   the Helium paths round differently), ds_scale_q15 / _q31 those of arm_scale.
 *
 * Delta sections. In direct form, Q15 cannot hold a root close to z = 1: the coefficients'
 * step (2^-14) moves a root pair at a distance d from 1 by about 0.008, so a pair with d
 * below that (the VCM controller's zero pair near 8 Hz) lands on z = 1. A block with such
 * sections (DS_C_X_DELTA_SECTIONS defined) also has them as delta sections: with s = z - 1,
 *     H = (g2 s^2 + g1 s + g0) / (s^2 + beta1 s + beta0),  beta1 = 2 + a1,  beta0 = 1 + a1 + a2,
 *     g2 = b0,  g1 = 2 b0 + b1,  g0 = b0 + b1 + b2   (double arrays' sign),
 * stored as ds_C_X_delta_qf_coeffs {{beta1, beta0, g2, g1, g0}} per section, each coefficient with
 * its own shift in ds_C_X_delta_qf_shifts (c = coeff * 2^(shift - f)): near z = 1 these
 * numbers are small and keep their relative precision. The other sections of the block are
 * the CMSIS stages ds_C_X_rest_df1_qf_coeffs. ds_delta_q15_step / _q31_step run them:
 *     e = x - beta1 w1 - beta0 w2,   y = g2 e + g1 w1 + g0 w2,   w2 += w1,   w1 += e,
 * each product rounded {guard} bits below the signal LSB, each sum rounded (half up) to the
 * LSB; Q15: x, y int16 and e, w1, w2 int32 (16 bits of headroom), Q31: all int32.
 *
 * The reference steps assume an arithmetic right shift of negative values (as gcc, clang and
 * the usual DSP compilers do). The RDOB Q filters (blocks *_rdob_q) are given by their
 * structure, not as sections; see their comment. The effect of Q15 / Q31 coefficients on each
 * filter, on |S|, on the margins and on the simulated closed loops is in result.json under
 * "quantisation".
 */
"""

_STEPS = """\
/* Reference steps. CMSIS state layout: per stage {x[n-1], x[n-2], y[n-1], y[n-2]}. */
static inline double ds_sos_step_f64(const double c[5], double s[4], double x)
{
    double y = c[0] * x + c[1] * s[0] + c[2] * s[1] - c[3] * s[2] - c[4] * s[3];
    s[1] = s[0];
    s[0] = x;
    s[3] = s[2];
    s[2] = y;
    return y;
}

/* One sample of arm_biquad_cascade_df1_q15: coeffs {b0, 0, b1, b2, a1, a2} per stage. */
static inline int16_t ds_biquad_df1_q15_step(const int16_t *coeffs, int stages, int post_shift,
                                             int16_t *state, int16_t x)
{
    for (int k = 0; k < stages; k++, coeffs += 6, state += 4) {
        int64_t acc = (int64_t)((int32_t)coeffs[0] * x) + (int32_t)coeffs[2] * state[0]
                    + (int32_t)coeffs[3] * state[1] + (int32_t)coeffs[4] * state[2]
                    + (int32_t)coeffs[5] * state[3];
        int64_t y = acc >> (15 - post_shift);
        int16_t out = (int16_t)(y > INT16_MAX ? INT16_MAX : (y < INT16_MIN ? INT16_MIN : y));
        state[1] = state[0];
        state[0] = x;
        state[3] = state[2];
        state[2] = out;
        x = out;
    }
    return x;
}

/* One sample of arm_biquad_cascade_df1_q31: coeffs {b0, b1, b2, a1, a2} per stage; no
 * saturation (the output wraps, as CMSIS's does). */
static inline int32_t ds_biquad_df1_q31_step(const int32_t *coeffs, int stages, int post_shift,
                                             int32_t *state, int32_t x)
{
    for (int k = 0; k < stages; k++, coeffs += 5, state += 4) {
        int64_t acc = (int64_t)coeffs[0] * x + (int64_t)coeffs[1] * state[0]
                    + (int64_t)coeffs[2] * state[1] + (int64_t)coeffs[3] * state[2]
                    + (int64_t)coeffs[4] * state[3];
        int32_t out = (int32_t)(uint32_t)(uint64_t)(acc >> (31 - post_shift));
        state[1] = state[0];
        state[0] = x;
        state[3] = state[2];
        state[2] = out;
        x = out;
    }
    return x;
}

/* arm_scale_q15 / arm_scale_q31 on one sample. */
static inline int16_t ds_scale_q15(int16_t x, int16_t scale_fract, int8_t shift)
{
    int32_t y = ((int32_t)x * scale_fract) >> (15 - shift);
    return (int16_t)(y > INT16_MAX ? INT16_MAX : (y < INT16_MIN ? INT16_MIN : y));
}

static inline int32_t ds_scale_q31(int32_t x, int32_t scale_fract, int8_t shift)
{
    int32_t t = (int32_t)(((int64_t)x * scale_fract) >> 32);
    int k = shift + 1;
    if (k < 0)
        return t >> -k;
    int64_t y = (int64_t)t * ((int64_t)1 << k);
    return (int32_t)(y > INT32_MAX ? INT32_MAX : (y < INT32_MIN ? INT32_MIN : y));
}

#define DS_DELTA_GUARD_BITS {guard}

/* q 2^(shift - f) v, DS_DELTA_GUARD_BITS below the LSB of v, rounded half up. */
static inline int64_t ds_delta_term(int64_t q, int shift, int64_t v, int f)
{
    int k = f - shift - DS_DELTA_GUARD_BITS;
    int64_t p = q * v;
    return k <= 0 ? p * ((int64_t)1 << -k) : (p + ((int64_t)1 << (k - 1))) >> k;
}

static inline int64_t ds_sat(int64_t v, int64_t lo, int64_t hi)
{
    return v > hi ? hi : (v < lo ? lo : v);
}

/* One sample of the delta sections: coeffs {beta1, beta0, g2, g1, g0} per section, their
 * shifts alike; state {w1, w2} per section. */
static inline int64_t ds_delta_step(const int32_t *coeffs, const int8_t *shifts, int sections,
                                    int32_t *state, int64_t x, int f, int64_t lo, int64_t hi)
{
    const int64_t half = (int64_t)1 << (DS_DELTA_GUARD_BITS - 1);
    for (int k = 0; k < sections; k++, coeffs += 5, shifts += 5, state += 2) {
        int64_t w1 = state[0], w2 = state[1];
        int64_t acc = x * ((int64_t)1 << DS_DELTA_GUARD_BITS) - ds_delta_term(coeffs[0], shifts[0], w1, f)
                    - ds_delta_term(coeffs[1], shifts[1], w2, f);
        int64_t e = ds_sat((acc + half) >> DS_DELTA_GUARD_BITS, INT32_MIN, INT32_MAX);
        acc = ds_delta_term(coeffs[2], shifts[2], e, f) + ds_delta_term(coeffs[3], shifts[3], w1, f)
            + ds_delta_term(coeffs[4], shifts[4], w2, f);
        x = ds_sat((acc + half) >> DS_DELTA_GUARD_BITS, lo, hi);
        state[1] = (int32_t)ds_sat(w2 + w1, INT32_MIN, INT32_MAX);
        state[0] = (int32_t)ds_sat(w1 + e, INT32_MIN, INT32_MAX);
    }
    return x;
}

static inline int16_t ds_delta_q15_step(const int16_t *coeffs, const int8_t *shifts, int sections,
                                        int32_t *state, int16_t x)
{
    int32_t c[5];
    for (int k = 0; k < sections; k++, coeffs += 5, shifts += 5, state += 2) {
        for (int i = 0; i < 5; i++)
            c[i] = coeffs[i];
        x = (int16_t)ds_delta_step(c, shifts, 1, state, x, 15, INT16_MIN, INT16_MAX);
    }
    return x;
}

static inline int32_t ds_delta_q31_step(const int32_t *coeffs, const int8_t *shifts, int sections,
                                        int32_t *state, int32_t x)
{
    return (int32_t)ds_delta_step(coeffs, shifts, sections, state, x, 31, INT32_MIN, INT32_MAX);
}
"""


def c_header(filters_doc: dict, *, problem: str | None = None) -> str:
    """``filters.h``: a C99 header with every block of filters.json (layouts in its
    comment, forms in :mod:`design.fixed_point`). Deterministic: the same document gives
    the same text.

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
            guard=DELTA_GUARD_BITS,
        ),
        f"#ifndef {guard}",
        f"#define {guard}",
        "",
        "#include <stdint.h>",
        "",
        f"#define DS_SAMPLE_TIME_S {_c_double(filters_doc['sample_time_s'])}",
        "",
        _STEPS.replace("{guard}", str(DELTA_GUARD_BITS)),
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
            ref = doc_response(src, f)
            for fmt in FIXED_POINT_BITS:
                for form in FORMS:
                    e = response_errors(blk, src, f, fmt, form, reference=ref)  # type: ignore[arg-type]
                    lines.append(
                        f"/*   {fmt} {form:5s}: max|H_q/H - 1| = {e['max_rel_response_error']:.3g} "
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
