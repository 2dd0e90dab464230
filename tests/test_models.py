"""Scanner models in the paper's zpk-in-Hz form (Eq. 1, Eq. 4)."""

import control
import numpy as np
import pytest

from afmcore.models import ScannerProfile, ZpkModel, paper_scanner_model, paper_scanner_profile


def test_paper_model_matches_python_control_dc_gain_and_response():
    m = paper_scanner_model()
    sys = control.zpk(
        2 * np.pi * np.array([-25 + 1059j, -25 - 1059j]),
        2 * np.pi * np.array([-411, -5 + 486j, -5 - 486j, -70 + 1200j, -70 - 1200j, -1200]),
        6.4056e13,
    )
    assert m.dc_gain() == pytest.approx(control.dcgain(sys), rel=1e-12)
    f = np.logspace(0, 4, 50)
    ref = control.frequency_response(sys, 2 * np.pi * f).complex.ravel()
    np.testing.assert_allclose(m.freqresp(f), ref, rtol=1e-10)


def test_dc_gain_by_hand():
    # G(0) = k·|z|² / (411·|p2|²·|p3|²·1200) with everything in rad/s
    w = 2 * np.pi
    num = 6.4056e13 * (w**2) * (25**2 + 1059**2)
    den = (w * 411) * (w**2 * (5**2 + 486**2)) * (w**2 * (70**2 + 1200**2)) * (w * 1200)
    assert paper_scanner_model().dc_gain() == pytest.approx(num / den, rel=1e-12)


def test_round_trip_through_python_control():
    m = paper_scanner_model()
    back = ZpkModel.from_control(m.to_control())
    assert back.gain == pytest.approx(m.gain, rel=1e-9)
    np.testing.assert_allclose(
        np.sort_complex(back.poles_hz), np.sort_complex(m.poles_hz), rtol=1e-6
    )
    np.testing.assert_allclose(
        np.sort_complex(back.zeros_hz), np.sort_complex(m.zeros_hz), rtol=1e-6
    )


def test_dict_round_trip_and_pairs():
    m = paper_scanner_model()
    d = m.to_dict()
    assert d["zeros_hz"][0] == [-25.0, 1059.0]
    m2 = ZpkModel.from_dict(d)
    np.testing.assert_allclose(m2.freqresp([10.0, 500.0]), m.freqresp([10.0, 500.0]))


def test_resonance_and_position_gain():
    p = paper_scanner_profile()
    assert p.g_sensor.resonance_hz() == pytest.approx(486.0, abs=1.0)
    assert p.g_position.dc_gain() == pytest.approx(18.9 * p.g_sensor.dc_gain(), rel=1e-12)
    assert p.reference_scale == 0.053


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"gain": float("nan"), "poles_hz": [-1]}, "gain"),
        ({"gain": float("inf"), "poles_hz": [-1]}, "gain"),
        ({"gain": 0.0, "poles_hz": [-1]}, "gain"),
        ({"gain": 1.0, "poles_hz": [-1 + 2j]}, "poles_hz"),
        ({"gain": 1.0, "poles_hz": [float("nan")]}, "poles_hz"),
        ({"gain": 1.0, "zeros_hz": [-1, -2], "poles_hz": [-1]}, "zeros_hz"),
    ],
)
def test_bad_models_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        ZpkModel(**kwargs)


def test_bad_profile_and_freqs():
    with pytest.raises(ValueError, match="sensor_um_per_v"):
        ScannerProfile("x", paper_scanner_model(), sensor_um_per_v=float("nan"))
    with pytest.raises(ValueError, match="freq_hz"):
        paper_scanner_model().freqresp([1.0, float("inf")])
    with pytest.raises(ValueError, match="pole at s = 0"):
        ZpkModel(1.0, [], [0.0]).dc_gain()
