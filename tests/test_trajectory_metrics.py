"""Raster trajectory (§2.1) and the paper's metrics (Eqs. 14–16)."""

import numpy as np
import pytest

from afmcore.metrics import harmonic_amplitudes, nearest_odd_harmonic, tracking_metrics
from afmcore.trajectory import RasterScan, triangle_wave


def test_triangle_wave_shape():
    x = triangle_wave(1000, 2.4)
    assert x.min() == pytest.approx(-1.2) and x.max() == pytest.approx(1.2, abs=1e-2)
    assert np.all(np.diff(x[:500]) > 0) and np.all(np.diff(x[500:]) < 0)


def test_raster_scan_geometry():
    r = RasterScan(scan_size_um=2.4, scan_rate_hz=150.0, pixels=256, sample_rate_hz=100e3)
    assert r.samples_per_line == 667  # round(100e3/150)
    assert r.line_rate_hz == pytest.approx(100e3 / 667)
    assert r.frame_duration_s == pytest.approx(256 * 667 / 100e3)
    x = r.x_line_um()
    fwd = x[r.forward_slice]
    assert np.all(np.diff(fwd) > 0)  # forward half goes left → right
    y0, y1 = r.y_line_um(0), r.y_line_um(1)
    assert np.all(y0[r.forward_slice] == y0[0])  # y held while imaging
    assert y0[-1] == pytest.approx(y1[0])  # stepped during the return half
    assert r.pixel_x_um()[0] > -1.2 and r.pixel_x_um()[-1] < 1.2


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"scan_size_um": float("nan")}, "scan_size_um"),
        ({"scan_rate_hz": 0}, "scan_rate_hz"),
        ({"pixels": 1}, "pixels"),
        ({"pixels": 2.5}, "pixels"),
        ({"sample_rate_hz": float("inf")}, "sample_rate_hz"),
        ({"sample_rate_hz": 1000.0, "scan_rate_hz": 150.0, "pixels": 256}, "sample_rate_hz"),
    ],
)
def test_raster_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        RasterScan(**kwargs)


def test_nearest_odd_harmonic():
    assert nearest_odd_harmonic(5.0, 486.0, 10_000) == 97  # 485 Hz, as the paper
    assert nearest_odd_harmonic(50.0, 486.0, 10_000) == 9  # 450 Hz
    assert nearest_odd_harmonic(150.0, 486.0, 10_000) == 3  # 450 Hz
    assert nearest_odd_harmonic(30.0, 486.0, 10_000) == 17  # 510 Hz (paper prints 450)


def test_metrics_by_hand():
    n, rate = 1000, 50.0
    fs = n * rate
    t = np.arange(n) / fs
    x_opt = triangle_wave(n, 2.0)
    a1, a9 = 0.01, 0.002
    e = a1 * np.cos(2 * np.pi * rate * t) + a9 * np.sin(2 * np.pi * 9 * rate * t)
    m = tracking_metrics(e, x_opt, rate, fs, 486.0)
    A = np.ptp(x_opt)
    assert A == pytest.approx(2.0)  # triangle_wave(n, 2.0): 2 µm peak to peak
    # e_max by hand: a1·cos alone peaks at t = 0 with |e| = a1 → 100·0.01/2 = 0.5 %
    m1 = tracking_metrics(a1 * np.cos(2 * np.pi * rate * t), x_opt, rate, fs, 486.0)
    assert m1.e_max_pct == pytest.approx(0.5, rel=1e-12)
    # with the 9th harmonic the peak lies between a1 and a1 + a9 (0.5 % … 0.6 %)
    assert 0.5 < m.e_max_pct < 0.6
    assert m.e_rms_pct == pytest.approx(100 * np.sqrt(a1**2 / 2 + a9**2 / 2) / A, rel=1e-9)
    assert m.e_s_db == pytest.approx(20 * np.log10(a1), abs=1e-9)
    assert m.harmonic == 9 and m.f_n_hz == pytest.approx(450.0)
    assert m.e_n_db == pytest.approx(20 * np.log10(a9), abs=1e-9)


def test_harmonic_amplitudes_of_triangle():
    # Fourier series of a triangle of p-p A: odd harmonics 4A/(π²n²)
    amp = harmonic_amplitudes(triangle_wave(4096, 2.0))
    for n in (1, 3, 5):
        assert amp[n] == pytest.approx(8 / (np.pi**2 * n**2), rel=1e-4)
    assert amp[2] < 1e-9


@pytest.mark.parametrize(
    "args, field",
    [
        ((np.zeros(10), np.zeros(9), 10.0, 100.0), "error_um"),
        ((np.full(10, np.nan), np.arange(10.0), 10.0, 100.0), "error_um"),
        ((np.zeros(10), np.arange(10.0), 20.0, 100.0), "scan_rate_hz"),
        ((np.zeros(10), np.zeros(10), 10.0, 100.0), "x_opt_um"),
        ((np.zeros(10), np.arange(10.0), 10.0, float("inf")), "sample_rate_hz"),
    ],
)
def test_metrics_bad_input(args, field):
    with pytest.raises(ValueError, match=field):
        tracking_metrics(*args)
