"""Filters as sections and in fixed point (design/fixed_point.py), their export to
filters.mat and filters.h (dualservo/firmware.py) and the effect of quantised
coefficients (validation/quantisation.py), on the seed design
(problems/seed_reproduction.toml)."""

import io
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.signal as sig

from dualservo.design import cmsis
from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    FirmwareError,
    RdobBlock,
    SosBlock,
    _to_delta,
    doc_response,
    firmware_blocks,
    fixed_point,
    unstable_sections,
)
from dualservo.design.loop import sensitivity
from dualservo.design.lti import db
from dualservo.export import filters_document
from dualservo.firmware import c_header, mat_bytes, matlab_name
from dualservo.validation.quantisation import _Grid, _plant_responses, _Quantised, quantisation_effects

ROOT = Path(__file__).resolve().parents[1]
CAND = "dual_stage_rdob"


@pytest.fixture(scope="module")
def doc(built):
    return filters_document(built)


@pytest.fixture(scope="module")
def blocks(doc):
    return firmware_blocks(doc)[0]


@pytest.fixture(scope="module")
def effects(built, doc):
    return quantisation_effects(
        built.candidates,
        doc,
        vcm_plant=built.vcm_plant,
        pzt_plant=built.pzt_plant,
        cases=built.cases,
        dt=built.dt,
        period=built.problem.timing.sectors,
        baseline=built.baseline_name,
    )


# --------------------------------------------------------------------------- sections


def test_sections_reproduce_every_block(doc, blocks):
    f = np.linspace(1.0, 0.5 / doc["sample_time_s"], 3001)
    for name, blk in blocks[CAND].items():
        ref = doc_response(doc["candidates"][CAND][name], f)
        got = blk.response(f, doc["sample_time_s"])
        err = np.max(np.abs(got - ref)) / np.max(np.abs(ref))
        assert err < 1e-8, f"{name}: double-precision sections off by {err:.2e} (relative)"


def test_rdob_q_is_exported_by_structure(doc, blocks):
    q = blocks[CAND]["vcm_rdob_q"]
    st = doc["candidates"][CAND]["vcm_rdob_q"]["structure"]
    assert isinstance(q, RdobBlock)
    assert (q.period, q.rel_degree, q.alpha) == (
        st["period_samples"],
        st["rel_degree"],
        st["alpha"],
    )
    # D_q = N - advance, D_h = N - m - advance (design/rdob.py RdobQ.implementation)
    assert (q.delay_q, q.delay_h) == (220 - 24, 220 - 1 - 24)
    assert q.q_taps.size == 49


def test_a_structure_that_does_not_match_its_tf_is_refused(doc):
    bad = {**doc, "candidates": {CAND: {"vcm_rdob_q": dict(doc["candidates"][CAND]["vcm_rdob_q"])}}}
    bad["candidates"][CAND]["vcm_rdob_q"]["structure"] = {
        **bad["candidates"][CAND]["vcm_rdob_q"]["structure"],
        "alpha": 0.99,
    }
    with pytest.raises(FirmwareError, match="vcm_rdob_q"):
        firmware_blocks(bad)
    assert "NOT EXPORTED" in c_header(bad, problem="bad")


