"""Firmware-ready descriptions of every filter a candidate uses (CONTRACT filters.json)
and the closed loops behind result.json (closed_loops.npz)."""

from __future__ import annotations

import control
import numpy as np

from dualservo.build import Built
from dualservo.design.dualstage import FeedbackController, LoopController
from dualservo.design.filters import notch
from dualservo.design.given import GivenController
from dualservo.design.lti import series
from dualservo.design.rdob import DisturbanceObserver

__all__ = ["filters_document", "closed_loop_arrays"]

SIGN_CONVENTION = (
    "pes = head position - track centre (measured, noise included); every controller acts on e = -pes; "
    "the VCM controller acts on e_v = e + P_m_hat(u_m); u = C e for each block chain in the order listed; "
    "polynomials are in powers of z^-1, numerator first coefficient multiplies z^0."
)


def _ss_block(sys: control.StateSpace, **extra) -> dict:
    return {
        "realisation": "ss",
        "A": np.asarray(sys.A).tolist(),
        "B": np.asarray(sys.B).tolist(),
        "C": np.asarray(sys.C).tolist(),
        "D": np.asarray(sys.D).tolist(),
        "delay_samples": 0,
        "sample_time_s": sys.dt,
        **extra,
    }


def _tf_block(sys: control.StateSpace, **extra) -> dict:
    tf = control.ss2tf(sys)
    num = np.atleast_1d(np.squeeze(tf.num[0][0])).astype(float)
    den = np.atleast_1d(np.squeeze(tf.den[0][0])).astype(float)
    # python-control polynomials are in descending powers of z; with deg num <= deg den
    # they read as powers of z^-1 after padding the numerator to the denominator length.
    num = np.concatenate([np.zeros(den.size - num.size), num])
    return {"realisation": "tf", "num": (num / den[0]).tolist(), "den": (den / den[0]).tolist(),
            "delay_samples": 0, "sample_time_s": sys.dt, **extra}


def _given_blocks(prefix: str, c: GivenController) -> dict:
    """A given controller in the realisation it was given in (its gain a block of its own
    after second-order sections)."""
    k, note = c.coefficients, {"equation": "given", "source": c.source, "order": 1}
    if c.form == "ss":
        return {f"{prefix}_controller": _ss_block(c.ss(), input="e" if prefix == "pzt" else "e_v", **note)}
    if c.form == "tf":
        return {f"{prefix}_controller": {"realisation": "tf", "num": k["num"].tolist(), "den": k["den"].tolist(),
                                         "delay_samples": 0, "sample_time_s": c.dt, **note}}
    return {
        f"{prefix}_controller": {"realisation": "sos", "sos": k["sos"].tolist(), "delay_samples": 0,
                                 "sample_time_s": c.dt, **note},
        f"{prefix}_controller_gain": {"realisation": "tf", "num": [float(k["gain"][0])], "den": [1.0],
                                      "delay_samples": 0, "sample_time_s": c.dt, "order": 2},
    }


def _loop_blocks(prefix: str, c: FeedbackController) -> dict:
    if isinstance(c, GivenController):
        return _given_blocks(prefix, c)
    if not isinstance(c, LoopController):  # a controller given by its realisation (design.feedback)
        return {f"{prefix}_controller": _ss_block(c.ss(), input="e" if prefix == "pzt" else "e_v", order=1,
                                                  note=c.export_note)}
    dt = c.desired.dt
    out = {
        f"{prefix}_lqg": _ss_block(c.ltr.controller, equation="(21)" if c.ltr.form == "filter" else "(25)",
                                   input="e" if prefix == "pzt" else "e_v", order=1),
        f"{prefix}_desired": _tf_block(c.desired, equation="(11)" if prefix == "vcm" else "lag, section 3.3", order=2),
    }
    if c.notches:
        sos = []
        for n in c.notches:
            blk = _tf_block(notch(n, dt))
            sos.append(blk["num"] + blk["den"])
        out[f"{prefix}_notches"] = {"realisation": "sos", "sos": sos, "delay_samples": 0, "sample_time_s": dt,
                                    "centres_hz": [n.freq_hz for n in c.notches], "order": 3}
    out[f"{prefix}_gain"] = {"realisation": "tf", "num": [c.loop_gain], "den": [1.0], "delay_samples": 0,
                             "sample_time_s": dt, "order": 4}
    return out


