"""A digital implementation of the feedback path: K_C·C₀(s)·D(s) as second-order sections.

The continuous controller is the one :mod:`afmcore.feedback` builds: the notch D(s) of
Eq. 5 cascaded with the PID K_C·C₀(s) of Eq. 6 (without the notch when it is disabled).
It is mapped to the z-domain with the bilinear (Tustin) transform,
``s = 2·f_s·(z − 1)/(z + 1)`` (``scipy.signal.bilinear_zpk``), optionally pre-warped at one
frequency f_w (``f_s`` replaced by ``ω_w / (2·tan(ω_w/(2 f_s)))``) so that the discrete
response equals the continuous one exactly at f_w — by default the notch zero frequency,
so the notch stays where it was designed. ``scipy.signal.zpk2sos`` then pairs the roots
into sections. This is a design conversion, not a simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign
from afmcore.units import TWO_PI, db
from afmcore.validation import check_finite_scalar

__all__ = ["DiscreteController", "discretize_controller", "tustin_fs"]

#: frequencies (Hz) at which the discrete and continuous responses are compared
CHECK_FREQS_HZ = (1.0, 10.0, 100.0)


@dataclass(frozen=True)
class DiscreteController:
    """Second-order sections of K_C·C₀·D (Eqs. 5–6) at ``sample_rate_hz``.

    ``sos`` rows are ``[b0, b1, b2, a0, a1, a2]`` with a0 = 1 (``scipy.signal`` layout);
    ``zeros_rad_s``/``poles_rad_s``/``gain`` are the continuous zpk it came from.
    """

    sample_rate_hz: float
    prewarp_hz: float | None
    sos: np.ndarray
    gain: float
    zeros_rad_s: np.ndarray
    poles_rad_s: np.ndarray
    check: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def freqresp(self, freq_hz) -> np.ndarray:
        """The discrete response H(e^{j2πf/f_s}) of the sections."""
        from scipy import signal

        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        _, h = signal.sosfreqz(self.sos, worN=f, fs=self.sample_rate_hz)
        return h


def tustin_fs(sample_rate_hz: float, prewarp_hz: float | None) -> float:
    """The rate handed to ``bilinear_zpk``: f_s, or ω_w/(2·tan(ω_w/(2 f_s))) pre-warped."""
    if not prewarp_hz:
        return float(sample_rate_hz)
    w0 = TWO_PI * float(prewarp_hz)
    return w0 / (2.0 * math.tan(w0 / (2.0 * float(sample_rate_hz))))


def discretize_controller(
    design: ControllerDesign,
    sample_rate_hz: float,
    prewarp_hz: float | None = None,
    *,
    prewarp_at_notch: bool = True,
) -> DiscreteController:
    """Tustin-discretize K_C·C₀(s)·D(s) (Eqs. 5–6) at ``sample_rate_hz`` into SOS.

    ``prewarp_hz``: match the continuous response exactly at this frequency (Hz); when
    None and ``prewarp_at_notch``, the notch zero frequency is used if the notch is on;
    0 or ``prewarp_at_notch=False`` with None gives the plain bilinear map. Raises
    ValueError naming ``sample_rate_hz`` or ``prewarp_hz`` when they are not finite,
    not positive, or the pre-warp frequency is not below Nyquist.
    """
    from scipy import signal

    fs = check_finite_scalar(sample_rate_hz, "sample_rate_hz")
    if not fs > 0:
        raise ParameterError("sample_rate_hz", f"must be > 0, got {fs:g}")
    if prewarp_hz is not None:
        pw = check_finite_scalar(prewarp_hz, "prewarp_hz")
        if pw < 0:
            raise ParameterError("prewarp_hz", f"must be ≥ 0, got {pw:g}")
        prewarp_hz = pw or None
    elif prewarp_at_notch and design.notch_enabled:
        prewarp_hz = float(design.notch.zero_freq_hz)
    if prewarp_hz is not None and prewarp_hz >= fs / 2:
        raise ParameterError(
            "prewarp_hz",
            f"{prewarp_hz:g} Hz is not below the Nyquist frequency {fs / 2:g} Hz "
            "(raise sample_rate_hz)",
        )
    m = design.model()  # K_C·C₀·D, zeros/poles in Hz (afmcore.feedback, Eqs. 5–6)
    z, p, k = m.zeros_rad, m.poles_rad, float(m.gain)
    zd, pd, kd = signal.bilinear_zpk(z, p, k, tustin_fs(fs, prewarp_hz))
    sos = signal.zpk2sos(zd, pd, kd)

    warnings: list[str] = []
    fmax_hz = max([abs(x) / TWO_PI for x in np.concatenate([z, p])] or [0.0])
    if fmax_hz > fs / 10:
        warnings.append(
            f"the fastest pole/zero ({fmax_hz:.4g} Hz) is above f_s/10 = {fs / 10:.4g} Hz: "
            "the discrete controller deviates from the continuous one there"
        )
    f_chk = np.array([*CHECK_FREQS_HZ, 0.2 * fs])
    f_chk = f_chk[f_chk < fs / 2]
    _, hd = signal.sosfreqz(sos, worN=f_chk, fs=fs)
    hc = m.freqresp(f_chk)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_db, d_db = db(hc), db(hd)
    check = [
        {"freq_hz": float(f), "continuous_db": float(c), "discrete_db": float(d)}
        for f, c, d in zip(f_chk, c_db, d_db, strict=True)
    ]
    off = [
        f
        for f, c, d in zip(f_chk, c_db, d_db, strict=True)
        if f <= fs / 10 and not (np.isfinite(d) and np.isfinite(c) and abs(d - c) <= 1.0)
    ]
    if off:
        warnings.append(
            "the sections differ from the continuous controller by more than 1 dB (or are "
            f"not finite) at {', '.join(f'{f:g}' for f in off)} Hz: numerically inaccurate "
            "at this sample rate"
        )
    return DiscreteController(
        sample_rate_hz=fs,
        prewarp_hz=prewarp_hz,
        sos=np.asarray(sos, dtype=float),
        gain=k,
        zeros_rad_s=np.asarray(z, complex),
        poles_rad_s=np.asarray(p, complex),
        check=check,
        warnings=warnings,
    )
