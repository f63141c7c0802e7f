"""Numbers the seed report and the benchmark print, with where they are printed.

These are the published references every reproduction is compared with; nothing here
is computed.
"""

from __future__ import annotations

# enhanced_rdob_dual_stage_hdd.txt, section 2, list of system parameters.
SAMPLE_TIME_S = 3.7879e-5
RPM = 7200.0
SECTORS = 220
KV_M_PER_S2_A = 951.2
KY_TRACK_PER_M = 3.937e6

# Section 5: "The sampling frequency is f_s = 26400Hz. ... N = 60 f_s / RPM = 220".
SAMPLING_FREQUENCY_HZ = 26400.0
PERIOD_SAMPLES = 220

# Table 2: gain and phase margins of the VCM and PZT loops.
TABLE2 = {
    "vcm": {"gain_margin_db": 4.2766, "gain_margin_hz": 4386.0,
            "phase_margin_deg": 69.85, "phase_margin_hz": 982.0},
    "pzt": {"gain_margin_db": 9.0726, "gain_margin_hz": 13199.0,
            "phase_margin_deg": 119.2927, "phase_margin_hz": 1156.5},
}
# Tolerances the reproduction is held to (issue "Reproduce the seed design exactly").
TABLE2_TOLERANCE = {"gain_margin_db": 0.25, "phase_margin_deg": 1.0, "relative_frequency": 0.02}

# Section 4.3: the 2nd-order Butterworth band-pass 720-3600 Hz used in the simulation,
# bp_sim numerator in z^-1 and denominator, as printed (4 significant digits).
BAND_HZ = (720.0, 3600.0)
BP_SIM_B = (0.07801, 0.0, -0.156, 0.0, 0.07801)
BP_SIM_A = (1.0, -2.838, 3.165, -1.694, 0.3816)

# Section 3.3: the LQG/LTR recipes.
VCM_RECIPE = {"mu": 1e8, "control_weight": 1e-13, "gain": 5000.0}
PZT_RECIPE = {"mu": 5e-5, "control_weight": 2e-4, "gain": 20.0}

# hdd_benchmark.md: Chen & Tomizuka (IEEE TCST 22(2), 2014), Theorem 1: the worst
# amplification of non-repetitive disturbance is (2/(1 + alpha^N) - 1) 100 %,
# +0.90 dB for alpha = 0.999, N = 220.
CHEN_TOMIZUKA_ALPHA = 0.999
CHEN_TOMIZUKA_AMPLIFICATION_DB = 0.90
