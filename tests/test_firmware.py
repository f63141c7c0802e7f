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

from dualservo.design.fixed_point import (
    FIXED_POINT_BITS,
    FirmwareError,
    RdobBlock,
    SosBlock,
    doc_response,
    firmware_blocks,
    fixed_point,
    unstable_sections,
)
from dualservo.export import filters_document
from dualservo.firmware import c_header, mat_bytes, matlab_name
from dualservo.validation.quantisation import _Quantised, quantisation_effects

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
    for fmt, bits in FIXED_POINT_BITS.items():
        for name, blk in blocks[CAND].items():
            parts = [blk] if isinstance(blk, SosBlock) else [blk.q_den]
            for sb in parts:
                g, rows = sb.fixed(fmt)
                assert abs(g.value - sb.gain) <= 2.0 ** (g.shift - bits) / 2, f"{name} gain, {fmt}"
                for i, (row, fx) in enumerate(zip(sb.sections, rows, strict=True)):
                    step = 2.0 ** (fx.shift - bits)
                    err = np.max(np.abs(fx.value - row))
                    assert err <= step / 2, (
                        f"{name} section {i}, {fmt}: off by {err / step:.3f} steps"
                    )
                    assert np.max(np.abs(fx.q)) <= 2**bits - 1
                    # |a1| < 2 and max|b| = 1: stored as Q14 / Q30
                    assert fx.shift <= 2, f"{name} section {i}: shift {fx.shift}"


def test_fixed_point_rounds_to_nearest_and_saturates():
    fx = fixed_point(np.array([0.5, -1.0, 1.0 - 2**-16]), 15)
    assert fx.shift == 1 and fx.q.tolist() == [8192, -16384, 16384]
    assert fixed_point(2**-17 * 3, 15).q.item() == 24576  # small values use the full mantissa
    assert fixed_point(1.999999, 15).q.max() <= 2**15 - 1


def test_unstable_sections_are_flagged():
    # poles at radius 0.999995 near 10 Hz: Q15 (Q14 storage) rounds a2 to 1, onto the unit circle
    r, theta = 0.999995, 2 * np.pi * 10 * 3.7879e-5
    blk = SosBlock(
        "resonator", 1.0, 0, np.array([[1.0, 0.0, 0.0, -2 * r * np.cos(theta), r * r]]), "tf"
    )
    flagged = unstable_sections(blk, "q15")
    assert flagged and flagged[0]["pole_radius"] < 1 <= flagged[0]["pole_radius_quantised"]
    assert not unstable_sections(blk, "q31")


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
    assert "y[n]   = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]" in text
    blk = blocks[CAND]["vcm_notches"]
    ident = f"ds_{CAND}_vcm_notches"
    np.testing.assert_array_equal(_header_array(text, ident + "_sos"), blk.sections.ravel())
    for fmt in FIXED_POINT_BITS:
        _, rows = blk.fixed(fmt)
        np.testing.assert_array_equal(
            _header_array(text, f"{ident}_sos_{fmt}"), np.ravel([r.q for r in rows])
        )
    # the RDOB Q keeps its structure: no 245-coefficient polynomial, a 49-tap q filter
    assert f"#define DS_{CAND.upper()}_VCM_RDOB_Q_PERIOD 220" in text
    assert _header_array(text, f"ds_{CAND}_vcm_rdob_q_q_taps").size == 49


C_PROGRAM = r"""
#include <stdio.h>
#include "filters.h"
#define N 64
#define V(x) ds_dual_stage_rdob_vcm_notches_##x
#define P(x) ds_dual_stage_rdob_pzt_notches_##x
int main(void)
{
    double sf[DS_DUAL_STAGE_RDOB_VCM_NOTCHES_SECTIONS][4] = {{0}};
    int16_t s15[DS_DUAL_STAGE_RDOB_PZT_NOTCHES_SECTIONS][4] = {{0}};
    int32_t s31[DS_DUAL_STAGE_RDOB_PZT_NOTCHES_SECTIONS][4] = {{0}};
    for (int n = 0; n < N; n++) {
        double y = n == 0 ? 1.0 : 0.0;
        int16_t y15 = n == 0 ? 3277 : 0;              /* 0.1 in Q15 */
        int32_t y31 = n == 0 ? 214748365 : 0;         /* 0.1 in Q31 */
        for (int i = 0; i < DS_DUAL_STAGE_RDOB_VCM_NOTCHES_SECTIONS; i++)
            y = ds_sos_step_f64(V(sos)[i], sf[i], y);
        for (int i = 0; i < DS_DUAL_STAGE_RDOB_PZT_NOTCHES_SECTIONS; i++) {
            y15 = ds_sos_step_q15(P(sos_q15)[i], P(shift_q15)[i], s15[i], y15);
            y31 = ds_sos_step_q31(P(sos_q31)[i], P(shift_q31)[i], s31[i], y31);
        }
        printf("%.17g %d %ld\n", y, (int)y15, (long)y31);
    }
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_header_compiles_and_its_filters_match_sosfilt(doc, blocks, tmp_path):
    (tmp_path / "filters.h").write_text(c_header(doc, problem="seed_reproduction"))
    (tmp_path / "main.c").write_text(C_PROGRAM)
    exe = tmp_path / "main"
    cc = subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-pedantic",
            "-Werror",
            "-O1",
            str(tmp_path / "main.c"),
            "-o",
            str(exe),
        ],
        capture_output=True,
        text=True,
    )
    assert cc.returncode == 0, cc.stderr
    out = np.array(
        [
            line.split()
            for line in subprocess.run(
                [str(exe)], capture_output=True, text=True, check=True
            ).stdout.splitlines()
        ],
        float,
    )
    impulse = np.zeros(64)
    impulse[0] = 1.0

    def sos(sections):
        return np.column_stack([sections[:, :3], np.ones(len(sections)), sections[:, 3:]])

    ref = sig.sosfilt(sos(blocks[CAND]["vcm_notches"].sections), impulse)
    assert np.max(np.abs(out[:, 0] - ref)) < 1e-12, "double SOS differs from sosfilt"
    pzt = blocks[CAND]["pzt_notches"]
    for col, fmt, amp, scale in ((1, "q15", 3277, 2.0**15), (2, "q31", 214748365, 2.0**31)):
        ref = sig.sosfilt(sos(pzt.coefficients(fmt)[1]), impulse * amp / scale)
        err = np.max(np.abs(out[:, col] / scale - ref)) * scale
        # one rounding per section and sample, through the sections' gains: a few LSB
        assert err < 8, f"{fmt} SOS differs from sosfilt of its coefficients by {err:.1f} LSB"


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
    # Q15 cannot hold the VCM LQG controller's zero pair at ~8 Hz (radius 0.99864): its
    # numerator sums to ~2e-6 at DC, below a Q14 step, and the low-frequency |S| moves by dB
    assert q15["blocks"]["vcm_lqg"]["sensitivity_change_db"] > 1.0
    assert q15["sensitivity_max_change_at_hz"] < 20.0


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
