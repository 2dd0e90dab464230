"""afmcore.discretize: Tustin second-order sections of K_C·C₀·D (Eqs. 5–6).

References independent of the code under test: the continuous response of Eqs. 5–6 written
term by term (PidParams.freqresp, the notch by hand), scipy.signal.cont2discrete on the
transfer-function form, and the pre-warp identity H_d(e^{jω_w T}) = H_c(jω_w).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from afmcore.discretize import discretize_controller
from afmcore.feedback import paper_design

FS = 100_000.0


def _continuous(design, f_hz):
    """K_C·C₀(j2πf)·D(j2πf) from Eq. 6 (term by term) and Eq. 5 (by hand)."""
    s = 1j * 2 * math.pi * np.asarray(f_hz, float)
    c0 = design.pid.freqresp(f_hz)
    if not design.notch_enabled:
        return design.kc * c0
    n = design.notch
    z = 2 * math.pi * complex(-n.zero_damping_hz, n.zero_freq_hz)
    d = n.gain * (s - z) * (s - z.conjugate())
    d /= (s + 2 * math.pi * n.pole1_hz) * (s + 2 * math.pi * n.pole2_hz)
    return design.kc * c0 * d


@pytest.mark.parametrize("notch", [True, False])
def test_discrete_matches_continuous_well_below_nyquist(notch):
    design = paper_design(kc=1.0 if notch else 0.00685, notch_enabled=notch)
    d = discretize_controller(design, FS)
    # order 5 with the notch (PID 3 + notch 2 poles) → 3 sections, 3 poles without → 2
    assert d.sos.shape == ((3, 6) if notch else (2, 6))
    assert np.allclose(d.sos[:, 3], 1.0)
    f = np.array([1.0, 10.0, 100.0, 300.0, 1000.0])  # ≤ f_s/100
    hd, hc = d.freqresp(f), _continuous(design, f)
    err_db = np.abs(20 * np.log10(np.abs(hd) / np.abs(hc)))
    # Tustin's frequency warping at f ≤ f_s/100 is (πf/f_s)²/3 ≈ 3e-4 relative: < 0.05 dB
    # in magnitude; the 475 Hz notch is the one sharp feature and it is pre-warped
    assert err_db.max() < 0.05, err_db
    dphase = np.degrees(np.abs(np.angle(hd / hc)))
    assert dphase.max() < 1.0, dphase


def test_prewarp_is_exact_at_the_notch_and_default_is_the_notch():
    design = paper_design()
    fs = 5_000.0  # coarse, so that warping is large away from the pre-warp frequency
    d = discretize_controller(design, fs)
    assert d.prewarp_hz == pytest.approx(475.0)
    f0 = np.array([475.0])
    assert abs(d.freqresp(f0)[0] / _continuous(design, f0)[0] - 1) < 1e-9
    plain = discretize_controller(design, fs, prewarp_hz=0.0)
    assert plain.prewarp_hz is None
    # the plain bilinear map moves the notch: its response at 475 Hz differs noticeably
    assert abs(plain.freqresp(f0)[0] / _continuous(design, f0)[0] - 1) > 1e-2


def test_matches_scipy_cont2discrete_on_tf_form():
    design = paper_design()
    num, den = design.pid.tf_coefficients()  # C₀ over (s + a)(s + w)², Eq. 6
    n = design.notch
    z = 2 * math.pi * complex(-n.zero_damping_hz, n.zero_freq_hz)
    num = np.polymul(num, n.gain * np.real(np.poly([z, z.conjugate()])))
    den = np.polymul(den, np.poly([-2 * math.pi * n.pole1_hz, -2 * math.pi * n.pole2_hz]))
    num = design.kc * np.real(num)
    # time in units of 1/c s (s = c·s'): the same digital filter, better-conditioned
    # state-space inside cont2discrete (rad/s coefficients span ~1e25 otherwise)
    c = 1e4
    num = num * c ** np.arange(len(num) - 1, -1, -1)
    den = den * c ** np.arange(len(den) - 1, -1, -1)
    bd, ad, _ = signal.cont2discrete((num / den[0], den / den[0]), c / FS, method="bilinear")
    f = np.array([1.0, 50.0, 475.0, 2000.0, 20_000.0])
    _, h_ref = signal.freqz(np.squeeze(bd), ad, worN=f, fs=FS)
    d = discretize_controller(design, FS, prewarp_hz=0.0)  # cont2discrete does not pre-warp
    assert np.allclose(d.freqresp(f), h_ref, rtol=1e-6, atol=0)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"sample_rate_hz": float("nan")}, "sample_rate_hz"),
        ({"sample_rate_hz": float("inf")}, "sample_rate_hz"),
        ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
        ({"sample_rate_hz": -1.0}, "sample_rate_hz"),
        ({"sample_rate_hz": 500.0}, "prewarp_hz"),  # notch 475 Hz above Nyquist 250 Hz
        ({"sample_rate_hz": FS, "prewarp_hz": float("nan")}, "prewarp_hz"),
        ({"sample_rate_hz": FS, "prewarp_hz": -5.0}, "prewarp_hz"),
        ({"sample_rate_hz": FS, "prewarp_hz": 60_000.0}, "prewarp_hz"),
    ],
)
def test_bad_input_names_the_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        discretize_controller(paper_design(), **kw)


def test_low_sample_rate_warns():
    d = discretize_controller(paper_design(notch_enabled=False, kc=0.00685), 2_000.0)
    assert d.warnings and "f_s/10" in d.warnings[0]
    assert not discretize_controller(paper_design(), 1e6).warnings
