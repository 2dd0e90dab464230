"""Notch D(s) (Eq. 5) and PID C(s) (Eq. 6)."""

import control
import numpy as np
import pytest

from afmcore.feedback import ControllerDesign, NotchParams, PidParams, paper_design


def test_pid_matches_eq6_built_with_python_control():
    s = control.tf("s")
    w = 2 * np.pi
    c0 = 20 + 1000 / (s + w * 0.1) + 6.56e-3 * s * (w * 5000) ** 2 / (s + w * 5000) ** 2
    f = np.logspace(-1, 4, 40)
    ref = control.frequency_response(c0, w * f).complex.ravel()
    pid = PidParams()
    np.testing.assert_allclose(pid.freqresp(f), ref, rtol=1e-9)
    np.testing.assert_allclose(pid.model().freqresp(f), ref, rtol=1e-7)


def test_pid_dc_gain_by_hand():
    # C0(0) = K_P + K_I/(2π·p_i) = 20 + 1000/(0.2π)
    assert PidParams().model().dc_gain() == pytest.approx(20 + 1000 / (0.2 * np.pi), rel=1e-9)


def test_notch_eq5():
    d = NotchParams().model()
    w = 2 * np.pi
    # D(0) = k_D·|z|²/(p1·p2) in rad/s
    expected = 2.22 * (5**2 + 475**2) / (100 * 5000)
    assert d.dc_gain() == pytest.approx(expected, rel=1e-12)
    # deep notch at the zero frequency: |D| at 475 Hz is ≈ k_D·(2π·5·2·475·2π)/(|jω+p1||jω+p2|)
    s = 1j * w * 475
    z = w * complex(-5, 475)
    hand = abs(2.22 * (s - z) * (s - z.conjugate()) / ((s + w * 100) * (s + w * 5000)))
    assert abs(d.freqresp(475.0)) == pytest.approx(hand, rel=1e-12)
    assert abs(d.freqresp(475.0)) < 0.01 * abs(d.freqresp(10.0))


def test_design_composition_and_kc():
    d = paper_design(kc=2.0)
    f = np.array([1.0, 100.0, 1000.0])
    np.testing.assert_allclose(
        d.model().freqresp(f),
        2.0 * PidParams().freqresp(f) * NotchParams().model().freqresp(f),
        rtol=1e-7,
    )
    no_notch = paper_design(kc=1.0, notch_enabled=False)
    np.testing.assert_allclose(no_notch.model().freqresp(f), PidParams().freqresp(f), rtol=1e-7)
    assert ControllerDesign.from_dict(d.to_dict()) == d


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: PidParams(kp=float("nan")), "pid.kp"),
        (lambda: PidParams(ki=-1), "pid.ki"),
        (lambda: PidParams(sigma_hz=float("inf")), "pid.sigma_hz"),
        (lambda: PidParams(kp=0, ki=0, kd=0), "pid"),
        (lambda: NotchParams(gain=float("nan")), "notch.gain"),
        (lambda: NotchParams(zero_freq_hz=0), "notch.zero_freq_hz"),
        (lambda: NotchParams(pole2_hz=-1), "notch.pole2_hz"),
        (lambda: ControllerDesign(kc=float("nan")), "kc"),
        (lambda: ControllerDesign(kc=-1), "kc"),
        (lambda: ControllerDesign(notch_enabled="yes"), "notch_enabled"),
    ],
)
def test_bad_parameters_are_refused_with_the_field_named(build, field):
    with pytest.raises(ValueError, match=field):
        build()