def _dob_blocks(prefix: str, dob: DisturbanceObserver, dt: float) -> dict:
    q = dob.q_filter
    structure = {"alpha": q.alpha, "period_samples": q.period, "rel_degree": q.rel_degree, "advance": q.advance,
                 "form": "Q = (1-alpha^N) q z^-(N-m) / (1 - alpha^N q z^-N)"}
    if q.q is not None:
        num, den = q.q.delayed_causal()
        structure.update({"q_delayed_num": num.tolist(), "q_delayed_den": den.tolist(), "q_advance": q.q.advance,
                          "q_truncation_error": q.q.truncation_error, "q_label": q.q.label})
    if q.h is not None:
        num, den = q.h.delayed_causal()
        structure.update({"form": "Q = (1-alpha^N) h z^-(N-m) / (1 - alpha^N q z^-N)",
                          "h_delayed_num": num.tolist(), "h_delayed_den": den.tolist(), "h_advance": q.h.advance,
                          "h_truncation_error": q.h.truncation_error, "h_label": q.h.label})
    return {
        f"{prefix}_rdob_q": {"realisation": "tf", **_tf_block(q.to_ss(dt)), "structure": structure,
                             "equation": "(36) with (37)/(38)"},
        f"{prefix}_rdob_nominal_inverse": _tf_block(dob.inverse, equation="P_n^-1 = z^-m P^-1"),
    }


def filters_document(built: Built, extra: dict[str, dict] | None = None) -> dict:
    """filters.json: by candidate, then by block name."""
    doc = {"schema": 1, "sample_time_s": built.dt, "sign_convention": SIGN_CONVENTION, "candidates": {}}
    for name, d in built.candidates.items():
        blocks = _loop_blocks("vcm", d.vcm)
        if d.dual_stage:
            blocks.update(_loop_blocks("pzt", d.pzt))
            blocks["pm_hat"] = _tf_block(d.pm_hat, equation="(5)", note="PZT output estimate of Fig. 3")
        if d.vcm_dob is not None:
            blocks.update(_dob_blocks("vcm", d.vcm_dob, built.dt))
        if d.pzt_dob is not None:
            blocks.update(_dob_blocks("pzt", d.pzt_dob, built.dt))
        if extra and name in extra:
            blocks.update(extra[name])
        doc["candidates"][name] = blocks
    multirate = {}
    for act, plant in (("vcm", built.vcm_plant), ("pzt", built.pzt_plant)):
        m = getattr(plant, "multirate", None)
        if m is not None and m.input_filter is not None:
            multirate[act] = _ss_block(m.input_filter, input=f"u_{act[0]} held over T_s (interpolator: hold)",
                                       note=f"the drive's multirate filter F_m{act[0]} at T_u = T_s/{m.ratio}: run "
                                       f"{m.ratio} times a PES period on the held controller output, its output "
                                       "held over T_u into the actuator (plant.*.multirate_filter)")
    if multirate:  # the drive's, common to every candidate
        doc["multirate_filters"] = multirate
    return doc


def closed_loop_arrays(built: Built) -> dict[str, np.ndarray]:
    """closed_loops.npz: each candidate's closed loop and open loops on the nominal plant.

    Parameters
    ----------
    built : Built
        The built problem: its candidates on the ZOH models of the nominal full-order plants.

    Returns
    -------
    dict of str to ndarray
        ``dt`` [s], the sample time; for each candidate ``c`` its closed loop
        ``c:A|B|C|D`` (inputs and outputs as CONTRACT's closed_loops.npz lists them);
        its open loops ``c:Lvcm:A|B|C|D`` (``C_v P_v``) and, dual stage,
        ``c:Lpzt:A|B|C|D`` (``C_m P_m``), RDOBs included in the controllers; and, for a
        loop that has an RDOB, the same loop without it, ``c:Lvcm_bare:A|B|C|D`` and
        ``c:Lpzt_bare:A|B|C|D``, on which Table 2 is measured (section 3.3 precedes
        the RDOBs). A loop without an RDOB has no ``_bare`` arrays: ``c:Lvcm`` or
        ``c:Lpzt`` is then the bare loop itself. Every open loop is SISO, input ``e``
        (``e_v`` for the VCM), output the actuator's displacement [track].
    """
    out: dict[str, np.ndarray] = {"dt": np.array(built.dt)}
    pv, pm = built.vcm_zoh, built.pzt_zoh
    for name, d in built.candidates.items():
        pm_c = pm if d.dual_stage else None
        systems = {name: d.closed_loop(pv, pm_c)}
        lv, lm = d.loops(pv, pm_c)
        systems[f"{name}:Lvcm"] = lv
        if lm is not None:
            systems[f"{name}:Lpzt"] = lm
        if d.vcm_dob is not None:
            systems[f"{name}:Lvcm_bare"] = series(d.bare_controller("vcm"), pv)
        if d.pzt_dob is not None and pm_c is not None:
            systems[f"{name}:Lpzt_bare"] = series(d.bare_controller("pzt"), pm_c)
        for prefix, sys in systems.items():
            for k, m in zip("ABCD", (sys.A, sys.B, sys.C, sys.D)):
                out[f"{prefix}:{k}"] = np.asarray(m, float)
    return out

