"""The paper's tracking-error metrics (§4.3.2, Eqs. 14–16).

e_x(t) = x_opt(t) − x(t) over one scan period T_s:

    e_max(%) = max |e_x| / A_x,opt · 100                        (Eq. 14)
    e_rms(%) = sqrt(mean e_x²) / A_x,opt · 100                  (Eq. 15, RMS over T_s)
    e_x(t)   = Σ E_x[ω_n] cos(ω_n t + φ_n)                      (Eq. 16)

A_x,opt is the peak-to-peak of x_opt. E_x is reported in dB re 1 µm at the scan rate ω_s
and at ω_n, the odd harmonic of ω_s nearest the first resonance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from afmcore.errors import ParameterError
from afmcore.units import db
from afmcore.validation import check_finite_array, check_positive

__all__ = ["TrackingMetrics", "tracking_metrics", "nearest_odd_harmonic", "harmonic_amplitudes"]


@dataclass(frozen=True)
class TrackingMetrics:
    e_max_pct: float
    e_rms_pct: float
    e_max_um: float
    e_rms_um: float
    e_s_db: float
    f_n_hz: float
    harmonic: int
    e_n_db: float
    scan_rate_hz: float

    def to_dict(self) -> dict:
        """The fields by name; a non-finite float is None (every field is a scalar)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out


def nearest_odd_harmonic(scan_rate_hz: float, resonance_hz: float, max_harmonic: int) -> int:
    """The odd n with n·f_s closest to ``resonance_hz`` (n ≤ ``max_harmonic``)."""
    fs = check_positive(scan_rate_hz, "scan_rate_hz")
    fr = check_positive(resonance_hz, "resonance_hz")
    ratio = fr / fs
    lo = int(np.floor(ratio))
    cands = {n for n in (lo - 1, lo, lo + 1, lo + 2) if n >= 1 and n % 2 == 1}
    cands = {n for n in cands if n <= max_harmonic} or {1}
    return min(cands, key=lambda n: (abs(n * fs - fr), n))


def harmonic_amplitudes(signal: np.ndarray) -> np.ndarray:
    """Fourier-series amplitudes E[n] (n = 0, 1, …) of one period (Eq. 16 form)."""
    x = np.asarray(signal, dtype=float)
    c = np.fft.rfft(x) / len(x)
    amp = 2 * np.abs(c)
    amp[0] = np.abs(c[0])
    if len(x) % 2 == 0:
        amp[-1] = np.abs(c[-1])
    return amp


def tracking_metrics(
    error_um,
    x_opt_um,
    scan_rate_hz: float,
    sample_rate_hz: float,
    resonance_hz: float = 486.0,
) -> TrackingMetrics:
    """Eqs. 14–16 over exactly one scan period of ``error_um`` = x_opt − x (µm).

    ``len(error_um)`` samples at ``sample_rate_hz`` must span one period of
    ``scan_rate_hz`` (within 1 %); the harmonic frequencies use the exact period
    ``sample_rate_hz / len(error_um)``.
    """
    e = check_finite_array(error_um, "error_um", ndim=1, min_len=4).astype(float)
    x = check_finite_array(x_opt_um, "x_opt_um", ndim=1, min_len=4).astype(float)
    if len(e) != len(x):
        raise ParameterError("error_um", f"length {len(e)} differs from x_opt_um length {len(x)}")
    fsr = check_positive(scan_rate_hz, "scan_rate_hz")
    fs = check_positive(sample_rate_hz, "sample_rate_hz")
    check_positive(resonance_hz, "resonance_hz")
    f_line = fs / len(e)
    if not (abs(f_line - fsr) <= 0.01 * fsr):
        raise ParameterError(
            "scan_rate_hz",
            f"{fsr} Hz but {len(e)} samples at {fs} Hz span one period of {f_line:.4g} Hz",
        )
    a = float(np.ptp(x))
    if not (a > 0):
        raise ParameterError("x_opt_um", "peak-to-peak amplitude is zero")
    amp = harmonic_amplitudes(e)
    n = nearest_odd_harmonic(f_line, resonance_hz, len(amp) - 1)
    e_max = float(np.max(np.abs(e)))
    e_rms = float(np.sqrt(np.mean(e**2)))
    with np.errstate(divide="ignore"):
        e_s_db = float(db(amp[1]))
        e_n_db = float(db(amp[n]))
    return TrackingMetrics(
        e_max_pct=100 * e_max / a,
        e_rms_pct=100 * e_rms / a,
        e_max_um=e_max,
        e_rms_um=e_rms,
        e_s_db=e_s_db,
        f_n_hz=float(n * f_line),
        harmonic=int(n),
        e_n_db=e_n_db,
        scan_rate_hz=float(f_line),
    )
