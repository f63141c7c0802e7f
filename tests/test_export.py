"""closed_loops.npz (dualservo/export.py): Table 2 recomputed from the exported bare loops."""

import io

import control
import numpy as np
import pytest

from dualservo.design.margins import margins
from dualservo.export import closed_loop_arrays
from dualservo.io import npz_bytes
from dualservo.validation import seed_reference as ref
from dualservo.validation.reproduction import table2_margins

KEYS = ("gain_margin_db", "gain_margin_hz", "phase_margin_deg", "phase_margin_hz")


@pytest.fixture(scope="module")
def arrays(built) -> dict[str, np.ndarray]:
    """closed_loops.npz of seed_reproduction, read back from the bytes the pipeline writes."""
    with np.load(io.BytesIO(npz_bytes(closed_loop_arrays(built)))) as z:
        return dict(z)


def _loop(arrays, prefix: str) -> control.StateSpace:
    return control.ss(*(arrays[f"{prefix}:{k}"] for k in "ABCD"), float(arrays["dt"]))


def test_bare_loops_are_exported_beside_the_rdob_loops(arrays, built):
    name = built.baseline_name  # dual_stage_rdob: both RDOBs on
    for tag in ("Lvcm", "Lpzt", "Lvcm_bare", "Lpzt_bare"):
        assert f"{name}:{tag}:A" in arrays, f"{name}:{tag} missing from closed_loops.npz"
    # the RDOB (a z^-220 comb) is in the RDOB loop's states, not in the bare one's
    for loop in ("Lvcm", "Lpzt"):
        assert arrays[f"{name}:{loop}:A"].shape[0] > arrays[f"{name}:{loop}_bare:A"].shape[0] + 200


def test_table2_from_the_exported_bare_loops(arrays, built):
    """The margins of the exported bare loops, from the state space alone, are Table 2's
    as the reproduction computes them (result.json reproduction.table2_reconstructed)."""
    name = built.baseline_name
    expected = dict(zip(("vcm", "pzt"), table2_margins(built.candidates[name], built.vcm_plant, built.pzt_plant)))
    for loop in ("vcm", "pzt"):
        got = margins(_loop(arrays, f"{name}:L{loop}_bare")).as_dict()
        want = expected[loop].as_dict()
        for key in KEYS:
            assert got[key] == pytest.approx(want[key], rel=1e-8), (
                f"{loop} {key}: {got[key]} from closed_loops.npz, {want[key]} from the reproduction"
            )
        # and within the reproduction's tolerances of the printed Table 2
        tol = ref.TABLE2_TOLERANCE
        printed = ref.TABLE2[loop]
        assert got["gain_margin_db"] == pytest.approx(printed["gain_margin_db"], abs=tol["gain_margin_db"])
        assert got["phase_margin_deg"] == pytest.approx(printed["phase_margin_deg"], abs=tol["phase_margin_deg"])
        for key in ("gain_margin_hz", "phase_margin_hz"):
            assert got[key] == pytest.approx(printed[key], rel=tol["relative_frequency"]), (loop, key)
