"""The K_C values the safety gate accepts, and the gain margin as a function of K_C.

The gate (:func:`server.safety.evaluate`) refuses a feedback controller whose closed loop
L = K_C·C₀·D·G_x̂ is unstable, or whose gain margin is below ``min_gain_margin_db``, or
whose phase margin is below ``min_phase_margin_deg``. The *stable* K_C range alone
(``kc_range`` of the analysis) is therefore not what the user may set: this module gives
the *accepted* range, the K_C where all three hold, from the same exact analysis
(:mod:`afmcore.loop_analysis`):

* stability and the gain margin depend on K_C only through the stabilizing intervals of
  the loop shape C₀·D·G_x̂ (K_C excluded): inside an interval (lo, hi) the gain margin is
  GM(K_C) = 20·log₁₀(hi/K_C) dB, so GM ≥ g ⇔ K_C ≤ hi·10^(−g/20) (exact);
* the phase margin is the smallest |PM| over all gain crossovers |K_C·L₀(jω)| = 1, found
  by the same exact analysis (:func:`afmcore.loop_analysis.analyze_open_loop`, cached by value): scanned on a log grid of K_C
  inside each interval, each change of the verdict located by bisection in log K_C to a
  relative 1e-4.

Everything here depends on the loop shape and the limits, not on K_C, so one result serves a
whole slider drag (:class:`server.live.Live` caches it per configuration).
"""

from __future__ import annotations

import math

import numpy as np

from afmcore.loop_analysis import analyze_open_loop, stable_gain_intervals
from afmcore.models import ZpkModel

__all__ = ["margin_policy", "phase_margin_deg", "gain_margin_db_at"]

SCAN_POINTS = 32  # K_C grid points per stabilizing interval (phase-margin scan)
BISECT_STEPS = 18  # bisection steps in log K_C per boundary (2⁻¹⁸ of the cell ≈ 1e-5 rel.)
CURVE_POINTS = 121


def phase_margin_deg(shape: ZpkModel, kc: float) -> float:
    """Smallest |phase margin| (°) over all gain crossovers of kc·shape; ∞ if none."""
    crossings = analyze_open_loop(shape, kc).gain_crossovers
    if not crossings:
        return math.inf
    return float(min(abs(((c.margin + 180.0) % 360.0) - 180.0) for c in crossings))


def gain_margin_db_at(intervals, kc: float) -> float:
    """The analysis' gain margin at ``kc`` from the stabilizing intervals: 20·log₁₀(hi/kc)
    inside an interval (∞ for an unbounded one); for an unstable ``kc`` the (negative or
    positive) dB to the nearest interval edge; −∞ when no K_C stabilizes."""
    for lo, hi in intervals:
        if lo < kc < hi:
            return math.inf if math.isinf(hi) else 20.0 * math.log10(hi / kc)
    if not intervals:
        return -math.inf
    edges = [e for iv in intervals for e in iv if e > 0 and math.isfinite(e)]
    if not edges:
        return -math.inf
    edge = min(edges, key=lambda e: abs(math.log(e / kc)))
    return 20.0 * math.log10(edge / kc)


def _accepted_intervals(shape, intervals, kc_bounds, min_gm_db, min_pm_deg):
    out: list[tuple[float, float]] = []
    kmin, kmax = kc_bounds
    for lo, hi in intervals:
        a = max(lo, kmin)
        b = min(hi, kmax)
        if math.isfinite(hi) and min_gm_db > 0:
            b = min(b, hi * 10 ** (-min_gm_db / 20.0))
        if not a < b:
            continue
        if min_pm_deg <= 0:
            out.append((a, b))
            continue

        def ok(k: float) -> bool:
            return phase_margin_deg(shape, k) >= min_pm_deg

        # strictly inside: the interval ends themselves are not stable
        la, lb = math.log(a), math.log(b)
        eps = 1e-9 * max(1.0, abs(la), abs(lb))
        grid = np.linspace(la + eps, lb - eps, SCAN_POINTS)
        flags = [ok(math.exp(x)) for x in grid]

        def edge(x0: float, x1: float) -> float:
            f0 = ok(math.exp(x0))
            for _ in range(BISECT_STEPS):
                xm = 0.5 * (x0 + x1)
                if ok(math.exp(xm)) == f0:
                    x0 = xm
                else:
                    x1 = xm
            return x0 if f0 else x1  # the accepted side of the boundary

        start = grid[0] if flags[0] else None
        for i in range(1, len(grid)):
            if flags[i] != flags[i - 1]:
                x = edge(grid[i - 1], grid[i])
                if flags[i]:
                    start = x
                else:
                    out.append((math.exp(start), math.exp(x)))
                    start = None
        if start is not None:
            out.append((math.exp(start), b))
    return out


def margin_policy(
    shape: ZpkModel,
    kc: float,
    *,
    min_gain_margin_db: float,
    min_phase_margin_deg: float,
    kc_bounds: tuple[float, float],
    feedback: bool = True,
) -> dict:
    """The accepted K_C interval(s) and the gain-margin curve for the loop shape ``shape``
    (C₀·D·G_x̂, K_C excluded).

    Returns ``kc_accepted_range`` (the accepted interval containing ``kc``, else the nearest
    one, else None), ``kc_accepted_intervals``, the policy (``min_gain_margin_db``,
    ``min_phase_margin_deg``) and ``gain_margin_curve`` = {kc, gain_margin_db} on a log grid
    around the stable range (for the plot of GM against K_C). In open loop (``feedback``
    False, mode "dc") no loop rule applies; the ranges are still those of closing the loop.
    """
    intervals = stable_gain_intervals(shape)[0]
    acc = _accepted_intervals(
        shape, intervals, kc_bounds, max(0.0, min_gain_margin_db), max(0.0, min_phase_margin_deg)
    )
    rng = None
    if acc:
        rng = next(((a, b) for a, b in acc if a <= kc <= b), None)
        if rng is None:
            rng = min(acc, key=lambda iv: min(abs(math.log(iv[0] / kc)), abs(math.log(iv[1] / kc))))
    finite_hi = [hi for _lo, hi in intervals if math.isfinite(hi)]
    centre = max(finite_hi) if finite_hi else kc
    k_lo = max(kc_bounds[0], min(centre, kc) * 1e-3)
    k_hi = min(kc_bounds[1], max(centre, kc) * 10.0)
    ks = np.logspace(math.log10(k_lo), math.log10(k_hi), CURVE_POINTS)
    gms = [gain_margin_db_at(intervals, float(k)) for k in ks]
    return {
        "kc_accepted_range": list(rng) if rng else None,
        "kc_accepted_intervals": [list(iv) for iv in acc],
        "policy": {
            "min_gain_margin_db": float(min_gain_margin_db),
            "min_phase_margin_deg": float(min_phase_margin_deg),
            "applies": bool(feedback),
        },
        "gain_margin_curve": {"kc": ks.tolist(), "gain_margin_db": gms},
    }
