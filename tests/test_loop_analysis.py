"""Loop analysis (§3.1, Fig. 4): margins and the stable K_C range, verified by poles.

Reference values: the issue's own closed-loop-pole check of the published model
(scanner −17.1 dB; notch-only 35.4 dB; K_C limit 0.00771 without notch and 3.03 with;
K_C = 1 with notch: DC gain 0.9977, bandwidth ≈ 455 Hz; K_C = 0.00685 without notch:
DC gain 0.752, bandwidth ≈ 0.39 Hz), python-control's feedback() poles, and Routh–Hurwitz
by hand for textbook loops.
"""

import control
import numpy as np
import pytest

from afmcore.feedback import PidParams, paper_design
from afmcore.loop_analysis import analyze_loop, analyze_open_loop, stable_gain_intervals
from afmcore.models import ZpkModel, paper_scanner_model

G = paper_scanner_model()


def _poles_stable(loop_ct, k):
    return bool(np.all(np.real(control.poles(control.feedback(k * loop_ct, 1))) < 0))


def test_scanner_gain_margin():
    a = analyze_open_loop(G, 1.0)
    assert a.gain_margin_db == pytest.approx(-17.1, abs=0.05)
    assert not a.stable
    assert a.gain_margin_freq_hz == pytest.approx(487.5, abs=1.0)


def test_notch_only_gain_margin():
    d = paper_design().notch.model()
    assert analyze_open_loop(d * G, 1.0).gain_margin_db == pytest.approx(35.4, abs=0.05)


def test_kc_limit_without_notch_beats_single_crossover_margin():
    design = paper_design(kc=0.00685, notch_enabled=False)
    a = analyze_loop(G, design)
    assert a.kc_max == pytest.approx(0.00771, rel=2e-3)
    assert 20 * np.log10(a.kc_max) == pytest.approx(-42.3, abs=0.05)
    # python-control's margin() picks one crossover and is badly wrong here
    loop = (design.with_kc(1.0).model() * G).to_control()
    gm_ct = control.margin(loop)[0]
    assert 20 * np.log10(gm_ct) == pytest.approx(-5.4, abs=0.1)
    # closed-loop poles confirm our limit, not margin()'s
    assert _poles_stable(loop, a.kc_max * 0.999)
    assert not _poles_stable(loop, a.kc_max * 1.001)
    assert not _poles_stable(loop, gm_ct * 0.99)


def test_kc_limit_with_notch_and_fig4_closed_loop():
    a = analyze_loop(G, paper_design(kc=1.0))
    assert a.kc_max == pytest.approx(3.03, rel=2e-3)
    loop = (paper_design(kc=1.0).model() * G).to_control()
    assert _poles_stable(loop, a.kc_max * 0.999)
    assert not _poles_stable(loop, a.kc_max * 1.001)
    assert a.stable
    assert a.closed_loop_dc_gain == pytest.approx(0.9977, abs=2e-4)
    assert a.bandwidth_hz == pytest.approx(455, abs=2)
    assert a.gain_margin_db == pytest.approx(20 * np.log10(a.kc_max), abs=1e-9)


def test_low_gain_no_notch_closed_loop():
    a = analyze_loop(G, paper_design(kc=0.00685, notch_enabled=False))
    # by hand: L(0) = K_C·(K_P + K_I/(2π·0.1))·G(0); T(0) = L(0)/(1 + L(0))
    l0 = 0.00685 * (20 + 1000 / (0.2 * np.pi)) * G.dc_gain()
    assert a.closed_loop_dc_gain == pytest.approx(l0 / (1 + l0), rel=1e-9)
    assert a.closed_loop_dc_gain == pytest.approx(0.752, abs=1e-3)
    assert a.bandwidth_hz == pytest.approx(0.39, abs=0.01)


def test_responses_match_python_control():
    design = paper_design(kc=1.0)
    a = analyze_loop(G, design)
    loop = (design.model() * G).to_control()
    w = 2 * np.pi * a.freq_hz
    ol = control.frequency_response(loop, w).complex.ravel()
    cl = control.frequency_response(control.feedback(loop, 1), w).complex.ravel()
    np.testing.assert_allclose(a.open_loop, ol, rtol=1e-6)
    np.testing.assert_allclose(a.closed_loop, cl, rtol=1e-5)
    assert len(a.freq_hz) == 2000
    # phase margin at the crossover agrees with python-control's (single crossover here)
    _, pm, _, wc = control.margin(loop)
    assert a.phase_margin_deg == pytest.approx(pm, abs=0.01)
    assert a.phase_margin_freq_hz == pytest.approx(wc / (2 * np.pi), rel=1e-4)


def test_closed_loop_poles_match_python_control():
    design = paper_design(kc=1.0)
    a = analyze_loop(G, design)
    ref = control.poles(control.feedback((design.model() * G).to_control(), 1)) / (2 * np.pi)
    np.testing.assert_allclose(
        np.sort_complex(a.closed_loop_poles_hz), np.sort_complex(ref), rtol=1e-5
    )


