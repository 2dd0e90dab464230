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
    # phase crossovers: ∠L = (2m − 1)π, i.e. κ = (∠L/π + 1)/2 passes an integer m; an
    # interval [i, i+1] owns the crossings with t ∈ [0, 1)
    kap = (ph / np.pi + 1.0) / 2.0
    ka, kb = kap[:-1], kap[1:]
    inc = kb > ka
    count = np.where(inc, np.ceil(kb) - np.ceil(ka), np.floor(ka) - np.floor(kb))
    pcs: list[tuple[float, float]] = []
    for i in np.flatnonzero(count > 0):
        if inc[i]:
            ms = range(int(np.ceil(ka[i])), int(np.ceil(kb[i])))
        else:
            ms = range(int(np.floor(ka[i])), int(np.floor(kb[i])), -1)
        for m in ms:
            t = (m - ka[i]) / (kb[i] - ka[i])
            mag = lm[i] + t * (lm[i + 1] - lm[i])
            fc = float(np.exp(lf[i] + t * (lf[i + 1] - lf[i])))
            pcs.append((fc, float(-20.0 * mag / np.log(10.0))))
    # gain crossovers: ln|L| changes sign (0 counts as the non-negative side)
    neg = lm < 0
    gcs: list[tuple[float, float]] = []
    for i in np.flatnonzero(neg[:-1] != neg[1:]):
        c, d = lm[i], lm[i + 1]
        t = -c / (d - c)
        p = ph[i] + t * (ph[i + 1] - ph[i])
        pm = (np.degrees(p) + 360.0) % 360.0 - 180.0
        if pm == -180.0:
            pm = 180.0
        gcs.append((float(np.exp(lf[i] + t * (lf[i + 1] - lf[i]))), float(pm)))
    upper = [m for _, m in pcs if m > 0]
    lower = [m for _, m in pcs if m <= 0]
    gm = min(upper) if upper else float("inf")
    lgm = max(lower) if lower else None
    pm = min((m for _, m in gcs), key=abs) if gcs else float("inf")
    return FrdMargins(float(gm), lgm, float(pm), pcs, gcs)
