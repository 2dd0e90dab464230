"""Gain and phase margins of a loop known only at measured frequencies (FRD margins).

L(jω_k) = K_C·C₀(jω_k)·D(jω_k)·G_meas(jω_k) at the measured points ω_k. Between two
neighbouring points, ln|L| and the *unwrapped* phase ∠L are interpolated linearly in
ln ω. Every crossing is found, not only the first:

* phase crossovers — where the interpolated phase passes −180° + k·360°; the gain margin
  there is −20·log10|L| (dB). The upper gain margin (how far K_C may rise) is the smallest
  positive one, the lower gain margin (conditionally stable loops: how far K_C may fall)
  the largest negative one;
* gain crossovers — where the interpolated |L| passes 1; the phase margin there is
  ∠L + 180°, wrapped to (−180°, 180°]. The reported phase margin is the one of smallest
  magnitude (as :mod:`afmcore.loop_analysis` does).

These margins say how far the *measured* loop is from −1 at the measured points; that the
closed loop is stable at all is proven on the model (closed-loop poles). A crossing between
two points is found only if the phase (or magnitude) moves monotonically there: sparse data
across a sharp resonance can hide one, so the model's exact analysis is the primary proof.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FrdMargins", "frd_margins"]


@dataclass(frozen=True)
class FrdMargins:
    gain_margin_db: float  # +inf: no phase crossover with |L| < 1
    lower_gain_margin_db: float | None
    phase_margin_deg: float  # +inf: no gain crossover
    phase_crossovers: list = field(default_factory=list)  # [(freq_hz, margin_db)]
    gain_crossovers: list = field(default_factory=list)  # [(freq_hz, margin_deg)]

    def to_dict(self) -> dict:
        def fin(x):
            return None if x is None or not np.isfinite(x) else float(x)

        return {
            "gain_margin_db": fin(self.gain_margin_db),
            "lower_gain_margin_db": fin(self.lower_gain_margin_db),
            "phase_margin_deg": fin(self.phase_margin_deg),
            "phase_crossovers": [[float(f), float(m)] for f, m in self.phase_crossovers],
            "gain_crossovers": [[float(f), float(m)] for f, m in self.gain_crossovers],
        }


def _check(freq_hz, loop) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(freq_hz, dtype=float)
    L = np.asarray(loop, dtype=complex)
    if f.ndim != 1 or f.shape != L.shape or f.size < 2:
        raise ValueError("freq_hz: expected matching 1-D arrays of at least 2 points")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(L))):
        raise ValueError("loop: non-finite values")
    if not (np.all(f > 0) and np.all(np.diff(f) > 0)):
        raise ValueError("freq_hz: must be positive and strictly increasing")
    if np.any(L == 0):
        raise ValueError("loop: zero response has no phase")
    return f, L


def frd_margins(freq_hz, loop) -> FrdMargins:
    """Margins of the loop response ``loop`` = L(j2πf) sampled at ``freq_hz`` (see module)."""
    f, L = _check(freq_hz, loop)
    lf = np.log(f)
    lm = np.log(np.abs(L))
    ph = np.unwrap(np.angle(L))
    pcs: list[tuple[float, float]] = []
    gcs: list[tuple[float, float]] = []
    n = f.size
    for i in range(n - 1):
        a, b = ph[i], ph[i + 1]
        last = i == n - 2
        # phase crossovers: a + t(b − a) = (2m − 1)π, t ∈ [0, 1) (t = 1 only on the last)
        if a != b:
            lo, hi = min(a, b), max(a, b)
            m_lo = int(np.ceil((lo / np.pi + 1) / 2))
            m_hi = int(np.floor((hi / np.pi + 1) / 2))
            for m in range(m_lo, m_hi + 1):
                target = (2 * m - 1) * np.pi
                t = (target - a) / (b - a)
                if 0 <= t < 1 or (last and t == 1):
                    mag = lm[i] + t * (lm[i + 1] - lm[i])
                    fc = float(np.exp(lf[i] + t * (lf[i + 1] - lf[i])))
                    pcs.append((fc, float(-20 * mag / np.log(10))))
        # gain crossovers: ln|L| = 0
        c, d = lm[i], lm[i + 1]
        if (c > 0) != (d > 0) or c == 0 or (last and d == 0):
            if c == d:
                t = 0.0
            else:
                t = -c / (d - c)
            if 0 <= t < 1 or (last and t == 1):
                p = a + t * (b - a)
                pm = (np.degrees(p) + 180.0 + 180.0) % 360.0 - 180.0
                if pm == -180.0:
                    pm = 180.0
                gcs.append((float(np.exp(lf[i] + t * (lf[i + 1] - lf[i]))), float(pm)))
    upper = [m for _, m in pcs if m > 0]
    lower = [m for _, m in pcs if m <= 0]
    gm = min(upper) if upper else float("inf")
    lgm = max(lower) if lower else None
    pm = min((m for _, m in gcs), key=abs) if gcs else float("inf")
    return FrdMargins(float(gm), lgm, float(pm), pcs, gcs)