def test_fixed_point_within_half_a_step_of_the_double(blocks):
    """CMSIS DF1 stages: every coefficient within half a step 2^(postShift - f) of the
    double (CMSIS's sign of a1, a2), postShift 1 for stable sections with max|b| = 1;
    delta sections: each coefficient within half a step of its own shift."""
    for fmt, bits in FIXED_POINT_BITS.items():
        for name, blk in blocks[CAND].items():
            for sb in [blk] if isinstance(blk, SosBlock) else blk.dens:
                for form in ("df1", "delta"):
                    fx = sb.fixed(fmt, form)
                    assert abs(fx.gain - sb.gain) <= 2.0 ** (fx.scale.shift - bits) / 2, f"{name} gain, {fmt}"
                    st = fx.df1
                    exact = sb.sections[list(st.index)] * np.array([1, 1, 1, -1, -1])
                    step = 2.0 ** (st.post_shift - bits)
                    err = np.max(np.abs(st.stages * step - exact), initial=0.0)
                    assert err <= step / 2, f"{name} {fmt} {form}: DF1 stages off by {err / step:.3f} steps"
                    assert st.post_shift == (1 if st.index else 0), f"{name}: postShift {st.post_shift}"
                    assert np.max(np.abs(st.coeffs), initial=0) <= 2**bits - 1
                    if fmt == "q15" and st.index:
                        assert np.all(st.coeffs.reshape(-1, 6)[:, 1] == 0), "q15 stages are {b0, 0, b1, b2, a1, a2}"
                    d = fx.delta
                    if d.index:
                        exact = _to_delta(sb.sections[list(d.index)])
                        step = 2.0 ** (d.shifts - bits).astype(float)
                        assert np.all(np.abs(d.coeffs * step - exact) <= step / 2), f"{name} {fmt}: delta coefficients"
                assert sb.fixed(fmt, "df1").delta.index == ()
                assert sb.fixed(fmt, "delta").delta.index == sb.near_one


def test_delta_sections_keep_roots_near_one():
    """The VCM LQG controller's zero pair (radius 0.99864 at 5.7 Hz, the seed design):
    Q15 direct form puts a zero on z = 1 (its numerator's sum rounds to 0), the delta
    section keeps the pair to 1e-4 of its distance from 1."""
    r, theta = 0.998637, 2 * np.pi * 5.7 * 3.7879e-5
    b = np.array([1.0, -2 * r * np.cos(theta), r * r])
    blk = SosBlock("zeros", 1.0, 0, np.array([[*(b / np.max(np.abs(b))), -0.013, 0.0]]), "tf")
    assert blk.near_one == (0,)
    want = np.roots(blk.sections[0, :3])
    for form, worst in (("df1", None), ("delta", 1e-4)):
        got = np.roots(blk.coefficients("q15", form)[1][0, :3])
        if worst is None:
            assert np.min(np.abs(got - 1)) < 1e-9, f"direct form: zeros {got} expected to land on z = 1"
        else:
            rel = np.max(np.abs(np.sort_complex(got) - np.sort_complex(want))) / np.min(np.abs(want - 1))
            assert rel < worst, f"delta form moves the zeros by {rel:.2e} of their distance from 1"
    # leading terms about z = 1: the direct form's numerator gains an order
    assert blk.dc_leading("q15", "df1")[0] == 1 and blk.dc_leading("q15", "delta")[0] == 0


def test_a_high_order_state_space_block_keeps_its_response():
    """A 48-state SISO controller with its poles clustered near z = 1 (radii 0.99-0.9999,
    angles 0.002-0.3 rad: modes below 1.2 kHz at 25 kHz, as a servo controller's), a
    relative degree of one: its sections reproduce the state space to 1e-9 relative, where the
    transfer-function polynomials (scipy's ss2zpk) lose it entirely."""
    rng = np.random.default_rng(12)
    dt, n = 4e-5, 48
    radius, angle = rng.uniform(0.99, 0.9999, n // 2), rng.uniform(0.002, 0.3, n // 2)
    blocks = [r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) for r, a in zip(radius, angle)]
    T = np.linalg.qr(rng.standard_normal((n, n)))[0]
    A = T @ scipy.linalg.block_diag(*blocks) @ T.T
    B, C = rng.standard_normal((n, 1)), rng.standard_normal((1, n))
    block = {"realisation": "ss", "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": [[0.0]],
             "delay_samples": 0, "sample_time_s": dt}
    f = np.linspace(1.0, 0.5 / dt - 1.0, 3000)
    ref = doc_response(block, f)
    fw, refused = firmware_blocks({"sample_time_s": dt, "candidates": {"c": {"k": block}}}, strict=False)
    assert not refused, refused
    got = fw["c"]["k"].response(f, dt)
    assert np.max(np.abs(got - ref)) / np.max(np.abs(ref)) < 1e-9
    z, p, k = sig.ss2zpk(A, B, C, np.zeros((1, 1)))
    poly = k * np.prod(np.exp(2j * np.pi * f * dt)[:, None] - z, axis=1) / np.prod(
        np.exp(2j * np.pi * f * dt)[:, None] - p, axis=1)
    assert np.max(np.abs(poly - ref)) / np.max(np.abs(ref)) > 1e-6, "the polynomial route was expected to fail"


