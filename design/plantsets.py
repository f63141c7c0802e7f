"""Plant sets as data: variation tables on each actuator's modes, loop gains, and
random populations.

A variation multiplies a mode's frequency, damping and gain by ``1 + x / 100`` with
``x`` in percent, mode by mode, as the NSS benchmark's parameter files write them
(``hdd_benchmark.md``): a table holds *sets* of such percentages (one value a mode) for
frequencies, dampings and gains, and *rows* that pick one set of each (the benchmark's
index table; by default every combination, frequency outermost, gain innermost). A
loop gain multiplies both actuators (a PES-gain variation), a PZT gain the PZT alone.

The first case of every set is the nominal plant at loop gain 1 (the nominal metrics
are read there); case labels are ``model{row:02d}_gain{loop gain:.2f}`` (and
``_pzt{gain:.2f}`` when the PZT gain varies).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import product
from typing import Literal

import numpy as np

from dualservo.design.errors import DesignError
from dualservo.design.plants import Mode, Plant, PlantCase, StatePlant

__all__ = ["VariationTable", "RandomSpread", "plant_cases", "random_population", "vary"]


@dataclass(frozen=True)
class VariationTable:
    """Percent changes of one actuator's modes.

    Attributes
    ----------
    freq_pct, damping_pct, gain_pct : tuple of tuple of float
        Sets of percent changes, each with one value per mode [%]; an empty tuple is
        the single all-zero set.
    rows : tuple of (int, int, int) or None
        1-based indices ``(frequency set, damping set, gain set)`` of each variant;
        None: every combination, frequency outermost, gain innermost.
    """

    freq_pct: tuple[tuple[float, ...], ...] = ()
    damping_pct: tuple[tuple[float, ...], ...] = ()
    gain_pct: tuple[tuple[float, ...], ...] = ()
    rows: tuple[tuple[int, int, int], ...] | None = None

    def sets(self, n_modes: int) -> tuple[tuple[tuple[float, ...], ...], ...]:
        """The three families of sets, each set of length ``n_modes`` (zeros where none given)."""
        zero = (tuple(0.0 for _ in range(n_modes)),)
        return tuple(tuple(tuple(float(v) for v in s) for s in family) or zero
                     for family in (self.freq_pct, self.damping_pct, self.gain_pct))

    def variants(self, n_modes: int) -> list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]]:
        """``(freq %, damping %, gain %)`` of every variant, in row order.

        Raises
        ------
        DesignError
            A set whose length is not ``n_modes``, or a row that names no set.
        """
        fam = self.sets(n_modes)
        for name, family in zip(("freq_pct", "damping_pct", "gain_pct"), fam):
            for i, s in enumerate(family):
                if len(s) != n_modes:
                    raise DesignError(f"{name}[{i}] has {len(s)} values for {n_modes} modes")
        rows = self.rows
        if rows is None:
            rows = tuple((i, j, k) for i, j, k in product(*(range(1, len(f) + 1) for f in fam)))
        out = []
        for r, row in enumerate(rows):
            for idx, family, name in zip(row, fam, ("frequency", "damping", "gain")):
                if not 1 <= idx <= len(family):
                    raise DesignError(f"rows[{r}] names {name} set {idx}; there are {len(family)}")
            out.append((fam[0][row[0] - 1], fam[1][row[1] - 1], fam[2][row[2] - 1]))
        return out


def vary(plant: Plant, freq_pct: Sequence[float], damping_pct: Sequence[float], gain_pct: Sequence[float],
         loop_gain: float = 1.0) -> Plant:
    """``plant`` with every mode's frequency, damping and gain multiplied by
    ``1 + pct/100`` and its loop gain by ``loop_gain``.

    Raises
    ------
    DesignError
        A variation that makes a mode unphysical (frequency <= 0, damping < 0) or a
        loop gain <= 0.
    """
    if not loop_gain > 0:
        raise DesignError(f"a loop gain must be > 0, got {loop_gain}")
    if isinstance(plant, StatePlant):
        if any(len(v) for v in (freq_pct, damping_pct, gain_pct)):
            raise DesignError("a plant given as a state space has no modes to vary; vary its loop gain")
        return replace(plant, loop_gain=plant.loop_gain * loop_gain)
    modes = []
    for n, (m, df, dz, dg) in enumerate(zip(plant.modes, freq_pct, damping_pct, gain_pct, strict=True)):
        f, z = m.freq_hz * (1 + df / 100), m.damping * (1 + dz / 100)
        if not f > 0 or not z >= 0 or not np.isfinite(f * z):
            raise DesignError(f"mode {n + 1}: the variation gives frequency {f:g} Hz, damping {z:g} "
                              "(a mode needs a frequency > 0 and a damping >= 0)")
        modes.append(Mode(f, z, m.gain * (1 + dg / 100)))
    return replace(plant, modes=tuple(modes), loop_gain=plant.loop_gain * loop_gain)


def plant_cases(
    vcm: Plant,
    pzt: Plant | None,
    *,
    vcm_table: VariationTable = VariationTable(),
    pzt_table: VariationTable = VariationTable(),
    loop_gains: Sequence[float] = (1.0,),
    pzt_gains: Sequence[float] = (1.0,),
    paired: bool = False,
) -> list[PlantCase]:
    """Every combination of the VCM variants, the PZT variants, the PZT gains and the
    loop gains (loop gain outermost, then PZT gain, then the VCM variant, then the PZT
    variant innermost), the nominal plant first. ``paired``: the VCM's variant ``i``
    goes with the PZT's variant ``i`` only (one cause moving both actuators, as the IEEJ
    2022 benchmark's temperature does), instead of every pair.

    ``loop_gains`` multiply both actuators, ``pzt_gains`` the PZT alone. A row of the
    VCM table is one "model"; with PZT variants each model number counts the pairs.

    Raises
    ------
    DesignError
        Sizes that disagree, or a variation that makes a case unphysical.
    """
    for name, plant, table in (("VCM", vcm, vcm_table), ("PZT", pzt, pzt_table)):
        if isinstance(plant, StatePlant) and table != VariationTable():
            raise DesignError(f"the {name} is a given state space, with no modes to vary: its plant set can "
                              "vary loop gains (and PZT gains) only")
    v_rows = vcm_table.variants(len(vcm.modes))
    p_rows = pzt_table.variants(len(pzt.modes)) if pzt is not None else [((), (), ())]
    if paired and pzt is not None and len(v_rows) != len(p_rows):
        raise DesignError(f"paired variants need as many PZT variants as VCM variants, got {len(p_rows)} and "
                          f"{len(v_rows)}")
    gains = [float(g) for g in loop_gains]
    pgains = [float(g) for g in pzt_gains]
    # the nominal plant first: loop gain 1 (and PZT gain 1) must lead when present
    for name, values in (("loop_gains", gains), ("pzt_gains", pgains)):
        if 1.0 in values and values[0] != 1.0:
            raise DesignError(f"{name}: the first value must be 1 (the nominal case leads the set), got {values}")
    cases = []
    for lg in gains:
        for pg in pgains:
            pairs = list(zip(v_rows, p_rows)) if paired and pzt is not None else [
                (vr, pr) for vr in v_rows for pr in p_rows]
            for idx, (vr, pr) in enumerate(pairs, start=1):
                v = vary(vcm, *vr, loop_gain=lg)
                p = None if pzt is None else vary(pzt, *pr, loop_gain=lg * pg)
                label = f"model{idx:02d}_gain{lg:.2f}" + (f"_pzt{pg:.2f}" if len(pgains) > 1 else "")
                cases.append(PlantCase(label, v, p, meta={"model": idx, "loop_gain": lg, "pzt_gain": pg}))
    return cases


@dataclass(frozen=True)
class RandomSpread:
    """The spread of one actuator's random variation, per mode or for all modes.

    ``freq_pct``, ``damping_pct``, ``gain_pct``: the standard deviation (``"normal"``) or
    the half-width (``"uniform"``) of the percent change [%], one value for every mode or
    one a mode.
    """

    freq_pct: float | tuple[float, ...] = 0.0
    damping_pct: float | tuple[float, ...] = 0.0
    gain_pct: float | tuple[float, ...] = 0.0

    def per_mode(self, n_modes: int) -> np.ndarray:
        """``(3, n_modes)`` spreads [%]."""
        out = np.zeros((3, n_modes))
        for i, (name, v) in enumerate(zip(("freq_pct", "damping_pct", "gain_pct"),
                                          (self.freq_pct, self.damping_pct, self.gain_pct))):
            a = np.broadcast_to(np.asarray(v, float), (n_modes,)) if np.ndim(v) == 0 else np.asarray(v, float)
            if a.shape != (n_modes,):
                raise DesignError(f"{name} has {a.size} values for {n_modes} modes")
            if np.any(a < 0):
                raise DesignError(f"{name}: a spread must be >= 0, got {a.tolist()}")
            out[i] = a
        return out


def random_population(
    vcm: Plant,
    pzt: Plant | None,
    *,
    count: int,
    seed: int,
    vcm_spread: RandomSpread = RandomSpread(),
    pzt_spread: RandomSpread = RandomSpread(),
    loop_gain_pct: float = 0.0,
    distribution: Literal["normal", "uniform"] = "normal",
) -> list[PlantCase]:
    """``count`` plant cases: the nominal plant, then ``count - 1`` draws of every mode's
    percent changes (and of a common loop gain) from ``distribution`` with the given
    spreads, from ``numpy.random.default_rng(seed)`` (the same seed, the same set).

    Raises
    ------
    DesignError
        A draw that makes a mode unphysical (a normal draw of a damping or frequency
        change below -100 %): narrow the spread or use ``"uniform"``.
    """
    if count < 1:
        raise DesignError(f"a population needs at least one case, got count = {count}")
    for name, plant, spread in (("VCM", vcm, vcm_spread), ("PZT", pzt, pzt_spread)):
        if isinstance(plant, StatePlant) and spread != RandomSpread():
            raise DesignError(f"the {name} is a given state space, with no modes to vary: its population can "
                              "vary the loop gain only")
    rng = np.random.default_rng(seed)
    sv = vcm_spread.per_mode(len(vcm.modes))
    sp = pzt_spread.per_mode(len(pzt.modes)) if pzt is not None else np.zeros((3, 0))

    def draw(scale: np.ndarray) -> np.ndarray:
        if distribution == "normal":
            return rng.normal(0.0, 1.0, scale.shape) * scale
        return rng.uniform(-1.0, 1.0, scale.shape) * scale

    cases = [PlantCase("draw0000_nominal", vcm, pzt, meta={"draw": 0, "loop_gain": 1.0})]
    for k in range(1, count):
        dv, dp = draw(sv), draw(sp)
        lg = 1 + float(draw(np.array([loop_gain_pct]))[0]) / 100
        try:
            v = vary(vcm, dv[0], dv[1], dv[2], loop_gain=lg)
            p = None if pzt is None else vary(pzt, dp[0], dp[1], dp[2], loop_gain=lg)
        except DesignError as exc:
            raise DesignError(f"draw {k}: {exc}") from None
        cases.append(PlantCase(f"draw{k:04d}", v, p, meta={"draw": k, "loop_gain": lg}))
    return cases
