"""Internals of the fast loop analysis (:mod:`afmcore.loop_analysis`, issue 13 item 7).

* the gain- and phase-crossing finders against an independent dense-grid search on
  :meth:`ZpkModel.freqresp` (400 000 log-spaced points, far wider than the Bode grid);
* the value-keyed caches: equal values hit, a changed plant or controller never gets the old
  answer (checked against a cold computation), results never share mutable state with the
  cache, the LRU stays bounded, and threads get the sequential answers;
* the small polynomial helpers (even/odd split, batched roots) against numpy.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from afmcore import loop_analysis as la
from afmcore.feedback import ControllerDesign, NotchParams, PidParams, paper_design
from afmcore.models import ZpkModel, paper_scanner_model

G = paper_scanner_model()
F_MIN, F_MAX, N_DENSE = 1e-4, 1e6, 400_000


def _dense(model: ZpkModel, values) -> np.ndarray:
    """Frequencies (Hz) of the sign changes of values(L(j2πf)) on the dense grid, by linear
    interpolation in log f between the two grid points. The grid is refined (down to 1e-9
    relative) around the frequency of every complex root, where a lightly damped or undamped
    zero makes |L| dip in a band far narrower than the log spacing."""
    f = np.logspace(math.log10(F_MIN), math.log10(F_MAX), N_DENSE)
    offsets = np.geomspace(1e-9, 1e-2, 400)
    near = [
        abs(r.imag) * np.concatenate([1 - offsets, [1.0], 1 + offsets])
        for r in np.concatenate([model.zeros_hz, model.poles_hz])
        if r.imag > 0
    ]
    f = np.unique(np.concatenate([f, *near]))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = values(model.freqresp(f))
    i = np.flatnonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)
    t = v[i] / (v[i] - v[i + 1])
    return f[i] * (f[i + 1] / f[i]) ** t


def _random_shape(rng) -> ZpkModel:
    def roots(n, rhp):
        out = []
        while len(out) < n:
            mag = 10 ** rng.uniform(0.0, 3.5)
            if n - len(out) >= 2 and rng.random() < 0.5:
                zeta = 10 ** rng.uniform(-2.0, 0.0)
                z = mag * complex(-zeta, math.sqrt(max(1 - zeta * zeta, 0.0)))
                if rhp and rng.random() < 0.5:
                    z = complex(-z.real, z.imag)
                out += [z, z.conjugate()]
            else:
                out.append(complex((1 if rhp and rng.random() < 0.5 else -1) * mag, 0.0))
        return out

    n_p = int(rng.integers(1, 7))
    n_z = n_p if rng.random() < 0.3 else int(rng.integers(0, n_p))
    m = ZpkModel(float(rng.choice([-1.0, 1.0])), roots(n_z, True), roots(n_p, False))
    return m.scaled(1 / abs(complex(m.freqresp(10 ** rng.uniform(0, 3.5)))))


def _shapes():
    rng = np.random.default_rng(20240613)
    out = [
        ("paper notch+PID", paper_design().shape_model() * G),
        ("paper PID", paper_design(notch_enabled=False).shape_model() * G),
        ("integrator", ControllerDesign(pid=PidParams(pi_hz=0.0)).shape_model() * G),
        (
            "undamped notch zero",
            ControllerDesign(notch=NotchParams(zero_damping_hz=0.0)).shape_model() * G,
        ),
    ]
    out += [(f"random {i}", _random_shape(rng)) for i in range(24)]
    return out


SHAPES = _shapes()


def _match(ours_hz, ref_hz, rtol):
    """Every reference crossing has one of ours within rtol, and vice versa for ours inside
    the dense range."""
    ours_hz = np.asarray(ours_hz)
    inside = ours_hz[(ours_hz > F_MIN * 1.01) & (ours_hz < F_MAX / 1.01)]
    assert len(inside) == len(ref_hz), (inside, ref_hz)
    for r in ref_hz:
        assert np.min(np.abs(ours_hz / r - 1)) < rtol, (r, ours_hz)


@pytest.mark.parametrize("name", [n for n, _ in SHAPES])
def test_gain_crossings_match_a_dense_grid(name):
    shape = dict(SHAPES)[name]
    key = la._model_key(shape)
    gd = la._grid_data(key, la.default_freq_hz(2000))
    # gains that put crossings inside, below (integrator, small k) and above the Bode grid
    for k in (1e-4, 1e-2, 1.0, 1e2, 1e4):
        ours = la._gain_crossings(gd, k) / la.TWO_PI
        ref = _dense(shape, lambda v, k=k: np.log(k * np.abs(v)))
        _match(ours, ref, rtol=1e-4)
        # and they are crossings: log|k·L| changes sign within ±1e-10 relative of each
        for f in ours:
            lo, hi = np.log(k * np.abs(shape.freqresp(f * np.array([1 - 1e-10, 1 + 1e-10]))))
            assert lo * hi <= 0, (f, lo, hi)


@pytest.mark.parametrize("name", [n for n, _ in SHAPES])
def test_phase_crossings_match_a_dense_grid(name):
    shape = dict(SHAPES)[name]
    # the polynomial finder alone (no grid safety net)
    ours = la._phase_crossover_freqs_rad(shape, None) / la.TWO_PI
    assert ours[0] == 0.0
    ref = _dense(shape, lambda v: v.imag / np.abs(v))
    # sign changes of Im L at poles/zeros on the axis are not crossings of a finite L
    axis = [abs(r.imag) for r in np.concatenate([shape.zeros_hz, shape.poles_hz]) if r.real == 0]

    def off_axis(fs):
        return np.array([f for f in fs if all(abs(f / a - 1) > 1e-3 for a in axis if a > 0)])

    _match(off_axis(ours[1:]), off_axis(ref), rtol=1e-4)


def test_crossing_below_the_bode_grid_with_an_integrator():
    # C₀ with p_i = 0: |L| → ∞ as ω → 0, so at a tiny K_C the only gain crossover lies far
    # below the 0.1 Hz grid start; K_C·|L(j2πf)| = 1 there (checked in the product form)
    d = ControllerDesign(kc=1e-4, pid=PidParams(pi_hz=0.0))
    a = la.analyze_loop(G, d)
    assert len(a.gain_crossovers) == 1
    f = a.gain_crossovers[0].freq_hz
    assert f < 0.1
    assert abs(1e-4 * abs(complex((d.with_kc(1.0).model() * G).freqresp(f))) - 1) < 1e-9


def test_cache_equal_values_hit_and_changed_plant_never_gets_the_old_answer():
    la._cache_clear()
    d = paper_design(kc=1.0)
    a = la.analyze_loop(G, d)
    n = len(la._cache)
    # a new, equal-valued plant object: the cache is hit (nothing added), same answer
    same = ZpkModel(G.gain, G.zeros_hz.copy(), G.poles_hz.copy())
    b = la.analyze_loop(same, d)
    assert len(la._cache) == n
    assert b.to_dict() == a.to_dict()
    # one pole moved by 1e-9 relative, or the gain by one ulp: a different key
    for changed in (
        ZpkModel(G.gain, G.zeros_hz, G.poles_hz * np.r_[1 + 1e-9, np.ones(len(G.poles_hz) - 1)]),
        ZpkModel(math.nextafter(G.gain, math.inf), G.zeros_hz, G.poles_hz),
        ZpkModel(G.gain * 1.5, G.zeros_hz, G.poles_hz),
    ):
        warm = la.analyze_loop(changed, d)
        la._cache_clear()
        cold = la.analyze_loop(changed, d)
        assert warm.to_dict() == cold.to_dict()
        np.testing.assert_array_equal(warm.open_loop, cold.open_loop)
    # a plant with 1.5× the gain has a 1.5× smaller K_C limit — not the old one
    assert la.analyze_loop(ZpkModel(G.gain * 1.5, G.zeros_hz, G.poles_hz), d).kc_max == (
        pytest.approx(a.kc_max / 1.5, rel=1e-9)
    )


def test_in_place_mutation_of_a_plant_is_a_new_value():
    la._cache_clear()
    g = ZpkModel(G.gain, G.zeros_hz.copy(), G.poles_hz.copy())
    d = paper_design(kc=1.0)
    before = la.analyze_loop(g, d).kc_max
    g.poles_hz[0] = -300.0  # the arrays of a frozen dataclass are still writable
    after = la.analyze_loop(g, d)
    la._cache_clear()
    assert after.to_dict() == la.analyze_loop(g, d).to_dict()
    assert after.kc_max != before


def test_changed_controller_never_gets_the_old_answer():
    la._cache_clear()
    base = paper_design(kc=0.5)
    la.analyze_loop(G, base)
    for d in (
        ControllerDesign(kc=0.5, pid=PidParams(kp=21.0), notch=base.notch),
        ControllerDesign(kc=0.5, pid=base.pid, notch=NotchParams(zero_freq_hz=480.0)),
        ControllerDesign(kc=0.5, pid=base.pid, notch=base.notch, notch_enabled=False),
    ):
        warm = la.analyze_loop(G, d)
        la._cache_clear()
        la.analyze_loop(G, base)  # the old loop is cached again, the new one is not
        assert warm.to_dict() == la.analyze_loop(G, d).to_dict()
        # and the same as analysing the product model directly
        assert warm.to_dict() == la.analyze_open_loop(d.shape_model() * G, 0.5).to_dict()


def test_results_do_not_share_mutable_state_with_the_cache():
    la._cache_clear()
    d = paper_design(kc=1.0)
    a = la.analyze_loop(G, d)
    ref = a.to_dict()
    a.kc_intervals.append((5.0, 6.0))
    a.open_loop[:] = 0
    a.closed_loop[:] = 0
    a.freq_hz[:] = 1.0
    a.closed_loop_poles_hz[:] = 0
    b = la.analyze_loop(G, d)
    assert b.to_dict() == ref


def test_warm_and_cold_give_identical_results_for_a_kc_sweep():
    la._cache_clear()
    designs = [paper_design(kc=float(k)) for k in np.logspace(-2, 0.7, 9)]
    warm = [la.analyze_loop(G, d, n_points=400).to_dict() for d in designs]
    for d, w in zip(designs, warm, strict=True):
        la._cache_clear()
        assert la.analyze_loop(G, d, n_points=400).to_dict() == w


def test_cache_is_bounded():
    la._cache_clear()
    for i in range(la._CACHE_MAX + 10):
        la.analyze_loop(G, ControllerDesign(kc=0.5, pid=PidParams(kp=10.0 + i)), n_points=50)
    assert len(la._cache) <= la._CACHE_MAX


def test_threads_get_the_sequential_answers():
    la._cache_clear()
    designs = [paper_design(kc=float(k)) for k in np.logspace(-2, 0.4, 12)]
    designs += [ControllerDesign(kc=0.3, pid=PidParams(kp=15.0 + i)) for i in range(6)]
    ref = [la.analyze_loop(G, d, n_points=300).to_dict() for d in designs]
    la._cache_clear()
    got: dict[int, list] = {}

    def work(t):
        got[t] = [la.analyze_loop(G, d, n_points=300).to_dict() for d in designs]

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert sorted(got) == [0, 1, 2, 3]
    for t in range(4):
        assert got[t] == ref


def test_even_odd_split_matches_polyval():
    rng = np.random.default_rng(1)
    for n in range(0, 9):
        c = rng.normal(size=n + 1)
        pe, po = la._even_odd(c)
        for nu in (0.0, 0.3, 1.7, 12.0):
            want = np.polyval(c, 1j * nu)
            got = np.polyval(pe, nu * nu) + 1j * nu * np.polyval(po, nu * nu)
            assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_batched_roots_equal_numpy_roots():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(6, 8))
    rows[2, -1] = 0.0  # a root at the origin (np.roots strips it)
    rows[4, 0] = 0.0  # a lower degree (np.roots strips the leading zero)
    for r, c in zip(la._roots_rows(rows), rows, strict=True):
        np.testing.assert_allclose(np.sort_complex(r), np.sort_complex(np.roots(c)), rtol=1e-12)