def test_fixed_point_rounds_to_nearest_and_saturates():
    fx = fixed_point(np.array([0.5, -1.0, 1.0 - 2**-16]), 15)
    assert fx.shift == 1 and fx.q.tolist() == [8192, -16384, 16384]
    assert fixed_point(2**-17 * 3, 15).q.item() == 24576  # small values use the full mantissa
    assert fixed_point(1.999999, 15).q.max() <= 2**15 - 1


def test_unstable_sections_are_flagged():
    # poles at radius 0.999995 near 10 Hz: Q15 direct form (postShift 1) rounds a2 to 1, onto
    # the unit circle; the delta section keeps them inside
    r, theta = 0.999995, 2 * np.pi * 10 * 3.7879e-5
    blk = SosBlock(
        "resonator", 1.0, 0, np.array([[1.0, 0.0, 0.0, -2 * r * np.cos(theta), r * r]]), "tf"
    )
    flagged = unstable_sections(blk, "q15", "df1")
    assert flagged and flagged[0]["pole_radius"] < 1 <= flagged[0]["pole_radius_quantised"]
    assert not unstable_sections(blk, "q31", "df1")
    assert not unstable_sections(blk, "q15", "delta")
    assert abs(blk.pole_radii("q15", "delta")[0] - r) < 1e-7


# --------------------------------------------------------------------------- filters.mat


def test_mat_round_trips_with_the_same_blocks_and_coefficients(doc):
    data = mat_bytes(doc, problem="seed_reproduction")
    assert data == mat_bytes(doc, problem="seed_reproduction"), "filters.mat is not deterministic"
    m = scipy.io.loadmat(io.BytesIO(data), simplify_cells=True)
    assert m["sample_time_s"] == doc["sample_time_s"]
    assert m["problem"] == "seed_reproduction"
    for cand, blocks in doc["candidates"].items():
        got = m["candidates"][cand]
        assert set(got) == set(blocks)
        for name, block in blocks.items():
            assert got[name]["realisation"] == block["realisation"]
            assert got[name]["delay_samples"] == block["delay_samples"]
            assert got[name]["sample_time_s"] == block["sample_time_s"]
            for key in ("num", "den", "sos", "A", "B", "C", "D"):
                if key in block:
                    np.testing.assert_array_equal(
                        np.reshape(got[name][key], np.shape(block[key])),
                        np.asarray(block[key], float),
                        err_msg=f"{name}.{key}",
                    )
            if "structure" in block:
                np.testing.assert_array_equal(
                    got[name]["structure"]["q_delayed_num"], block["structure"]["q_delayed_num"]
                )
    assert np.shape(m["candidates"][CAND]["vcm_notches"]["sos"]) == (5, 6)


def test_mat_biquad_filter_arrays_reproduce_every_block(doc, blocks):
    """SOSMatrix / ScaleValues (what dsp.BiquadFilter takes) give each block's filters.json
    response: prod of the sections times the scale values, the delay on top."""
    m = scipy.io.loadmat(io.BytesIO(mat_bytes(doc, problem="seed_reproduction")), simplify_cells=True)
    dt = doc["sample_time_s"]
    f = np.linspace(1.0, 0.5 / dt, 2001)
    for name, blk in blocks[CAND].items():
        got = m["candidates"][CAND][name]
        if isinstance(blk, RdobBlock):
            assert np.atleast_2d(got["q_den_SOSMatrix"]).shape == (len(blk.q_den.sections), 6)
            continue
        sos, scale = np.atleast_2d(got["SOSMatrix"]), np.ravel(got["ScaleValues"])
        assert sos.shape == (len(blk.sections), 6) and scale.size == len(blk.sections) + 1
        assert np.all(sos[:, 3] == 1.0), f"{name}: a0 must be 1"
        _, h = sig.sosfreqz(sos, worN=f, fs=1 / dt)
        h = h * np.prod(scale) * np.exp(-2j * np.pi * f * dt * blk.delay_samples)
        ref = doc_response(doc["candidates"][CAND][name], f)
        err = np.max(np.abs(h - ref)) / np.max(np.abs(ref))
        assert err < 1e-8, f"{name}: SOSMatrix/ScaleValues off the filters.json response by {err:.2e}"


