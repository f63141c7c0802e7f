"""Disturbances as data (``[disturbances]``, dualservo.disturbance_spec): the NSS file
reproduces the model that was code, a drive of another sector count with its own files,
every kind of bad input one keyed line, and the shaped sources' variances in the time
domain against the frequency-domain predictions and the H2 generalised plant."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.io
import scipy.linalg as sla
import scipy.signal as sig
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dualservo.build import build
from dualservo.design.dualstage import DualStageDesign
from dualservo.design.grids import variance_grid
from dualservo.design.lti import freqresp
from dualservo.design.plants import discretize
from dualservo.pipeline import check_problem
from dualservo.problem import ProblemError, load_problem, parse_problem, read_problem_data
from dualservo.validation.bounds import benchmark_generalized_plant, nrro_h2_limit
from dualservo.validation.disturbances import FilteredNoise, Noise, PsdNoise, generate
from dualservo.validation.engine import simulate
from dualservo.validation.metrics import case_metrics
from dualservo.validation.spectral import integrate_variance, nrro_variance, nrro_weight, rro_harmonic_power

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "reference" / "nss_disturbances_0f99d3e.npz"
T_NSS = 60 / 7200 / 220
T_420 = 60 / 7200 / 420  # the IEEJ 2022 drive's timing (ieej2022_benchmark.md): 7200 rpm, 420 sectors
SOURCES = ("force_A", "output_track", "noise_track", "flutter_track", "rro_track")
_LINE = re.compile(r"^error: (?P<file>[^:]+): (?P<key>[^:]+): (?P<reason>.+)$")

# A second-order windage mode (2 kHz, zeta 0.05, 3 nm peak) and a 1-3 kHz PSD band,
# in nm, for the 420-sector drive.
W_2K = 2 * np.pi * 2000.0
WINDAGE_TF = {"num": [3.0 * 2 * 0.05 * W_2K**2], "den": [1.0, 2 * 0.05 * W_2K, W_2K**2], "unit": "nm"}
WINDAGE_PSD = {"f_hz": [0.0, 1000.0, 3000.0, 4000.0], "psd_nm2_per_hz": [0.0, 2e-3, 2e-3, 0.0]}


def drive_420(tmp_path: Path, *, sequence: np.ndarray | None = None, name: str = "rro420.txt",
              disturbances: dict | None = None, validation: bool = True) -> Path:
    """A 420-sector drive problem (the seed design on seed_cases' plant set) with its own
    [disturbances] and RRO sequence file, written beside it."""
    seq = 10.0 * np.sin(2 * np.pi * 5 * np.arange(420) / 420) if sequence is None else sequence
    path = tmp_path / name
    if name.endswith(".txt"):
        path.write_text("# test RRO of one revolution [nm]\n" + "\n".join(repr(float(x)) for x in seq) + "\n")
    elif name.endswith(".npy"):
        np.save(path, seq)
    elif name.endswith(".mat"):
        scipy.io.savemat(path, {"rro": seq})
    dist = {
        "flutter": [{"freq_hz": 1000.0, "damping": 0.01, "peak_nm": 20.0}],
        "sensor_noise": {"sigma_nm": 3.0},
        "force": {"sigma_A": 1.0e-4},
        "windage": {"shaped": [WINDAGE_TF, WINDAGE_PSD]},
        "rro": {"harmonics": [1, 2], "amplitudes_nm": [30.0, 5.0], "sequence_file": name, "sequence_unit": "nm"},
    } if disturbances is None else disturbances
    doc = {
        "extends": str(ROOT / "problems" / ("seed_cases.toml" if validation else "seed_reproduction.toml")),
        "timing": {"sectors": 420, "sample_time_s": T_420},
        "disturbances": dist,
    }
    if validation:
        doc["validation"] = {"revolutions": 20, "sources": ["sensor_noise", "force", "flutter", "rro", "windage"]}
    problem = tmp_path / "drive420.toml"
    problem.write_text(tomli_w.dumps(doc))
    return problem


def _errors(path: Path) -> list[tuple[str, str]]:
    with pytest.raises(ProblemError) as exc:
        check_problem(path)
    return exc.value.errors


# -- the NSS file is the model that was code ------------------------------------------


def test_nss_file_reproduces_the_hard_coded_model_bit_for_bit(nss):
    """The realisations, NRRO weights and RRO powers of the model hard-coded in
    validation/disturbances.py at commit 0f99d3e (``how`` in the reference file)."""
    ref = np.load(REFERENCE)
    for seed in (1, 20070831):
        d = generate(replace(nss, seed=seed), T_NSS, 440, period=220)
        for key in SOURCES:
            got, want = getattr(d, key), ref[f"seed{seed}:{key}"]
            assert np.array_equal(got, want), f"seed {seed} {key}: off by {np.max(np.abs(got - want)):.3g}"
    w = nrro_weight(ref["f_hz"], ref["pv_response"], nss, T_NSS)
    assert np.array_equal(w, ref["nrro_weight"]), f"NRRO weights off by {np.max(np.abs(w - ref['nrro_weight'])):.3g}"
    _, p = rro_harmonic_power(nss, 220)
    assert np.array_equal(p, ref["rro_power"]), f"RRO powers off by {np.max(np.abs(p - ref['rro_power'])):.3g}"


def test_nss_file_holds_the_benchmarks_numbers(nss):
    # hdd_benchmark.md, "Disturbances": the Ver.2 parameter file's values, per PES sample.
    assert nss.sensor_noise == Noise(0.015)
    assert nss.force == Noise(1.0e-4)
    assert [m.freq_hz for m in nss.flutter] == [750, 780, 900, 1020, 1080, 1230, 1800, 3000, 5000]
    assert [m.damping for m in nss.flutter] == [0.01, 0.01, 0.01, 0.01, 0.005, 0.01, 0.005, 0.002, 0.002]
    assert [m.peak_track for m in nss.flutter] == [0.09, 0.17, 0.20, 0.17, 0.06, 0.09, 0.06, 0.06, 0.12]
    assert nss.rro.harmonics == (1, 2, 3) and nss.rro.amplitudes_track == (0.15, 0.03, 0.006)
    assert len(nss.rro.sequence_track) == 220 and nss.rro.sequence_track[0] == 0.0046968879976998969
    assert nss.windage == Noise()


def test_a_problem_without_disturbances_takes_the_nss_file(nss):
    path = ROOT / "problems" / "seed_cases.toml"
    b = build(load_problem(path), str(path))
    spec = b.problem.validation
    assert b.problem.disturbances is None
    assert b.disturbances == replace(nss, sources=tuple(spec.sources), seed=spec.seed)


# -- another drive ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["rro420.txt", "rro420.npy", "rro420.mat"])
def test_a_420_sector_drive_with_its_own_sequence_checks_and_generates(tmp_path, name):
    seq_nm = 10.0 * np.sin(2 * np.pi * 5 * np.arange(420) / 420) + 2.0 * np.cos(2 * np.pi * 17 * np.arange(420) / 420)
    path = drive_420(tmp_path, sequence=seq_nm, name=name)
    built = check_problem(path)
    model = built.disturbances
    assert built.dt == pytest.approx(T_420)
    np.testing.assert_allclose(model.rro.sequence_track, seq_nm / 254.0, rtol=1e-15)
    assert model.sensor_noise.sigma == pytest.approx(3.0 / 254.0)
    assert model.flutter[0].peak_track == pytest.approx(20.0 / 254.0)
    d = generate(model, built.dt, 420 * 8, period=420)
    assert d.n == 420 * 8 and all(np.all(np.isfinite(getattr(d, k))) for k in SOURCES)
    np.testing.assert_array_equal(d.output_track, d.flutter_track + d.rro_track + d.windage_track)
    rev = d.rro_track.reshape(8, 420)
    np.testing.assert_allclose(rev, rev[:1].repeat(8, axis=0), atol=1e-12)  # one revolution, repeated


def test_the_420_sector_drive_passes_check_on_the_command_line(tmp_path):
    path = drive_420(tmp_path)
    run = subprocess.run([sys.executable, "-m", "dualservo.cli", "check", str(path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr


def test_a_sequence_of_the_wrong_length_is_one_keyed_line_and_exit_2(tmp_path):
    path = drive_420(tmp_path, sequence=np.zeros(220))
    run = subprocess.run([sys.executable, "-m", "dualservo.cli", "check", str(path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    (line,) = run.stderr.splitlines()
    m = _LINE.match(line)
    assert m and m["key"] == "disturbances.rro.sequence_file", line
    assert m["reason"].startswith("has 220 samples, the drive has 420 sectors per revolution"), line


def test_the_nss_default_on_another_sector_count_says_so(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(f'extends = "{ROOT / "problems" / "seed_cases.toml"}"\n[timing]\nsectors = 420\n')
    ((key, reason),) = _errors(path)
    assert key == "disturbances" and "220 samples, the drive has 420 sectors" in reason and "give the drive" in reason


def test_a_sequence_file_is_relative_to_the_file_that_names_it(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    np.savetxt(drives / "seq.txt", np.zeros(220))
    (drives / "d.toml").write_text('[disturbances.rro]\nsequence_file = "seq.txt"\nsequence_unit = "track"\n')
    (tmp_path / "p.toml").write_text('extends = "drives/d.toml"\n')
    data = read_problem_data(tmp_path / "p.toml")
    assert data["disturbances"]["rro"]["sequence_file"] == str((drives / "seq.txt").resolve())


def test_a_unit_given_over_a_base_replaces_the_bases_other_unit(tmp_path):
    (tmp_path / "d.toml").write_text("[disturbances.sensor_noise]\nsigma_track = 0.015\n")
    (tmp_path / "p.toml").write_text('extends = "d.toml"\n[disturbances.sensor_noise]\nsigma_nm = 3.81\n')
    assert read_problem_data(tmp_path / "p.toml")["disturbances"]["sensor_noise"] == {"sigma_nm": 3.81}


# -- bad input -------------------------------------------------------------------------

BAD_SEQUENCE_FILES = {
    "missing": ("rro420.txt", None, "No such file"),
    "not a number": ("rro420.txt", "0.1\n0.2\nabc\n", "line 3: 'abc' is not a number"),
    "not text": ("rro420.txt", b"\xff\xfe\x00", "cannot read"),
    "two arrays": ("rro420.mat", {"a": np.zeros(420), "b": np.zeros(420)}, "2 numeric arrays"),
    "truncated .mat": ("rro420.mat", "garbage", "cannot read"),
    "not an .npy": ("rro420.npy", "garbage", "cannot read"),
    "2-D": ("rro420.npy", np.zeros((2, 420)), "not one sequence"),
    "unknown format": ("rro420.wav", "", "unknown format"),
    "not finite": ("rro420.txt", "nan\n" * 420, "not finite"),
}


@pytest.mark.parametrize("case", sorted(BAD_SEQUENCE_FILES))
def test_a_bad_sequence_file_is_keyed_to_it(tmp_path, case):
    name, content, expect = BAD_SEQUENCE_FILES[case]
    path = drive_420(tmp_path, sequence=np.zeros(420), name="unused.txt")
    doc = read_problem_data(path)
    target = tmp_path / name
    target.unlink(missing_ok=True)
    if isinstance(content, str):
        target.write_text(content)
    elif isinstance(content, bytes):
        target.write_bytes(content)
    elif isinstance(content, dict):
        scipy.io.savemat(target, content)
    elif content is not None:
        np.save(target, content)
    doc["disturbances"]["rro"]["sequence_file"] = str(target)
    path.write_text(tomli_w.dumps(doc))
    ((key, reason),) = _errors(path)
    assert key == "disturbances.rro.sequence_file" and expect in reason, (key, reason)


BAD_SHAPED = {
    "unsorted PSD": ({"f_hz": [0.0, 3000.0, 2000.0], "psd_nm2_per_hz": [0.0, 1e-3, 0.0]}, "strictly increasing"),
    "mismatched PSD": ({"f_hz": [0.0, 1000.0, 2000.0], "psd_nm2_per_hz": [0.0, 1e-3]}, "3 values, the PSD 2"),
    "PSD above Nyquist": ({"f_hz": [0.0, 30000.0], "psd_nm2_per_hz": [1e-3, 0.0]}, "above Nyquist"),
    "unstable continuous": ({"num": [1.0], "den": [1.0, -10.0], "unit": "nm"}, "unstable"),
    "unstable discrete": ({"num": [1.0], "den": [1.0, -1.0], "dt_s": T_420, "unit": "nm"}, "unstable"),
    "improper": ({"num": [1.0, 0.0, 0.0], "den": [1.0, 10.0], "unit": "nm"}, "improper"),
    "other sample time": ({"num": [1.0], "den": [1.0, -0.5], "dt_s": 1e-3, "unit": "nm"}, "not the PES sample time"),
}


@pytest.mark.parametrize("case", sorted(BAD_SHAPED))
def test_a_bad_shaped_part_is_keyed_to_it(tmp_path, case):
    part, expect = BAD_SHAPED[case]
    dist = {"windage": {"shaped": [WINDAGE_TF, part]}}
    errors = _errors(drive_420(tmp_path, disturbances=dist))
    assert [k for k, _ in errors] == ["disturbances.windage.shaped[1]"] and expect in errors[0][1], errors


SCHEMA_ERRORS = {
    "negative PSD": ({"windage": {"shaped": [{"f_hz": [0.0, 1.0], "psd_nm2_per_hz": [1.0, -1.0]}]}},
                     "disturbances.windage.shaped[0].psd_nm2_per_hz[1]"),
    "both forms": ({"windage": {"shaped": [WINDAGE_TF | WINDAGE_PSD]}}, "disturbances.windage.shaped[0]"),
    "tf without unit": ({"windage": {"shaped": [{"num": [1.0], "den": [1.0, 1.0]}]}},
                        "disturbances.windage.shaped[0]"),
    "two sigmas": ({"sensor_noise": {"sigma_nm": 3.0, "sigma_track": 0.01}}, "disturbances.sensor_noise"),
    "no sigma": ({"sensor_noise": {}}, "disturbances.sensor_noise"),
    "peak in two units": ({"flutter": [{"freq_hz": 1e3, "damping": 0.01, "peak_nm": 1.0, "peak_track": 0.1}]},
                          "disturbances.flutter[0]"),
    "undamped flutter": ({"flutter": [{"freq_hz": 1e3, "damping": 0.0, "peak_nm": 1.0}]},
                         "disturbances.flutter[0].damping"),
    "amplitudes missing": ({"rro": {"harmonics": [1, 2]}}, "disturbances.rro"),
    "unit missing": ({"rro": {"sequence_file": "x.txt"}}, "disturbances.rro"),
    "unknown key": ({"windage": {"sigma_nm": 1.0, "gain": 2.0}}, "disturbances.windage.gain"),
}


@pytest.mark.parametrize("case", sorted(SCHEMA_ERRORS))
def test_a_malformed_table_is_keyed_by_the_schema(tmp_path, case):
    dist, key = SCHEMA_ERRORS[case]
    errors = _errors(drive_420(tmp_path, disturbances=dist))
    assert key in [k for k, _ in errors], errors


def test_a_harmonic_at_nyquist_is_refused(tmp_path):
    dist = {"rro": {"harmonics": [1, 210], "amplitudes_track": [0.1, 0.1]}}
    ((key, reason),) = _errors(drive_420(tmp_path, disturbances=dist))
    assert key == "disturbances.rro.harmonics" and "Nyquist" in reason


def test_disturbances_are_checked_on_a_problem_that_does_not_simulate(tmp_path):
    path = drive_420(tmp_path, sequence=np.zeros(100), validation=False)
    ((key, _),) = _errors(path)
    assert key == "disturbances.rro.sequence_file"


_numbers = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-10, 10**6),
                     st.sampled_from([0.0, -0.0, 1e-300, 1e300, 5e-324]))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(a=_numbers, b=_numbers, c=_numbers, which=st.integers(0, 5))
def test_any_number_in_the_table_is_a_problem_or_a_problem_error(tmp_path, a, b, c, which):
    windage = [{"num": [a], "den": [1.0, b, c], "unit": "nm"}, {"f_hz": [0.0, abs(a)], "psd_nm2_per_hz": [b, c]},
               {"num": [a, b], "den": [c, 1.0], "dt_s": T_420, "unit": "track"}]
    dist = [{"windage": {"shaped": [windage[which % 3]]}},
            {"flutter": [{"freq_hz": a, "damping": b, "peak_nm": c}]},
            {"rro": {"harmonics": [1], "amplitudes_nm": [a]}, "sensor_noise": {"sigma_nm": b}}][which % 3]
    path = drive_420(tmp_path, disturbances=dist)
    try:
        built = check_problem(path)
    except ProblemError as exc:
        assert exc.errors and all(isinstance(k, str) and isinstance(r, str) for k, r in exc.errors)
        return
    assert built.disturbances is not None


# -- shaped sources: time domain against the predictions --------------------------------


def test_psd_table_synthesis_has_the_tables_variance():
    # Trapezoid integral of the table: 2e-3 nm^2/Hz over 1-3 kHz plus two 1-kHz ramps = 6 nm^2.
    psd = PsdNoise(tuple(WINDAGE_PSD["f_hz"]), tuple(WINDAGE_PSD["psd_nm2_per_hz"]))
    assert psd.variance == pytest.approx(6e-3 * 1000, rel=1e-12)
    n = 2**18
    x = psd.draw(np.random.default_rng(5), n, T_420)
    # the DFT bins are independent: the sample variance's relative spread is sqrt(sum S_k^2)/sum S_k
    s = psd.one_sided(np.arange(n // 2 + 1) / (n * T_420))
    spread = np.sqrt(np.sum(s**2)) / np.sum(s)
    assert np.var(x) == pytest.approx(psd.variance, rel=5 * spread), f"{np.var(x):.4f} vs {psd.variance:.4f} nm^2"
    # and the PSD's frequency-domain form integrates to the same
    f = np.linspace(0, 0.5 / T_420, 20001)
    assert integrate_variance(f, psd.density(f, T_420), T_420) == pytest.approx(psd.variance, rel=1e-6)


def test_tf_shaped_noise_through_a_known_loop_matches_the_prediction():
    """A continuous second-order windage mode (held input, ZOH) through S(z) = (z - 1)/(z - 0.6):
    time-domain variance against (1/pi) int |S|^2 |F|^2 dw."""
    f_tf = FilteredNoise(tuple(WINDAGE_TF["num"]), tuple(WINDAGE_TF["den"]))
    n = 2**19
    y = f_tf.draw(np.random.default_rng(9), n, T_420)
    e = sig.lfilter([1.0, -1.0], [1.0, -0.6], y)[2000:]
    f = variance_grid(T_420, 420)
    s = np.abs(1 - np.exp(-2j * np.pi * f * T_420)) ** 2 / np.abs(1 - 0.6 * np.exp(-2j * np.pi * f * T_420)) ** 2
    predicted = integrate_variance(f, s * f_tf.density(f, T_420), T_420)
    assert np.var(e) == pytest.approx(predicted, rel=0.03), f"time {np.var(e):.4f} vs predicted {predicted:.4f} nm^2"
    # the unfiltered variance: the ZOH model's Lyapunov variance
    A, B, C, D = f_tf.state_space(T_420)
    X = sla.solve_discrete_lyapunov(A, B @ B.T)
    assert integrate_variance(f, f_tf.density(f, T_420), T_420) == pytest.approx(float((C @ X @ C.T + D @ D.T)[0, 0]),
                                                                                rel=1e-4)


def test_windage_through_the_seed_loop_matches_nrro_variance(built, nss):
    """The seed's dual-stage loop (nominal plant, RDOBs off to keep the closed loop small),
    windage only, as a transfer function and as a PSD table: NRPE3σ of the simulation
    against the spectral prediction (as tests/test_engine.py checks the NSS sources)."""
    rdob = built.candidates["dual_stage_rdob"]
    # a new design, not dataclasses.replace: replace would share the original's cache of controllers
    d = DualStageDesign(rdob.dt, rdob.vcm, rdob.pzt, rdob.pm_hat, None, None, name="dual_stage")
    case = built.cases[0]
    cl = d.closed_loop(discretize(case.vcm, built.dt), discretize(case.pzt, built.dt))
    f = variance_grid(built.dt, 220)
    H = freqresp(cl, f)
    parts = {"tf": FilteredNoise((0.05 * 2 * 0.05 * W_2K**2,), tuple(WINDAGE_TF["den"])),  # [track]
             "psd": PsdNoise((0.0, 500.0, 2500.0, 3000.0), (0.0, 2e-7, 2e-7, 0.0))}  # [track^2/Hz]
    for name, part in parts.items():
        model = replace(nss, sources=("windage",), windage=Noise(0.0, (part,)), seed=13)
        sim = simulate(d, [case], generate(model, built.dt, 220 * 400), period=220, saturate=False)
        nrpe_time = case_metrics(sim)[0].nrpe_3sigma_pct
        var = nrro_variance(f, H[:, 0, 0], H[:, 0, 1], H[:, 0, 2], model, built.dt)
        assert var["total"] == var["windage"] > 0
        nrpe_spec = 300 * math.sqrt(var["total"])
        assert nrpe_spec == pytest.approx(nrpe_time, rel=0.05), (
            f"{name}: spectral {nrpe_spec:.3f} vs time {nrpe_time:.3f} %TP")


def test_shaped_parts_enter_the_generalised_plant_in_state_space(nss):
    """Open loop (u = 0) through a stable VCM stand-in: the generalised plant's Lyapunov
    variance of the PES equals the spectral sum of every source, shaped parts included."""
    dt = T_NSS
    pv = control.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], dt)
    force_tf = FilteredNoise((1e-4, 0.0), (1.0, -0.9), dt)  # [A], discrete, biproper
    sensor_tf = FilteredNoise((1e-3,), (1.0, 2e3))  # [track], continuous
    windage_tf = FilteredNoise(tuple(c / 254 for c in WINDAGE_TF["num"]), tuple(WINDAGE_TF["den"]))
    model = replace(nss, force=Noise(1e-4, (force_tf,)), sensor_noise=Noise(0.015, (sensor_tf,)),
                    windage=Noise(0.002, (windage_tf,)))
    gp = benchmark_generalized_plant(pv, None, model)
    X = sla.solve_discrete_lyapunov(gp.A, gp.G @ gp.G.T)
    lyapunov = float((gp.C @ X @ gp.C.T + gp.Dn @ gp.Dn.T)[0, 0])
    f = np.linspace(0, 0.5 / dt, 400001)
    pv_f = 1.0 / (np.exp(2j * np.pi * f * dt) - 0.5)
    ones = np.ones(f.size)
    spectral = nrro_variance(f, pv_f, ones, ones, model, dt)["total"]
    assert lyapunov == pytest.approx(spectral, rel=1e-4)
    assert lyapunov > nrro_variance(f, pv_f, ones, ones, nss, dt)["total"]


def test_the_h2_limit_leaves_a_psd_table_out_and_says_so(nss):
    path = ROOT / "problems" / "seed_cases.toml"
    b = build(parse_problem(read_problem_data(path), str(path)), str(path))
    pv = discretize(replace(b.vcm_plant, input_delay_s=0.0, mode_numerator="k_g"), b.dt)
    exact = nrro_h2_limit(pv, None, nss)
    assert exact.exact and exact.left_out == ()
    table = PsdNoise((0.0, 1000.0, 3000.0), (0.0, 1e-7, 0.0))
    with_table = nrro_h2_limit(pv, None, replace(nss, windage=Noise(0.0, (table,))))
    assert not with_table.exact and with_table.left_out == ("windage.shaped[0]",)
    assert "left out" in with_table.note
    assert with_table.variance == exact.variance
    mode = FilteredNoise((0.02 * 2 * 0.05 * W_2K**2,), tuple(WINDAGE_TF["den"]))
    with_tf = nrro_h2_limit(pv, None, replace(nss, windage=Noise(0.0, (mode,))))
    assert with_tf.exact and with_tf.variance > exact.variance
