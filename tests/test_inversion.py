"""Optimal inverse (Eqs. 7–11)."""

import numpy as np
import pytest

from afmcore.inversion import InversionWeights, dc_gain_input, optimal_inverse
from afmcore.models import ZpkModel, paper_scanner_profile
from afmcore.trajectory import triangle_wave

GX = paper_scanner_profile().g_position


def _apply(model, u, fs):
    f = np.fft.rfftfreq(len(u), 1 / fs)
    return np.fft.irfft(model.freqresp(f) * np.fft.rfft(u), n=len(u))


def test_exact_inverse_reproduces_the_trajectory():
    n, rate = 4096, 50.0
    xd = triangle_wave(n, 2.4)
    r = optimal_inverse(xd, n * rate, GX, InversionWeights.exact())
    np.testing.assert_allclose(r.x_opt_um, xd, atol=1e-12)
    np.testing.assert_allclose(_apply(GX, r.u_opt_v, n * rate), xd, atol=1e-9)


def test_exact_inverse_of_non_minimum_phase_model_stays_bounded():
    # zeros in the right half-plane: a causal inverse would blow up; the periodic one must not
    nmp = ZpkModel(1e7, [25 + 1059j, 25 - 1059j], [-411, -5 + 486j, -5 - 486j, -1200])
    assert not nmp.is_minimum_phase()
    n, rate = 4096, 30.0
    xd = triangle_wave(n, 2.4)
    r = optimal_inverse(xd, n * rate, nmp, InversionWeights.exact())
    assert np.all(np.isfinite(r.u_opt_v))
    # it is the bin-wise inverse U = X_d / G (Eq. 7 with no weights), computed here directly
    f = np.fft.rfftfreq(n, 1 / (n * rate))
    u_ref = np.fft.irfft(np.fft.rfft(xd) / nmp.freqresp(f), n=n)
    np.testing.assert_allclose(r.u_opt_v, u_ref, atol=1e-9 * np.max(np.abs(u_ref)))
    np.testing.assert_allclose(_apply(nmp, r.u_opt_v, n * rate), xd, atol=1e-9)


def test_exact_inverse_of_non_minimum_phase_model_acts_before_the_motion():
    """A smooth bump of compact support: the inverse of the minimum-phase model is zero
    (to rounding) in the 10 ms before the bump starts; that of its mirror with
    right-half-plane zeros is not — the zeros at 25 ± 1059j Hz give an anti-causal tail
    decaying backwards in time with τ = 1/(2π·25 Hz) ≈ 6 ms. (Measured: 2e-12 and 7e-4 of
    the peak drive; the thresholds sit orders of magnitude from both.)"""
    poles = [-411, -5 + 486j, -5 - 486j, -1200]
    mp = ZpkModel(1e7, [-25 + 1059j, -25 - 1059j], poles)
    nmp = ZpkModel(1e7, [25 + 1059j, 25 - 1059j], poles)
    n, rate = 20000, 5.0  # a 200 ms period, ≫ the 6 ms tails
    fs = n * rate
    k = np.arange(n)
    c, w = n // 2, 400  # bump at 100 ms, 8 ms wide
    xd = np.where(np.abs(k - c) < w, (0.5 + 0.5 * np.cos(np.pi * (k - c) / w)) ** 3, 0.0)
    before = slice(c - w - int(0.010 * fs), c - w)  # the 10 ms before the bump starts
    ahead = {}
    for name, g in (("mp", mp), ("nmp", nmp)):
        u = optimal_inverse(xd, fs, g, InversionWeights.exact()).u_opt_v
        ahead[name] = np.max(np.abs(u[before])) / np.max(np.abs(u))
    assert ahead["mp"] < 1e-9
    assert ahead["nmp"] > 1e-4


