"""Loop analysis of L(s) = K_C·C₀(s)·D(s)·G_x̂(s) (§3.1, Fig. 4), verified by closed-loop poles.

Why not ``control.margin()``: it reports one phase crossover, which is misleading for
loops whose phase crosses −180° several times. For the paper's C₀·G_x̂ it gives
−5.4 dB while the loop actually goes unstable at K_C ≈ 0.0077 (−42.3 dB).

Method. With s = ω₀·σ (ω₀ = 2π·1 kHz, for conditioning) write the loop shape
C₀·D·G = N(σ)/D(σ), deg N ≤ deg D. The closed-loop poles are the roots of the
characteristic polynomial P_k(σ) = D(σ) + k·N(σ); they depend continuously on k, so the
number of right-half-plane poles can change only at a real gain k where a pole lies *on*
the boundary of the left half-plane of the Riemann sphere, i.e.

1. on the imaginary axis, σ = jν with ν ≥ 0 (ν = 0 included): D(jν) + k·N(jν) = 0, so
   k = −D(jν)/N(jν) is real — ν is a phase crossover of the loop, a root of
   Im{D(jν)·N*(jν)} (found as polynomial roots, polished in the well-conditioned product
   form, plus a dense-grid sign-change search as a safety net);
2. at σ = ∞: a pole passes through infinity (from one side of the plane to the other)
   exactly where the degree of P_k drops. That happens only for a biproper loop
   (deg N = deg D), at k = −D_lead/N_lead = −1/L(∞); a strictly proper loop has
   none, since its leading coefficient is D's for every k.

Every such k > 0 is a boundary candidate (spurious candidates are harmless, they only split
an interval in two). Between consecutive candidates the RHP pole count is constant, so each
interval is classified by the closed-loop poles at one interior point (geometric mean of
its ends; half the first end, twice the last), and adjacent stable intervals are merged (a
candidate where a pole only touches the axis). A pole that sits on the axis for every k
(pole–zero cancellation on the axis) makes every interval unstable, as it should. The
result is the exact set of stabilizing K_C intervals, up to floating point near the
boundaries; closed-loop poles within a relative 1e-9 of the axis count as unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign
from afmcore.models import ZpkModel
from afmcore.units import TWO_PI, db
from afmcore.validation import check_finite_array, check_int, check_positive

__all__ = [
    "LoopAnalysis",
    "Crossover",
    "analyze_loop",
    "analyze_open_loop",
    "stable_gain_intervals",
    "closed_loop_poles_hz",
    "default_freq_hz",
]

_W0 = TWO_PI * 1000.0  # frequency scaling for polynomial work, rad/s
_STABILITY_TOL = 1e-9  # relative real-part tolerance (scaled units) for "on the axis"


def default_freq_hz(n_points: int = 2000, fmin_hz: float = 0.1, fmax_hz: float = 10e3):
    """Log-spaced grid for Bode plots (Fig. 4 spans well below 1 Hz to above 1 kHz)."""
    return np.logspace(np.log10(fmin_hz), np.log10(fmax_hz), n_points)


@dataclass(frozen=True)
class Crossover:
    """A gain or phase crossover of the loop at K_C."""

    freq_hz: float
    margin: float  # dB for phase crossovers (gain margin), degrees for gain crossovers

    def to_dict(self) -> dict:
        return {"freq_hz": self.freq_hz, "margin": self.margin}


@dataclass(frozen=True)
class LoopAnalysis:
    """Everything one slider move needs, for the loop L = K_C·C₀·D·G at the given K_C.

    * ``gain_margin_db`` — how far K_C can rise before the closed loop goes unstable
      (20·log10(K_C,max/K_C)), from closed-loop poles. Negative when the loop is already
      unstable and K_C must *drop* by that much.
    * ``lower_gain_margin_db`` — for a conditionally stable loop, how far K_C can fall
      (negative dB), or None.
    * ``phase_margin_deg`` — the smallest phase margin over all gain crossovers.
    * ``kc_range`` — the stabilizing interval of K_C that contains K_C (or the nearest one
      when K_C is unstable); ``kc_intervals`` lists them all.
    * ``closed_loop_dc_gain`` and ``bandwidth_hz`` — as Fig. 4 defines them: T(0) and the
      first frequency where |T| departs 3 dB from |T(0)|.
    """

    kc: float
    stable: bool
    freq_hz: np.ndarray
    open_loop: np.ndarray
    closed_loop: np.ndarray
    gain_margin_db: float
    gain_margin_freq_hz: float | None
    lower_gain_margin_db: float | None
    phase_margin_deg: float
    phase_margin_freq_hz: float | None
    kc_range: tuple[float, float] | None
    kc_intervals: list[tuple[float, float]]
    phase_crossovers: list[Crossover]
    gain_crossovers: list[Crossover]
    closed_loop_dc_gain: float
    bandwidth_hz: float | None
    closed_loop_poles_hz: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def kc_max(self) -> float:
        return self.kc_range[1] if self.kc_range else 0.0

    def to_dict(self, include_arrays: bool = True) -> dict:
        """Plain Python values. A non-finite number stays a float (∞: no bound); the JSON
        encoder (:func:`afmcore.jsonout.dumps`) writes it as null."""

        def num(x):
            return None if x is None else float(x)

        d = {
            "kc": self.kc,
            "stable": self.stable,
            "gain_margin_db": num(self.gain_margin_db),
            "gain_margin_freq_hz": num(self.gain_margin_freq_hz),
            "lower_gain_margin_db": num(self.lower_gain_margin_db),
            "phase_margin_deg": num(self.phase_margin_deg),
            "phase_margin_freq_hz": num(self.phase_margin_freq_hz),
            "kc_range": [num(self.kc_range[0]), num(self.kc_range[1])] if self.kc_range else None,
            "kc_max": num(self.kc_max),
            "kc_intervals": [[num(a), num(b)] for a, b in self.kc_intervals],
            "phase_crossovers": [c.to_dict() for c in self.phase_crossovers],
            "gain_crossovers": [c.to_dict() for c in self.gain_crossovers],
            "closed_loop_dc_gain": num(self.closed_loop_dc_gain),
            "bandwidth_hz": num(self.bandwidth_hz),
            "closed_loop_poles_hz": [
                [float(p.real), float(p.imag)] for p in self.closed_loop_poles_hz
            ],
            "notes": list(self.notes),
        }
        if include_arrays:
            d["bode"] = {
                "freq_hz": self.freq_hz.tolist(),
                "open_loop_mag_db": db(self.open_loop).tolist(),
                "open_loop_phase_deg": np.degrees(np.unwrap(np.angle(self.open_loop))).tolist(),
                "closed_loop_mag_db": db(self.closed_loop).tolist(),
                "closed_loop_phase_deg": np.degrees(np.unwrap(np.angle(self.closed_loop))).tolist(),
            }
        return d


# --- polynomial helpers (scaled variable σ = s/ω₀) ---------------------------------------


_POLY_CACHE: list = [None, None]  # last (shape, polys): one analysis asks several times


def _scaled_polys(shape: ZpkModel) -> tuple[np.ndarray, np.ndarray]:
    """N(σ), D(σ) of the loop shape in the scaled variable σ = s/ω₀ (real coefficients)."""
    cached_shape, cached = _POLY_CACHE
    if cached_shape is shape:
        return cached
    polys = _scaled_polys_uncached(shape)
    if not (np.all(np.isfinite(polys[0])) and np.all(np.isfinite(polys[1]))):
        raise ParameterError(
            "plant_sensor", "the loop's polynomial form is not finite (gain or roots out of range)"
        )
    _POLY_CACHE[:] = [shape, polys]
    return polys


def _scaled_polys_uncached(shape: ZpkModel) -> tuple[np.ndarray, np.ndarray]:
    z = shape.zeros_rad / _W0
    p = shape.poles_rad / _W0
    c = shape.gain * _W0 ** (len(z) - len(p))
    num = c * np.real(np.poly(z)) if len(z) else np.array([c])
    den = np.real(np.poly(p)) if len(p) else np.array([1.0])
    return np.atleast_1d(num), np.atleast_1d(den)


def _jw_poly(coeffs: np.ndarray) -> np.ndarray:
    """Coefficients (in ν) of P(jν) for a real polynomial P(σ), highest power first."""
    n = len(coeffs) - 1
    powers = np.arange(n, -1, -1)
    return coeffs * (1j**powers)


def _char_poly(num: np.ndarray, den: np.ndarray, k: float) -> np.ndarray:
    return np.polyadd(den, k * num)


def _max_real_scaled(num: np.ndarray, den: np.ndarray, k: float) -> float:
    r = np.roots(_char_poly(num, den, k))
    return float(np.max(r.real)) if len(r) else -np.inf


def _is_stable(num, den, k: float) -> bool:
    r = np.roots(_char_poly(num, den, k))
    if len(r) == 0:
        return True
    scale = max(1.0, float(np.max(np.abs(r))))
    return bool(np.max(r.real) < -_STABILITY_TOL * scale)


def _shape_response_rad(shape: ZpkModel, w: np.ndarray | float) -> np.ndarray | complex:
    """shape(jω) in the well-conditioned product form (ω in rad/s)."""
    if np.ndim(w) == 0:  # scalar path for root polishing: plain complex arithmetic
        s = 1j * float(w)
        v = complex(shape.gain)
        for z in shape.zeros_rad.tolist():
            v *= s - z
        for p in shape.poles_rad.tolist():
            v /= s - p
        return v
    s = 1j * np.asarray(w, dtype=float)
    out = np.full(s.shape, shape.gain, dtype=complex)
    for z in shape.zeros_rad:
        out *= s - z
    for p in shape.poles_rad:
        out /= s - p
    return out


def _phase_crossover_freqs_rad(shape: ZpkModel, grid_w: np.ndarray | None = None) -> np.ndarray:
    """All ω ≥ 0 where the loop shape is real (Im L(jω) = 0), including ω = 0."""
    num, den = _scaled_polys(shape)
    prod = np.polymul(_jw_poly(den), np.conj(_jw_poly(num)))
    im = np.imag(prod)
    im = np.trim_zeros(np.where(np.abs(im) > 1e-300, im, 0.0), "f")
    cands: list[float] = [0.0]
    if len(im) > 1:
        roots = np.roots(im)
        scale = np.maximum(1.0, np.abs(roots))
        real_roots = roots[(np.abs(roots.imag) < 1e-6 * scale) & (roots.real > 0)].real
        cands.extend((real_roots * _W0).tolist())

    def f(w):
        v = _shape_response_rad(shape, w)
        return v.imag / abs(v)

    polished = [0.0]
    for w in cands[1:]:
        # polish in the product form: bracket a sign change around the polynomial root
        lo, hi = w * (1 - 1e-4), w * (1 + 1e-4)
        try:
            if f(lo) * f(hi) < 0:
                w = brentq(f, lo, hi, xtol=1e-12 * w, maxiter=60)
        except ValueError:
            pass
        polished.append(w)
    # safety net: sign changes on a dense grid
    if grid_w is not None and len(grid_w) > 1:
        vals = _shape_response_rad(shape, grid_w)
        im_g = np.sign(vals.imag)
        idx = np.flatnonzero(im_g[:-1] * im_g[1:] < 0)
        for i in idx:
            a, b = grid_w[i], grid_w[i + 1]
            if not any(a <= w <= b for w in polished):
                try:
                    polished.append(brentq(f, a, b, xtol=1e-12 * b, maxiter=80))
                except ValueError:
                    pass
    return np.unique(np.asarray(polished))


def _interior_gain(lo: float, hi: float) -> float:
    """A gain strictly inside (lo, hi), far from both ends on a log scale."""
    if lo == 0.0:
        return hi / 2 if np.isfinite(hi) else 1.0
    if not np.isfinite(hi):
        return lo * 2
    return float(np.sqrt(lo) * np.sqrt(hi))  # no overflow for huge ends


def stable_gain_intervals(shape: ZpkModel, grid_w: np.ndarray | None = None):
    """Intervals (k_lo, k_hi) of loop gain k > 0 for which 1 + k·shape is stable.

    Boundaries are every k > 0 where a closed-loop pole crosses the imaginary axis (at a
    phase crossover of ``shape``, ω = 0 included) or passes through s = ∞ (a biproper
    ``shape``, at k = −1/shape(∞)); stability inside each interval is decided from the
    closed-loop poles (roots of D + k·N) at an interior gain (see the module docstring).
    ``k_hi`` may be ``inf``. Returns ``(intervals, crossover_freqs_hz, crossover_gains)``,
    sorted by gain; a crossing at s = ∞ has frequency ``inf``.
    """
    num, den = _scaled_polys(shape)
    w_pc = _phase_crossover_freqs_rad(shape, grid_w)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        vals = _shape_response_rad(shape, w_pc)
        k_cand = -1.0 / vals.real
    positive = np.isfinite(k_cand) & (k_cand > 0)
    # reported crossovers: the loop really is real there; boundaries: every candidate that
    # may be one (an extra boundary only splits an interval, a missing one would merge two)
    exact = positive & (np.abs(vals.imag) <= 1e-6 * np.abs(vals) + 1e-300)
    loose = positive & (np.abs(vals.imag) <= 1e-2 * np.abs(vals) + 1e-300)
    w_rep, k_rep = w_pc[exact], k_cand[exact]
    k_bounds = [k_cand[loose]]
    if len(num) == len(den):  # biproper: a pole passes through s = ∞ at k = −1/L(∞)
        k_inf = -den[0] / num[0]
        if np.isfinite(k_inf) and k_inf > 0:
            w_rep = np.append(w_rep, np.inf)
            k_rep = np.append(k_rep, k_inf)
            k_bounds.append([k_inf])
    order = np.argsort(k_rep, kind="stable")
    w_rep, k_rep = w_rep[order], k_rep[order]
    bounds = np.unique(np.concatenate(k_bounds))
    edges = np.concatenate([[0.0], bounds, [np.inf]])
    intervals: list[tuple[float, float]] = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        if _is_stable(num, den, _interior_gain(lo, hi)):
            if intervals and intervals[-1][1] == lo:
                intervals[-1] = (intervals[-1][0], float(hi))  # a pole only touched the axis
            else:
                intervals.append((float(lo), float(hi)))
    return intervals, w_rep / TWO_PI, k_rep


def closed_loop_poles_hz(shape: ZpkModel, k: float) -> np.ndarray:
    """Poles of k·shape/(1 + k·shape), in Hz (s/2π)."""
    num, den = _scaled_polys(shape)
    return np.roots(_char_poly(num, den, k)) * _W0 / TWO_PI


def _gain_crossovers_rad(shape: ZpkModel, k: float, grid_w: np.ndarray | None) -> np.ndarray:
    """All ω > 0 where |k·shape(jω)| = 1."""
    num, den = _scaled_polys(shape)
    jn, jd = _jw_poly(num), _jw_poly(den)
    p = np.real(np.polysub(k * k * np.polymul(jn, np.conj(jn)), np.polymul(jd, np.conj(jd))))
    p = np.trim_zeros(p, "f")
    out: list[float] = []

    def g(w):
        return math.log(k * abs(_shape_response_rad(shape, w)))

    if len(p) > 1:
        roots = np.roots(p)
        scale = np.maximum(1.0, np.abs(roots))
        for r in roots[(np.abs(roots.imag) < 1e-6 * scale) & (roots.real > 0)].real:
            w = r * _W0
            lo, hi = w * (1 - 1e-4), w * (1 + 1e-4)
            try:
                if g(lo) * g(hi) < 0:
                    w = brentq(g, lo, hi, xtol=1e-12 * w)
            except ValueError:
                pass
            out.append(w)
    if grid_w is not None and len(grid_w) > 1:
        lg = np.log(k * np.abs(_shape_response_rad(shape, grid_w)))
        idx = np.flatnonzero(np.sign(lg[:-1]) * np.sign(lg[1:]) < 0)
        for i in idx:
            a, b = grid_w[i], grid_w[i + 1]
            if not any(a <= w <= b for w in out):
                out.append(brentq(g, a, b, xtol=1e-12 * b))
    return np.unique(np.asarray(out, dtype=float))


def _bandwidth_hz(shape: ZpkModel, k: float, t0: complex, fmax_hz: float) -> float | None:
    """First frequency where |T| differs from |T(0)| by 3 dB (Fig. 4's ω_b)."""
    if not np.isfinite(t0) or t0 == 0:
        return None
    ref = db(t0)

    def dev(f):
        l_ = k * _shape_response_rad(shape, TWO_PI * np.asarray(f))
        t = l_ / (1 + l_)
        return np.abs(db(t) - ref) - 3.0

    grid = np.logspace(-4, np.log10(fmax_hz), 600)
    d = dev(grid)
    idx = np.flatnonzero(d >= 0)
    if len(idx) == 0:
        return None
    i = idx[0]
    if i == 0:
        return float(grid[0])
    return float(brentq(lambda f: float(dev(f)), grid[i - 1], grid[i], xtol=1e-9 * grid[i]))


def analyze_open_loop(
    shape: ZpkModel,
    kc: float = 1.0,
    freq_hz: np.ndarray | None = None,
) -> LoopAnalysis:
    """Analyse the unity-feedback loop kc·shape (shape = C₀·D·G, or any loop shape)."""
    check_positive(kc, "kc")
    if freq_hz is None:
        freq_hz = default_freq_hz()
    freq_hz = check_finite_array(freq_hz, "freq_hz", ndim=1, min_len=2)
    if not np.all(freq_hz > 0) or not np.all(np.diff(freq_hz) > 0):
        raise ParameterError("freq_hz", "must be positive and strictly increasing")
    notes: list[str] = []
    grid_w = TWO_PI * freq_hz
    lshape = _shape_response_rad(shape, grid_w)
    ol = kc * lshape
    with np.errstate(divide="ignore", invalid="ignore"):
        cl = ol / (1 + ol)

    intervals, pc_f, pc_k = stable_gain_intervals(shape, grid_w)
    poles = closed_loop_poles_hz(shape, kc)
    stable = any(lo < kc < hi for lo, hi in intervals)
    # interval containing kc, or the nearest one
    kc_range = None
    if intervals:
        if stable:
            kc_range = next((lo, hi) for lo, hi in intervals if lo < kc < hi)
        else:
            kc_range = min(
                intervals,
                key=lambda iv: min(abs(np.log(max(iv[0], 1e-300) / kc)), abs(np.log(iv[1] / kc))),
            )
    gm_db, gm_f, lgm_db = -np.inf, None, None
    if kc_range:
        lo, hi = kc_range
        if stable:
            gm_db = db(hi / kc) if np.isfinite(hi) else np.inf
            lgm_db = db(lo / kc) if lo > 0 else None
            edge = hi
        else:
            # the factor K_C must change by to reach the nearest stable interval
            edge = hi if hi < kc else lo
            gm_db = db(edge / kc)
        j = np.flatnonzero(np.isclose(pc_k, edge, rtol=1e-9))
        gm_f = float(pc_f[j[0]]) if len(j) else None
        if gm_f is not None and not np.isfinite(gm_f):
            gm_f = None
            notes.append(
                "the nearest K_C limit is where a closed-loop pole passes through s = ∞ "
                "(biproper loop, K_C·L(∞) = −1)"
            )
    else:
        notes.append("no K_C > 0 stabilizes this loop")

    pcs = [
        Crossover(float(f), float(20 * np.log10(k / kc)))
        for f, k in zip(pc_f, pc_k, strict=True)
        if np.isfinite(f)
    ]
    w_gc = _gain_crossovers_rad(shape, kc, grid_w)
    gcs = []
    for w in w_gc:
        ph = np.degrees(np.angle(kc * _shape_response_rad(shape, w)))
        pm = (ph + 180.0 + 180.0) % 360.0 - 180.0
        gcs.append(Crossover(float(w / TWO_PI), float(pm)))
    if gcs:
        worst = min(gcs, key=lambda c: abs(c.margin))
        pm_deg, pm_f = worst.margin, worst.freq_hz
    else:
        pm_deg, pm_f = np.inf, None

    with np.errstate(divide="ignore", invalid="ignore"):
        l0 = kc * _shape_response_rad(shape, np.zeros(1))[0]
    t0 = complex(l0 / (1 + l0)) if np.isfinite(l0) else 1.0 + 0j
    if not np.isfinite(l0):
        notes.append("loop has an integrator: closed-loop DC gain is 1")
    bw = _bandwidth_hz(shape, kc, t0, float(freq_hz[-1]) * 10) if stable else None
    if not stable:
        notes.append("closed loop is unstable at this K_C (closed-loop poles in the RHP)")
    return LoopAnalysis(
        kc=float(kc),
        stable=bool(stable),
        freq_hz=freq_hz,
        open_loop=ol,
        closed_loop=cl,
        gain_margin_db=float(gm_db),
        gain_margin_freq_hz=gm_f,
        lower_gain_margin_db=None if lgm_db is None else float(lgm_db),
        phase_margin_deg=float(pm_deg),
        phase_margin_freq_hz=pm_f,
        kc_range=kc_range,
        kc_intervals=intervals,
        phase_crossovers=pcs,
        gain_crossovers=gcs,
        closed_loop_dc_gain=float(np.real(t0)),
        bandwidth_hz=bw,
        closed_loop_poles_hz=poles,
        notes=notes,
    )


def analyze_loop(
    plant_sensor: ZpkModel,
    design: ControllerDesign,
    freq_hz: np.ndarray | None = None,
    n_points: int = 2000,
) -> LoopAnalysis:
    """Analyse L = K_C·C₀·D·G_x̂ for ``design`` on ``plant_sensor`` (V → sensor V, Eq. 1).

    ``freq_hz`` defaults to ``n_points`` log-spaced points from 0.1 Hz to 10 kHz.
    """
    if not isinstance(plant_sensor, ZpkModel):
        raise ParameterError("plant_sensor", "expected a ZpkModel")
    if not isinstance(design, ControllerDesign):
        raise ParameterError("design", "expected a ControllerDesign")
    if freq_hz is None:
        freq_hz = default_freq_hz(check_int(n_points, "n_points", 2, 200_000))
    shape = design.shape_model() * plant_sensor
    if design.kc == 0:
        raise ParameterError("kc", "must be > 0 for loop analysis")
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return analyze_open_loop(shape, design.kc, freq_hz)
    except np.linalg.LinAlgError as exc:
        raise ParameterError(
            "plant_sensor", f"loop analysis is numerically singular ({exc})"
        ) from None
