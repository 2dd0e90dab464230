"""Periodic steady-state tracking predicted by the linear model (Fig. 3 in the frequency domain).

For a periodic x_d the three operating modes give, bin by bin on the FFT grid:

* ``"dc"``  — open loop with u = u_DC = x_opt/k (Eq. 11): x = G_x·u;
* ``"fb"``  — feedback only, x̂_ref = 0.053·x_opt: x̂ = G_x̂·K·x̂_ref / (1 + G_x̂·K);
* ``"inv"`` — feedback + feedforward u_ff = u_opt (Eq. 12):
  x̂ = G_x̂·(u_ff + K·x̂_ref) / (1 + G_x̂·K),

with K = K_C·C₀·D and x = 18.9·x̂ (Eq. 4). The error is e_x = x_opt − x (µm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign
from afmcore.inversion import InverseResult, InversionWeights, mode_feedforward, optimal_inverse
from afmcore.metrics import TrackingMetrics, tracking_metrics
from afmcore.models import ScannerProfile
from afmcore.trajectory import triangle_wave
from afmcore.validation import check_int, check_positive

__all__ = ["MODES", "PredictedTracking", "predict_tracking"]

MODES = ("dc", "fb", "inv")


@dataclass(frozen=True)
class PredictedTracking:
    mode: str
    inverse: InverseResult
    u_v: np.ndarray  # total plant input (V)
    u_ff_v: np.ndarray  # feedforward part (V)
    x_um: np.ndarray
    error_um: np.ndarray
    metrics: TrackingMetrics


def predict_tracking(
    profile: ScannerProfile,
    design: ControllerDesign | None,
    mode: str,
    scan_size_um: float,
    scan_rate_hz: float,
    weights: InversionWeights | None = None,
    samples_per_period: int = 8192,
    resonance_hz: float | None = None,
) -> PredictedTracking:
    """Linear-model steady state over one period of a ``scan_size_um`` triangle."""
    if mode not in MODES:
        raise ParameterError("mode", f"must be one of {MODES}, got {mode!r}")
    check_positive(scan_size_um, "scan_size_um")
    rate = check_positive(scan_rate_hz, "scan_rate_hz")
    n = check_int(samples_per_period, "samples_per_period", 16, 10_000_000)
    if mode != "dc" and not isinstance(design, ControllerDesign):
        raise ParameterError("design", "a ControllerDesign is required for modes 'fb' and 'inv'")
    fs = n * rate
    gx = profile.g_position
    gs = profile.g_sensor
    inv = optimal_inverse(
        triangle_wave(n, scan_size_um), fs, gx, weights, reference_scale=profile.reference_scale
    )
    f = inv.freq_hz
    if mode == "dc":
        u_ff = mode_feedforward("dc", inv, gx.dc_gain())
        u = u_ff
        x = np.fft.irfft(gx.freqresp(f) * np.fft.rfft(u), n=n)
    else:
        g = gs.freqresp(f)
        with np.errstate(all="ignore"):
            k = design.model().freqresp(f) if design.kc > 0 else np.zeros_like(g)
        # a pole of K on the grid (an integrator, p_i = 0, at DC): the limit |K| → ∞ of
        # the loop is x̂ = x̂_ref, u = x̂_ref/G there
        pole = ~np.isfinite(k)
        k = np.where(pole, 0.0, k)
        u_ff = mode_feedforward(mode, inv, gx.dc_gain())
        r = np.fft.rfft(inv.x_ref_v)
        uf = np.fft.rfft(u_ff)
        xh = g * (uf + k * r) / (1 + g * k)
        uk = uf + k * (r - xh)
        if np.any(pole):
            xh = np.where(pole, r, xh)
            uk = np.where(pole, r / np.where(pole, g, 1.0), uk)
        x = profile.sensor_um_per_v * np.fft.irfft(xh, n=n)
        u = np.fft.irfft(uk, n=n)
    err = inv.x_opt_um - x
    fr = resonance_hz if resonance_hz is not None else gs.resonance_hz()
    m = tracking_metrics(err, inv.x_opt_um, rate, fs, fr)
    return PredictedTracking(mode, inv, u, u_ff, x, err, m)