def _routh_stable(coeffs):
    """Routh–Hurwitz: all first-column entries of the Routh array positive."""
    c = np.asarray(coeffs, float)
    n = len(c)
    rows = [c[0::2].copy(), c[1::2].copy()]
    width = len(rows[0])
    rows = [np.pad(r, (0, width - len(r))) for r in rows]
    for _ in range(n - 2):
        a, b = rows[-2], rows[-1]
        if b[0] == 0:
            return False
        new = np.zeros(width)
        for j in range(width - 1):
            new[j] = (b[0] * a[j + 1] - a[0] * b[j + 1]) / b[0]
        rows.append(new)
    return all(r[0] > 0 for r in rows)


def test_conditionally_stable_lower_limit_by_routh_hurwitz():
    # L = k(s²+2s+4)/(s(s−1)(s+5)) ⇒ s³ + (4+k)s² + (2k−5)s + 4k: stable iff 2k²−k−20 > 0,
    # i.e. k > (1+√161)/4 ≈ 3.4221 (hand calculation), unstable for small k.
    shape = ZpkModel(
        1.0,
        [complex(-1, np.sqrt(3)) / (2 * np.pi), complex(-1, -np.sqrt(3)) / (2 * np.pi)],
        np.array([0.0, 1.0, -5.0]) / (2 * np.pi),
    )
    intervals, _, _ = stable_gain_intervals(shape)
    assert len(intervals) == 1
    lo, hi = intervals[0]
    assert lo == pytest.approx((1 + np.sqrt(161)) / 4, rel=1e-8)
    assert hi == np.inf
    a = analyze_open_loop(shape, 10.0)
    assert a.stable and a.lower_gain_margin_db == pytest.approx(20 * np.log10(lo / 10.0), rel=1e-8)
    assert not analyze_open_loop(shape, 1.0).stable


def test_conditionally_stable_band_against_routh_scan():
    # A loop stable only in a middle band of k: checked against a Routh–Hurwitz scan.
    w = 2 * np.pi
    shape = ZpkModel(
        1.0,
        np.array([-0.5 + 1j, -0.5 - 1j, -2]) / w,
        np.array([0.0, 0.5, -8, -10 + 3j, -10 - 3j]) / w,
    )
    intervals, _, _ = stable_gain_intervals(shape)
    num = np.real(np.poly(shape.zeros_rad)) * shape.gain
    den = np.real(np.poly(shape.poles_rad))
    ks = np.logspace(-1, 4, 3000)
    routh = np.array([_routh_stable(np.polyadd(den, k * num)) for k in ks])
    ours = np.array([any(lo < k < hi for lo, hi in intervals) for k in ks])
    assert routh.any() and not routh.all()
    # agree everywhere except within 0.5 % of a boundary
    near = np.zeros_like(ks, bool)
    for lo, hi in intervals:
        near |= np.isclose(ks, lo, rtol=5e-3) | np.isclose(ks, hi, rtol=5e-3)
    assert np.all(routh[~near] == ours[~near])


def test_integrator_loop_has_unity_dc_gain():
    a = analyze_loop(G, paper_design(kc=1.0).__class__(kc=1.0, pid=PidParams(pi_hz=0.0)))
    assert a.closed_loop_dc_gain == 1.0
    assert a.stable


def test_unstable_kc_reports_negative_margin_and_to_dict():
    a = analyze_loop(G, paper_design(kc=5.0))
    assert not a.stable
    assert a.gain_margin_db == pytest.approx(20 * np.log10(3.026 / 5.0), abs=0.01)
    assert a.bandwidth_hz is None
    d = a.to_dict()
    assert d["stable"] is False and len(d["bode"]["freq_hz"]) == 2000
    assert d["kc_range"][1] == pytest.approx(3.026, rel=1e-3)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: analyze_loop("G", paper_design()), "plant_sensor"),
        (lambda: analyze_loop(G, "design"), "design"),
        (lambda: analyze_loop(G, paper_design(), n_points=1), "n_points"),
        (lambda: analyze_loop(G, paper_design(), freq_hz=[1.0, float("nan")]), "freq_hz"),
        (lambda: analyze_loop(G, paper_design(), freq_hz=[10.0, 1.0]), "freq_hz"),
        (lambda: analyze_open_loop(G, float("inf")), "kc"),
        (lambda: analyze_open_loop(G, 0.0), "kc"),
        # numerically absurd plant: a clear error, not a LinAlgError (found by schemathesis)
        (lambda: analyze_loop(ZpkModel(1e300, [], [-1e-3] * 30), paper_design()), "plant_sensor"),
    ],
)
def test_bad_arguments(call, field):
    with pytest.raises(ValueError, match=field):
        call()