def test_paper_cutoff_removes_content_above_650_hz():
    n, rate = 8192, 30.0
    fs = n * rate
    r = optimal_inverse(triangle_wave(n, 2.4), fs, GX)
    f = np.fft.rfftfreq(n, 1 / fs)
    U = np.fft.rfft(r.u_opt_v)
    X = np.fft.rfft(r.x_opt_um)
    Xd = np.fft.rfft(r.x_d_um)
    assert np.max(np.abs(U[f > 650])) < 1e-9 * np.max(np.abs(U))
    # below the cutoff x_opt = x_d exactly (R = 0, Q = 1)
    np.testing.assert_allclose(X[f <= 650], Xd[f <= 650], atol=1e-9)
    np.testing.assert_allclose(r.x_ref_v, 0.053 * r.x_opt_um)


def test_scalar_weights_by_hand():
    # G ≈ g (one pole at 1 GHz), R = r, Q = 1 everywhere: u = g/(r + g²)·x_d (Eq. 9)
    g, rr, p_hz = 2.0, 3.0, 1e9
    model = ZpkModel(g * 2 * np.pi * p_hz, [], [-p_hz])
    assert abs(model.freqresp(100.0) - g) < 1e-6
    w = InversionWeights(cutoff_hz=float("inf"), r_low=rr, q_low=1.0)
    xd = np.sin(2 * np.pi * np.arange(256) / 256)
    r = optimal_inverse(xd, 256.0, model, w)
    np.testing.assert_allclose(r.u_opt_v, g / (rr + g * g) * xd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(r.x_opt_um, g * g / (rr + g * g) * xd, rtol=1e-6, atol=1e-8)


def test_smooth_transition_is_monotone_and_any_cutoff_works():
    w = InversionWeights(cutoff_hz=300.0, transition_hz=200.0)
    f = np.linspace(0, 1000, 1001)
    r, q = w.evaluate(f)
    assert q[0] == 1 and q[-1] == 0 and r[0] == 0 and r[-1] == 1
    assert np.all(np.diff(q) <= 0) and np.all(np.diff(r) >= 0)
    assert q[np.searchsorted(f, 300.0)] == pytest.approx(0.5)
    for cutoff in (100.0, 650.0, 1500.0, 5000.0):
        res = optimal_inverse(triangle_wave(2048, 2.4), 2048 * 90.0, GX, InversionWeights(cutoff))
        assert np.all(np.isfinite(res.u_opt_v))


def test_dc_gain_input_eq11():
    x = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(dc_gain_input(x, GX), x / (18.9 * 0.27396486138577375), rtol=1e-9)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: optimal_inverse([0.0, 1.0, float("nan"), 0.0], 1e3, GX), "x_d_um"),
        (lambda: optimal_inverse([0.0, 1.0], 1e3, GX), "x_d_um"),
        (lambda: optimal_inverse(np.zeros(8), float("inf"), GX), "sample_rate_hz"),
        (lambda: optimal_inverse(np.zeros(8), 1e3, "G"), "g_position"),
        (lambda: InversionWeights(cutoff_hz=float("nan")), "cutoff_hz"),
        (lambda: InversionWeights(cutoff_hz=-5), "cutoff_hz"),
        (lambda: InversionWeights(transition_hz=-1), "transition_hz"),
        (lambda: InversionWeights(r_low=0, q_low=0), "r_low"),
        (lambda: dc_gain_input([float("inf")], GX), "x_opt_um"),
    ],
)
def test_bad_arguments(call, field):
    with pytest.raises(ValueError, match=field):
        call()


def test_mode_feedforward_per_mode():
    from afmcore.inversion import mode_feedforward

    r = optimal_inverse(triangle_wave(1024, 2.4), 1024 * 50.0, GX)
    k = GX.dc_gain()
    np.testing.assert_allclose(mode_feedforward("dc", r, k), dc_gain_input(r.x_opt_um, GX))
    assert not np.any(mode_feedforward("fb", r, k))
    np.testing.assert_array_equal(mode_feedforward("inv", r, k), r.u_opt_v)
    with pytest.raises(ValueError, match="mode"):
        mode_feedforward("open", r, k)
    with pytest.raises(ValueError, match="k_dc_um_per_v"):
        mode_feedforward("dc", r, float("nan"))
    with pytest.raises(ValueError, match="k_dc_um_per_v"):
        mode_feedforward("dc", r, 0.0)
