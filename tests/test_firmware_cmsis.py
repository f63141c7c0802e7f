"""filters.h's CMSIS-DSP layouts run through CMSIS-DSP itself (the ``cmsisdsp`` package,
which compiles its C), bit for bit against the project's reference steps
(design/cmsis.py), for every block of every bundled problem; and what issue 15 asks of
the fixed-point analysis on every bundled problem (result.json ``quantisation``).

The problems run once per session in the reduced configuration of
tests/regression_config.py (tests/conftest.py ``reduced_runs``, shared with
tests/test_regression.py); their filters.json are the exported blocks.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal as sig

from dualservo.design import cmsis
from dualservo.design.fixed_point import FIXED_POINT_BITS, Df1Stages, RdobBlock, SosBlock, firmware_blocks, fixed_point
from dualservo.firmware import fir_coefficients
from dualservo.validation.quantised_loops import COST_LIMITS_PCT
from tests.regression_config import problem_paths

dsp = pytest.importorskip("cmsisdsp", reason="cmsisdsp (the test extras) runs CMSIS-DSP's own C")

N = 256  # samples of each test signal


def _signal(bits: int, seed: int) -> np.ndarray:
    """An impulse then zero-mean noise at 1/16 of full scale, as int16 / int32."""
    rng = np.random.default_rng(seed)
    x = np.clip(np.round(rng.normal(0, 2.0 ** (bits - 4), N)), -(2.0**bits), 2.0**bits - 1)
    x[0] = 2.0 ** (bits - 2)
    return x.astype(np.int16 if bits == 15 else np.int32)


def _cmsis_df1(stages: Df1Stages, x: np.ndarray) -> np.ndarray:
    n = len(stages.index)
    if stages.frac_bits == 15:
        s = dsp.arm_biquad_casd_df1_inst_q15()
        dsp.arm_biquad_cascade_df1_init_q15(s, n, stages.coeffs.astype(np.int16), np.zeros(4 * n, np.int16),
                                            stages.post_shift)
        return dsp.arm_biquad_cascade_df1_q15(s, x)
    s = dsp.arm_biquad_casd_df1_inst_q31()
    dsp.arm_biquad_cascade_df1_init_q31(s, n, stages.coeffs.astype(np.int32), np.zeros(4 * n, np.int32),
                                        stages.post_shift)
    return dsp.arm_biquad_cascade_df1_q31(s, x)


def _reference_df1(stages: Df1Stages, x: np.ndarray) -> np.ndarray:
    step = cmsis.biquad_df1_q15 if stages.frac_bits == 15 else cmsis.biquad_df1_q31
    return step(stages.coeffs, stages.post_shift, x)


def _cmsis_fir(coeffs: np.ndarray, fmt: str, x: np.ndarray) -> np.ndarray:
    t = {"q15": np.int16, "q31": np.int32, "f32": np.float32}[fmt]
    s = getattr(dsp, f"arm_fir_instance_{fmt}")()
    getattr(dsp, f"arm_fir_init_{fmt}")(s, coeffs.size, coeffs.astype(t), np.zeros(coeffs.size + x.size - 1, t))
    return getattr(dsp, f"arm_fir_{fmt}")(s, x)


def _f32(kind: str, coeffs: np.ndarray, x: np.ndarray) -> np.ndarray:
    n = coeffs.size // 5
    if kind == "df1":
        s = dsp.arm_biquad_casd_df1_inst_f32()
        dsp.arm_biquad_cascade_df1_init_f32(s, n, coeffs, np.zeros(4 * n, np.float32))
        return dsp.arm_biquad_cascade_df1_f32(s, x)
    s = dsp.arm_biquad_cascade_df2T_instance_f32()
    dsp.arm_biquad_cascade_df2T_init_f32(s, n, coeffs, np.zeros(2 * n, np.float32))
    return dsp.arm_biquad_cascade_df2T_f32(s, x)


def _distinct_blocks(doc: dict) -> dict[str, SosBlock | RdobBlock]:
    """Every block of every candidate, once per content (candidates share most)."""
    fw, refused = firmware_blocks(doc, strict=False)
    assert not refused, f"blocks not exported: {refused}"
    out: dict[str, SosBlock | RdobBlock] = {}
    for cand, blocks in fw.items():
        for name, blk in blocks.items():
            key = json.dumps(doc["candidates"][cand][name], sort_keys=True)
            out.setdefault(key, blk)
    return {f"{b.name}#{i}": b for i, b in enumerate(out.values())}


def _sections_of(blocks: dict[str, SosBlock | RdobBlock]) -> dict[str, SosBlock]:
    out = {}
    for label, blk in blocks.items():
        if isinstance(blk, SosBlock):
            out[label] = blk
        else:
            out.update({f"{label}.{d.name}": d for d in blk.dens})
    return out


@pytest.fixture(scope="module", params=problem_paths(), ids=lambda p: p.stem)
def problem(request, reduced_runs):
    """``(stem, filters.json, result.json)`` of one bundled problem, reduced."""
    outcome, out = reduced_runs(request.param)
    assert outcome.status in (0, 1), outcome.errors
    return (request.param.stem, json.loads((out / "filters.json").read_text()),
            json.loads((out / "result.json").read_text()))


def test_cmsis_biquads_bit_exact_on_every_block(problem):
    """arm_biquad_cascade_df1_q15 / _q31 and arm_scale_q15 / _q31 with filters.h's
    coefficients give, to the bit, what design.cmsis's reference steps give: every
    section block (RDOB all-pole parts included), as every section in DF1 and as the
    DF1 rest of the delta form."""
    stem, doc, _ = problem
    checked = 0
    for label, blk in _sections_of(_distinct_blocks(doc)).items():
        for fmt, bits in FIXED_POINT_BITS.items():
            x = _signal(bits, checked)
            for form in ("df1", "delta"):
                fx = blk.fixed(fmt, form)
                if not fx.df1.index:
                    continue
                got, want = _cmsis_df1(fx.df1, x), _reference_df1(fx.df1, x)
                bad = np.flatnonzero(got != want)
                assert not bad.size, (f"{stem} {label} {fmt} {form}: CMSIS and the reference step differ at "
                                      f"{bad.size} samples, first n={bad[0]}: {got[bad[0]]} vs {want[bad[0]]}")
                checked += 1
            scale = blk.fixed(fmt).scale
            if fmt == "q15" and scale.shift > 15:
                # a gain of 2^15 or more (the IEEJ drive's P_m_hat = K_m z^-1, K_m = 1.9e7 track
                # per m of PZT command) has no arm_scale_q15 form; the reference refuses it too
                assert abs(blk.gain) >= 2.0 ** 15, f"{stem} {label}: shift {scale.shift} for a gain {blk.gain}"
                with pytest.raises(ValueError, match="shift <= 15"):
                    cmsis.scale_q15(x, int(scale.q), int(scale.shift))
                continue
            if fmt == "q15":
                got = dsp.arm_scale_q15(x, int(scale.q), int(scale.shift))
                want = cmsis.scale_q15(x, int(scale.q), int(scale.shift))
            else:
                got = dsp.arm_scale_q31(x, int(scale.q), int(scale.shift))
                want = cmsis.scale_q31(x, int(scale.q), int(scale.shift))
            assert np.array_equal(got, want), f"{stem} {label} {fmt}: arm_scale differs from the reference"
    assert checked > 0


def test_cmsis_fir_bit_exact_on_every_rdob(problem):
    """arm_fir_q15 / _q31 with the RDOB taps as filters.h stores them (time reversed)
    give the reference's bits; arm_fir_f32 the reference's to float rounding."""
    stem, doc, _ = problem
    for label, blk in _distinct_blocks(doc).items():
        if not isinstance(blk, RdobBlock):
            continue
        for which in ("q", "h"):
            taps = blk.q_taps if which == "q" else blk.h_taps
            if taps is None:
                continue
            for fmt, bits in FIXED_POINT_BITS.items():
                coeffs = fir_coefficients(fixed_point(taps, bits), fmt)
                x = _signal(bits, 7)
                got = _cmsis_fir(coeffs, fmt, x)
                want = cmsis.fir_q15(coeffs, x) if fmt == "q15" else cmsis.fir_q31(coeffs, x)
                assert np.array_equal(got, want), f"{stem} {label} {which} taps {fmt}: arm_fir differs"
            xf = (_signal(15, 3) / 2.0**15).astype(np.float32)
            rev = np.asarray(taps, np.float32)[::-1].copy()
            got, want = _cmsis_fir(rev, "f32", xf), cmsis.fir_f32(rev, xf)
            err = np.max(np.abs(got - want)) / np.max(np.abs(want))
            assert err < 1e-5, f"{stem} {label} {which} taps f32: {err:.2e} from the reference"


def test_cmsis_f32_layouts_on_every_block(problem):
    """arm_biquad_cascade_df1_f32 and _df2T_f32 with filters.h's f32 coefficients agree
    with the single-precision reference steps to float rounding (CMSIS is built with
    -ffast-math), and both with scipy's sosfilt of the double sections: the layout and
    CMSIS's sign of a1, a2 are right."""
    stem, doc, _ = problem
    x = (_signal(15, 11) / 2.0**15).astype(np.float32)
    for label, blk in _sections_of(_distinct_blocks(doc)).items():
        coeffs = blk.f32_stages().ravel()
        sos = np.column_stack([blk.sections[:, :3], np.ones(len(blk.sections)), blk.sections[:, 3:]])
        exact = blk.gain * sig.sosfilt(sos, x.astype(float))
        scale = max(np.max(np.abs(exact)), 1e-30)
        for kind, reference in (("df1", cmsis.biquad_df1_f32), ("df2T", cmsis.biquad_df2t_f32)):
            got, want = _f32(kind, coeffs, x), reference(coeffs, x)
            assert np.max(np.abs(got - want)) / scale < 1e-4, f"{stem} {label} {kind} f32: CMSIS vs reference"
            assert np.max(np.abs(want - exact)) / scale < 1e-3, f"{stem} {label} {kind} f32 vs sosfilt (double)"