def test_matlab_names_are_identifiers():
    taken: set[str] = set()
    assert matlab_name("vcm_notches", taken) == "vcm_notches"
    assert matlab_name("2nd-stage q", taken) == "x2nd_stage_q"
    assert matlab_name("2nd_stage.q", taken) == "x2nd_stage_q_2"
    assert len(matlab_name("a" * 80)) == 63
    assert re.fullmatch(r"[A-Za-z]\w*", matlab_name("_x"))


# --------------------------------------------------------------------------- filters.h


def _header_array(text: str, ident: str) -> np.ndarray:
    m = re.search(rf"{ident}(?:\[\d+\])+ = \{{(.*?)\}};", text, re.S)
    assert m, f"{ident} not in the header"
    nums = re.findall(
        r"-?\d+(?:\.\d*)?(?:e[-+]?\d+)?", m.group(1).replace("(-2147483647 - 1)", "-2147483648")
    )
    return np.array([float(x) for x in nums])


def test_header_holds_the_python_coefficients(doc, blocks):
    text = c_header(doc, problem="seed_reproduction")
    assert text == c_header(doc, problem="seed_reproduction"), "filters.h is not deterministic"
    assert "#include <stdint.h>" in text and "seed_reproduction" in text
    assert "y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]" in text
    assert "NEGATIVES of the double arrays' a1, a2" in text, "the header must state CMSIS's sign of a1, a2"
    blk = blocks[CAND]["vcm_notches"]
    ident = f"ds_{CAND}_vcm_notches"
    np.testing.assert_array_equal(_header_array(text, ident + "_sos"), blk.sections.ravel())
    # a float literal of the shortest repr reads back as the same float32
    f32 = _header_array(text, ident + "_df1_f32_coeffs").astype(np.float32)
    np.testing.assert_array_equal(f32, blk.f32_stages().ravel())
    for fmt in FIXED_POINT_BITS:
        fx = blk.fixed(fmt, "df1")
        np.testing.assert_array_equal(_header_array(text, f"{ident}_df1_{fmt}_coeffs"), fx.df1.coeffs)
        assert f"#define {ident.upper()}_DF1_{fmt.upper()}_POST_SHIFT {fx.df1.post_shift}" in text
        assert f"{ident}_{fmt}_scale_fract = {fx.scale.q}" in text
    # the VCM controller's zero pair near z = 1: delta sections beside the CMSIS stages
    lqg = blocks[CAND]["vcm_lqg"]
    ident = f"ds_{CAND}_vcm_lqg"
    assert lqg.near_one and f"#define {ident.upper()}_DELTA_SECTIONS {len(lqg.near_one)}" in text
    for fmt in FIXED_POINT_BITS:
        d = lqg.fixed(fmt).delta
        np.testing.assert_array_equal(_header_array(text, f"{ident}_delta_{fmt}_coeffs"), d.coeffs.ravel())
        np.testing.assert_array_equal(_header_array(text, f"{ident}_delta_{fmt}_shifts"), d.shifts.ravel())
    # the RDOB Q keeps its structure: no 245-coefficient polynomial, a 49-tap q filter
    assert f"#define DS_{CAND.upper()}_VCM_RDOB_Q_PERIOD 220" in text
    assert _header_array(text, f"ds_{CAND}_vcm_rdob_q_q_taps").size == 49
    assert _header_array(text, f"ds_{CAND}_vcm_rdob_q_q_fir_q15_coeffs").size == 50  # padded to even


