"""Export formats: the controller as JSON, as discretized second-order sections, traces CSV.

The second-order sections are for a digital implementation of the feedback path
K_C·C₀(s)·D(s) (Eqs. 5–6): the continuous zpk (Hz at the interface, rad/s inside) goes
through the bilinear (Tustin) map at the chosen sample rate, optionally pre-warped at one
frequency (the notch, by default) so the notch lands exactly where it was designed, and
then ``scipy.signal.zpk2sos``. This is a design conversion, not a simulation.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable

import numpy as np

__all__ = ["controller_json", "controller_sos", "sos_json", "traces_csv"]

TWO_PI = 2.0 * math.pi


def controller_json(controller: dict, analysis: dict | None = None) -> bytes:
    """The active controller (as ``GET /controller`` returns it), with a summary."""
    doc = {"format": "afmtune-controller/1", "controller": controller}
    if analysis:
        doc["analysis"] = {
            k: analysis.get(k)
            for k in (
                "kc",
                "stable",
                "gain_margin_db",
                "phase_margin_deg",
                "kc_range",
                "closed_loop_dc_gain",
                "bandwidth_hz",
            )
        }
    return (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode()


def _continuous_zpk(controller: dict):
    """Zeros and poles (rad/s) and gain of K_C·C₀(s)·D(s), built from the controller dict.

    C₀(s) = K_P + K_I/(s + 2πp_i) + K_D·s·(2πσ)²/(s + 2πσ)² (Eq. 6), put over the common
    denominator (s + a)(s + w)²; D(s) (Eq. 5) has the zeros −d ± jf (Hz) and poles −p₁, −p₂.
    """
    pid = controller["pid"]
    kc = float(controller["kc"])
    a = TWO_PI * float(pid["pi_hz"])
    w = TWO_PI * float(pid["sigma_hz"])
    kp, ki, kd = float(pid["kp"]), float(pid["ki"]), float(pid["kd"])
    i_den = np.array([1.0, a])
    d_den = np.polymul([1.0, w], [1.0, w])
    num = np.polyadd(
        np.polyadd(kp * np.polymul(i_den, d_den), ki * d_den), np.polymul([kd * w * w, 0.0], i_den)
    )
    num = np.trim_zeros(num, "f")
    if num.size == 0:
        raise ValueError("pid: kp, ki and kd are all zero")
    zeros = np.roots(num) if num.size > 1 else np.array([])
    poles = np.array([-a, -w, -w], dtype=complex)
    gain = kc * num[0]
    if controller.get("notch_enabled", True):
        n = controller["notch"]
        z = complex(-float(n["zero_damping_hz"]), float(n["zero_freq_hz"])) * TWO_PI
        zeros = np.concatenate([zeros, [z, z.conjugate()]])
        poles = np.concatenate(
            [poles, [-TWO_PI * float(n["pole1_hz"]), -TWO_PI * float(n["pole2_hz"])]]
        )
        gain *= float(n["gain"])
    return np.asarray(zeros, complex), np.asarray(poles, complex), float(gain)


def controller_sos(
    controller: dict, sample_rate_hz: float, prewarp_hz: float | None = None
) -> dict:
    """Second-order sections of K_C·C₀·D discretized with Tustin at ``sample_rate_hz``.

    ``prewarp_hz`` (default: the notch zero frequency when the notch is on, else none)
    makes the discrete response match the continuous one exactly at that frequency.
    Returns a JSON-able dict with ``sos`` rows ``[b0, b1, b2, 1, a1, a2]``.
    """
    from scipy import signal

    fs = float(sample_rate_hz)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError("sample_rate_hz: must be a positive number")
    z, p, k = _continuous_zpk(controller)
    if prewarp_hz is None and controller.get("notch_enabled", True):
        prewarp_hz = float(controller["notch"]["zero_freq_hz"])
    fs_map = fs
    if prewarp_hz:
        w0 = TWO_PI * float(prewarp_hz)
        if w0 >= math.pi * fs:
            raise ValueError(
                f"prewarp_hz: {prewarp_hz:g} Hz is above the Nyquist frequency {fs / 2:g} Hz"
            )
        # s = (w0 / tan(w0 T/2))·(z−1)/(z+1)  ⇔  bilinear with 2·fs' = w0/tan(w0/(2 fs))
        fs_map = w0 / (2.0 * math.tan(w0 / (2.0 * fs)))
    zd, pd, kd = signal.bilinear_zpk(z, p, k, fs_map)
    sos = signal.zpk2sos(zd, pd, kd)
    fmax_hz = max([abs(x) / TWO_PI for x in np.concatenate([z, p])] or [0.0])
    warnings = []
    if fmax_hz > fs / 10:
        warnings.append(
            f"the fastest pole/zero ({fmax_hz:.4g} Hz) is above fs/10 = {fs / 10:.4g} Hz: "
            "the discrete controller will deviate from the continuous one"
        )
    # check: the discrete and continuous responses at a few frequencies
    f_chk = np.array([1.0, 10.0, 100.0, 0.2 * fs])
    f_chk = f_chk[f_chk < fs / 2]
    _, hd = signal.sosfreqz(sos, worN=f_chk, fs=fs)
    s = 1j * TWO_PI * f_chk
    hc = k * np.prod(s[:, None] - z[None, :], axis=1) / np.prod(s[:, None] - p[None, :], axis=1)
    return {
        "format": "afmtune-sos/1",
        "description": "K_C·C₀(s)·D(s) (Eqs. 5–6), bilinear (Tustin)"
        + (f" pre-warped at {prewarp_hz:g} Hz" if prewarp_hz else ""),
        "sample_rate_hz": fs,
        "prewarp_hz": prewarp_hz,
        "sos": sos.tolist(),
        "sos_columns": ["b0", "b1", "b2", "a0", "a1", "a2"],
        "continuous": {
            "gain": k,
            "zeros_rad_s": [[float(x.real), float(x.imag)] for x in z],
            "poles_rad_s": [[float(x.real), float(x.imag)] for x in p],
        },
        "check": [
            {
                "freq_hz": float(f),
                "continuous_db": float(20 * np.log10(abs(c))),
                "discrete_db": float(20 * np.log10(abs(d))),
            }
            for f, c, d in zip(f_chk, hc, hd, strict=True)
        ],
        "warnings": warnings,
        "controller": controller,
    }


def sos_json(controller: dict, sample_rate_hz: float, prewarp_hz: float | None = None) -> bytes:
    return (
        json.dumps(controller_sos(controller, sample_rate_hz, prewarp_hz), indent=2) + "\n"
    ).encode()


def traces_csv(lines: Iterable[dict]) -> bytes:
    """CSV of the buffered stream lines: frame, line, t (s), x, x_opt, e_x (µm)."""
    buf = io.StringIO()
    buf.write("frame_id,line,mode,scan_rate_hz,t_s,x_um,x_opt_um,error_um\n")
    for ln in lines:
        x = np.asarray(ln.get("x_um", []), dtype=float)
        xo = np.asarray(ln.get("x_opt_um", []), dtype=float)
        e = np.asarray(ln.get("error_um", []), dtype=float)
        n = min(len(x), len(xo), len(e))
        if n == 0:
            continue
        t0 = float(ln.get("t0_s", 0.0) or 0.0)
        period = float(ln.get("line_period_s", 0.0) or 0.0)
        t = t0 + np.linspace(0.0, period, n, endpoint=False)
        head = f"{ln.get('frame_id', '')},{ln.get('line', '')},{ln.get('mode', '')},{ln.get('scan_rate_hz', '')}"
        for i in range(n):
            buf.write(f"{head},{t[i]:.9g},{x[i]:.7g},{xo[i]:.7g},{e[i]:.7g}\n")
    return buf.getvalue().encode()
