"""The z kernel's arithmetic (afmcore.zaxis.kernel: FMA contraction only, 1/LSB
converters, the actuator's split sums) against independent references: the actuator step
against a NumPy evaluation of the same equations in plain order (rounding-level
tolerance), and NaN/inf still reach the guards (no fast-math NaN/inf assumptions)."""

from __future__ import annotations

import numpy as np

from afmcore.zaxis import kernel as K
from afmcore.zaxis.sim import ZEngine


def _numpy_actuate(ud, w0, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst):
    """The Prandtl–Ishlinskii play operators, creep and plant update of the module
    docstring (step 7), with NumPy in the plain order; returns (v, new states)."""
    y = np.minimum(np.maximum(h_y, ud - h_r), ud + h_r)
    vh = w0 * ud + float(np.dot(h_w, y))
    v = vh + float(np.sum(c_z))
    cz = c_a * c_z + c_b * vh
    s1, s2 = pst[:, 0].copy(), pst[:, 1].copy()
    p = np.empty_like(pst)
    p[:, 0] = psec[:, 0] * s1 + psec[:, 1] * s2 + psec[:, 4] * v
    p[:, 1] = psec[:, 2] * s1 + psec[:, 3] * s2 + psec[:, 5] * v
    return v, y, cz, p


def test_actuator_step_matches_the_plain_order_equations():
    """16 play operators (the z twin's count) and 17 (a remainder after the blocks of
    four), 3 creep elements, 2 plant sections, 300 drive samples: every output and state
    within 1e-12 relative of the plain-order NumPy evaluation (the split sums and FMAs
    differ at ~1e-16 per operation; 1e-12 leaves room for 300 steps of accumulation and
    is still far below any physical effect)."""
    rng = np.random.default_rng(11)
    for nh in (16, 17):
        h_r = np.sort(rng.uniform(0.0, 3.0, nh))
        h_w = rng.uniform(0.01, 0.2, nh)
        c_a = rng.uniform(0.9, 0.999, 3)
        c_b = rng.uniform(1e-4, 1e-3, 3)
        psec = rng.uniform(-0.5, 0.5, (2, 9))
        h_y, c_z, pst = np.zeros(nh), np.zeros(3), np.zeros((2, 2))
        ref = (h_y.copy(), c_z.copy(), pst.copy())
        for ud in 5.0 * np.sin(np.arange(300) / 17.0) + rng.normal(0.0, 0.3, 300):
            v = K._actuate_z(ud, 0.7, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst)
            v_ref, *ref = _numpy_actuate(
                ud, 0.7, h_r, h_w, *ref[:1], c_a, c_b, ref[1], psec, ref[2]
            )
            np.testing.assert_allclose(v, v_ref, rtol=1e-12, atol=1e-14)
            for got, want in zip((h_y, c_z, pst), ref, strict=True):
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def _run_line(eng, surface):
    n = len(surface)
    out, stats = np.empty((K.N_OUT, n)), np.zeros(6)
    noise = np.zeros(n)
    stop = K.run_z(
        surface, np.zeros(n), np.zeros(n), noise, eng.fp, eng.psec, eng.pst, eng.csec,
        eng.cst, eng.h_r, eng.h_w, eng.h_y, eng.c_a, eng.c_b, eng.c_z, eng.dbuf, eng.st,
        eng.counts, out, stats,
    )  # fmt: skip
    return stop, out, stats


def test_nan_and_inf_reach_the_guards():
    """A NaN height at sample 100 makes the deflection NaN there; NaN then runs round the
    loop (comparisons with NaN are false: no clip, no trip): the controller's output is
    NaN from sample 100, the one-sample delay line still holds sample 99's finite drive,
    so z and the deflection of sample 101 are finite and from 102 on NaN — 101 running
    samples with a finite force error (stats[2]), 199 non-finite ones (stats[5]). An infinite
    height is a deflection past the force limit: the guard trips at that sample."""
    n = 300
    surf = np.full(n, 10.0)
    surf[100] = np.nan
    stop, out, stats = _run_line(ZEngine(), surf)
    assert np.isfinite(out[1, :100]).all() and np.isnan(out[1, 100])
    assert np.isfinite(out[1, 101]) and np.isnan(out[1, 102:]).all()
    assert np.isnan(out[3, 100:]).all()
    assert int(stats[5]) == n - 101 and int(stats[2]) == 101
    surf[100] = np.inf
    eng = ZEngine()
    stop, out, stats = _run_line(eng, surf)
    assert stop == 100 and eng.counts[K.COUNT_KEYS.index("force_limit_trips")] == 1