def test_q15_keeps_low_frequency_sensitivity_and_stability(problem):
    """Issue 15: in Q15 (filters.h's recommended form) |S| at 1 Hz moves by less than
    0.1 dB on every case and the closed loop stays stable on every case, for every
    candidate of every bundled problem; Q31 likewise."""
    stem, _, result = problem
    q = result["quantisation"]
    stable = {c["name"]: c["closed_loop_stable"] for c in result["candidates"]}
    for cand, res in q["candidates"].items():
        for fmt in ("q15", "q31"):
            e = res[fmt]
            assert e["sensitivity_change_at_1hz_db_all_plants"] < 0.1, (
                f"{stem} {cand} {fmt}: |S| at 1 Hz moves by {e['sensitivity_change_at_1hz_db_all_plants']:.3g} dB")
            if stable[cand]:
                assert e["stability_kept_all_plants"], (
                    f"{stem} {cand} {fmt}: stability not kept (Rouche bound "
                    f"{e['characteristic_change_bound_all_plants']:.3g}, at DC {e['characteristic_change_at_dc']:.3g}, "
                    f"unstable sections {e['unstable_sections']})")


def test_quantised_closed_loops_cost_within_limits_or_named(problem):
    """Issue 15: the PES 3 sigma cost of Q31 < 0.1 % and of Q15 < 1 % for every
    candidate, or the block that breaks it named; the costs in result.json."""
    stem, _, result = problem
    q = result["quantisation"]
    if "closed_loop" not in q:
        assert "closed_loop_note" in q, f"{stem}: neither closed_loop nor its note"
        return
    cl = q["closed_loop"]
    assert set(cl["pes_3sigma_cost_pct"]) == {"q15", "q31"}
    for cand, res in cl["candidates"].items():
        for fmt, limit in COST_LIMITS_PCT.items():
            e = res[fmt]
            if not e["within_limit"]:
                assert e.get("breaking_block"), f"{stem} {cand} {fmt}: over {limit} % and no block named"
            else:
                assert e["pes_3sigma_cost_pct"] < limit