C_PROGRAM = r"""
#include <stdio.h>
#include "filters.h"
#define N 256
#define V(x) ds_dual_stage_rdob_vcm_notches_##x
#define P(x) ds_dual_stage_rdob_pzt_notches_##x
#define L(x) ds_dual_stage_rdob_vcm_lqg_##x
#define LM(x) DS_DUAL_STAGE_RDOB_VCM_LQG_##x
#define PM(x) DS_DUAL_STAGE_RDOB_PZT_NOTCHES_##x
int main(void)
{
    double sf[DS_DUAL_STAGE_RDOB_VCM_NOTCHES_SECTIONS][4] = {{0}};
    int16_t s15[4 * PM(DF1_Q15_NUM_STAGES)] = {0};
    int32_t s31[4 * PM(DF1_Q31_NUM_STAGES)] = {0};
    int32_t d15[2 * LM(DELTA_SECTIONS)] = {0}, d31[2 * LM(DELTA_SECTIONS)] = {0};
    unsigned r = 12345u;
    for (int n = 0; n < N; n++) {
        r = r * 1103515245u + 12345u;
        int v = (int)((r >> 16) & 0x7ff) - 1024;         /* +-1024: 1/32 of Q15 full scale */
        int16_t x15 = (int16_t)(n == 0 ? 8192 : v);
        int32_t x31 = (int32_t)x15 * 65536;
        double y = n == 0 ? 1.0 : 0.0;
        for (int i = 0; i < DS_DUAL_STAGE_RDOB_VCM_NOTCHES_SECTIONS; i++)
            y = ds_sos_step_f64(V(sos)[i], sf[i], y);
        int16_t y15 = ds_biquad_df1_q15_step(P(df1_q15_coeffs), PM(DF1_Q15_NUM_STAGES), PM(DF1_Q15_POST_SHIFT),
                                             s15, x15);
        int32_t y31 = ds_biquad_df1_q31_step(P(df1_q31_coeffs), PM(DF1_Q31_NUM_STAGES), PM(DF1_Q31_POST_SHIFT),
                                             s31, x31);
        int16_t e15 = ds_delta_q15_step(L(delta_q15_coeffs), L(delta_q15_shifts), LM(DELTA_SECTIONS), d15, x15);
        int32_t e31 = ds_delta_q31_step(L(delta_q31_coeffs), L(delta_q31_shifts), LM(DELTA_SECTIONS), d31, x31);
        int16_t g15 = ds_scale_q15(x15, L(q15_scale_fract), L(q15_scale_shift));
        int32_t g31 = ds_scale_q31(x31, L(q31_scale_fract), L(q31_scale_shift));
        printf("%.17g %d %ld %d %ld %d %ld %d %ld\n", y, (int)y15, (long)y31, (int)e15, (long)e31, (int)g15,
               (long)g31, (int)x15, (long)x31);
    }
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_header_compiles_and_its_steps_are_the_reference_steps(doc, blocks, tmp_path):
    """filters.h compiles as strict C99; its f64 step is sosfilt's, and its Q15 / Q31
    DF1, delta and scale steps compute the bits of design/cmsis.py's reference steps
    (which tests/test_firmware_cmsis.py holds to CMSIS-DSP's own C)."""
    (tmp_path / "filters.h").write_text(c_header(doc, problem="seed_reproduction"))
    (tmp_path / "main.c").write_text(C_PROGRAM)
    exe = tmp_path / "main"
    cc = subprocess.run(
        ["gcc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2", str(tmp_path / "main.c"), "-o",
         str(exe)],
        capture_output=True,
        text=True,
    )
    assert cc.returncode == 0, cc.stderr
    out = np.array(
        [line.split() for line in subprocess.run([str(exe)], capture_output=True, text=True, check=True
                                                 ).stdout.splitlines()],
        float,
    )
    impulse = np.zeros(len(out))
    impulse[0] = 1.0

    def sos(sections):
        return np.column_stack([sections[:, :3], np.ones(len(sections)), sections[:, 3:]])

    ref = sig.sosfilt(sos(blocks[CAND]["vcm_notches"].sections), impulse)
    assert np.max(np.abs(out[:, 0] - ref)) < 1e-12, "double SOS differs from sosfilt"
    x15, x31 = out[:, 7].astype(np.int64), out[:, 8].astype(np.int64)
    pzt, lqg = blocks[CAND]["pzt_notches"], blocks[CAND]["vcm_lqg"]
    d15, d31 = lqg.fixed("q15").delta, lqg.fixed("q31").delta
    s15, s31 = lqg.fixed("q15").scale, lqg.fixed("q31").scale
    want = {
        1: cmsis.biquad_df1_q15(pzt.fixed("q15", "df1").df1.coeffs, pzt.fixed("q15", "df1").df1.post_shift, x15),
        2: cmsis.biquad_df1_q31(pzt.fixed("q31", "df1").df1.coeffs, pzt.fixed("q31", "df1").df1.post_shift, x31),
        3: cmsis.delta_q15(d15.coeffs.ravel(), d15.shifts.ravel(), x15),
        4: cmsis.delta_q31(d31.coeffs.ravel(), d31.shifts.ravel(), x31),
        5: cmsis.scale_q15(x15, int(s15.q), s15.shift),
        6: cmsis.scale_q31(x31, int(s31.q), s31.shift),
    }
    for col, ref in want.items():
        bad = np.flatnonzero(out[:, col].astype(np.int64) != ref)
        assert not bad.size, f"column {col}: the C step and the reference differ at n={bad[:5]}"


def test_delta_step_follows_its_coefficients():
    """The integer delta step of the VCM controller's zero-pair section tracks the
    double-precision section with the same (Q15) coefficients to a few LSB of the
    output, on an impulse and a noise input: the integer arithmetic (16 guard bits,
    int32 states) is the delta form, not a different filter."""
    r, theta = 0.998637, 2 * np.pi * 5.7 * 3.7879e-5
    b = np.array([1.0, -2 * r * np.cos(theta), r * r])
    blk = SosBlock("zeros", 1.0, 0, np.array([[*(b / np.max(np.abs(b))), -0.013, 0.0]]), "tf")
    d = blk.fixed("q15").delta
    rng = np.random.default_rng(5)
    x = np.round(rng.normal(0, 2000, 4000)).astype(np.int64)
    x[0] = 16384
    got = cmsis.delta_q15(d.coeffs.ravel(), d.shifts.ravel(), x).astype(float)
    s = blk.coefficients("q15", "delta")[1]
    want = sig.sosfilt(np.column_stack([s[:, :3], np.ones(1), s[:, 3:]]), x.astype(float))
    err = np.max(np.abs(got - want))
    assert err < 4, f"integer delta step off its coefficients' double-precision response by {err:.1f} LSB"


# --------------------------------------------------------------------------- quantisation effects


def _finite(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite(v, f"{path}[{i}]")
    elif isinstance(obj, float):
        assert np.isfinite(obj), f"{path} is {obj}"


def test_quantisation_effects_are_finite_and_q31_is_transparent(effects):
    _finite(effects)
    res = effects["candidates"][CAND]
    q31, q15 = res["q31"], res["q15"]
    assert q31["sensitivity_max_change_db"] < 0.01, q31["sensitivity_max_change_db"]
    assert abs(q31["peak_sensitivity_db"] - res["float"]["peak_sensitivity_db"]) < 1e-3
    for loop, change in q31["margin_changes"].items():
        assert abs(change["gain_margin_db"]) < 1e-4 and abs(change["phase_margin_deg"]) < 1e-3, loop
    assert not q31["unstable_sections"]
    assert all(b["comb_stable"] for b in q15["blocks"].values() if "comb_stable" in b)
    # Q15 direct form cannot hold the VCM LQG controller's zero pair at 5.7 Hz (radius
    # 0.99864): its numerator sums to ~2e-6 at DC, below a Q14 step, so a zero lands on
    # z = 1, cancels the integrator, and the low-frequency |S| moves by 15 dB
    df1 = res["q15_df1"]
    assert df1["blocks"]["vcm_lqg"]["sensitivity_change_at_1hz_db"] > 10.0
    assert df1["sensitivity_max_change_at_hz"] < 20.0
    assert not df1["stability_kept_all_plants"] and df1["characteristic_change_at_dc"] >= 1
    # the delta sections keep it: |S| at 1 Hz within 0.1 dB on every case, stability kept
    assert q15["sensitivity_change_at_1hz_db_all_plants"] < 0.1
    assert q15["stability_kept_all_plants"] and q31["stability_kept_all_plants"]


def test_plant_set_figures_are_exact_where_they_claim(built, doc):
    """On one grid, the plant-set peak of |S_q| (found among the points a bound leaves)
    is the brute-force maximum over every case and frequency, the |S| change at 1 Hz
    likewise, and the Rouche bound lies above the exact max |Phi_q/Phi - 1|."""
    d, dt = built.candidates[CAND], built.dt
    fw, docs = firmware_blocks(doc)[0][CAND], doc["candidates"][CAND]
    f = np.concatenate([[1.0], np.geomspace(1.5, 0.5 / dt, 3000)])
    pv_cases, pm_cases = _plant_responses(built.cases, f, dt)
    grid = _Grid(f, pv_cases[0], pm_cases[0], pv_cases, pm_cases)
    c0 = _Quantised(d, fw, docs, "float", frozenset()).controllers(f)
    for fmt, form in (("q15", "delta"), ("q15", "df1"), ("q31", "df1")):
        cq = _Quantised(d, fw, docs, fmt, frozenset(fw), form).controllers(f)
        got = grid.plant_set(c0).quantised(cq, 0)
        s0 = sensitivity(c0["cv"], pv_cases, c0["cm"], pm_cases, c0["pm_hat"])
        sq = sensitivity(cq["cv"], pv_cases, cq["cm"], pm_cases, cq["pm_hat"])
        assert got["peak_db"] == pytest.approx(float(np.max(db(sq))), abs=1e-9), f"{fmt} {form} peak"
        assert got["low_change_db"] == pytest.approx(float(np.max(np.abs(db(sq[:, 0]) - db(s0[:, 0])))), abs=1e-9)
        phi = np.abs(cq["vcm_comb"] * cq["pzt_comb"] * s0 / (c0["vcm_comb"] * c0["pzt_comb"] * sq) - 1)
        assert got["characteristic_bound"] >= np.max(phi) - 1e-12, f"{fmt} {form}: the bound is below the value"
        if got["characteristic"] is not None:
            assert got["characteristic"] == pytest.approx(float(np.max(phi)), rel=1e-9)



def test_no_quantisation_reproduces_the_design(built, doc, blocks):
    d = built.candidates[CAND]
    f = np.geomspace(1.0, 0.5 / built.dt, 400)
    r = d.responses(f)
    c = _Quantised(
        d, blocks[CAND], doc["candidates"][CAND], "float", frozenset(blocks[CAND])
    ).controllers(f)
    for key in ("cv", "cm", "pm_hat"):
        err = np.max(np.abs(c[key] / r[key] - 1))
        assert err < 1e-6, f"{key}: the double-precision sections change the design by {err:.2e}"


@pytest.mark.parametrize("n0", [10, 30])
def test_rdob_with_its_own_numerator_is_exported_by_structure(built, n0):
    # the convex redesign's Q: h other than q, with a smaller or a larger advance than q's 24
    from dataclasses import replace

    from dualservo.design.filters import zero_phase_lowpass

    d = built.candidates[CAND]
    dob = replace(d.vcm_dob, q_filter=replace(d.vcm_dob.q_filter, h=zero_phase_lowpass(n0)))
    other = replace(built, candidates={CAND: replace(d, vcm_dob=dob)})
    q = firmware_blocks(filters_document(other))[0][CAND]["vcm_rdob_q"]
    assert (q.advance_q, q.advance_h, q.h_taps.size) == (24, n0, 2 * n0 + 1)
    f = np.linspace(1.0, 0.5 / built.dt, 2001)
    err = np.max(np.abs(q.response(f, built.dt) - dob.q_filter.response(f, built.dt)))
    assert err < 1e-9, f"structure differs from RdobQ.response by {err:.2e}"


def test_the_analysis_asks_for_ordinary_pages_and_gives_numpy_its_setting_back():
    from numpy._core.multiarray import _set_madvise_hugepage

    from dualservo.validation.quantisation import _small_pages

    before = _set_madvise_hugepage(True)
    try:
        with pytest.raises(RuntimeError), _small_pages():
            assert _set_madvise_hugepage(False) is False  # off inside (the call returns the setting it replaces)
            raise RuntimeError
        assert _set_madvise_hugepage(True) is True  # back on after, an exception notwithstanding
    finally:
        _set_madvise_hugepage(before)
