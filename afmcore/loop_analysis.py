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
   Im{D(jν)·N*(jν)} = ν·q(ν²) (the real positive roots of q, found as polynomial roots,
   polished in the well-conditioned product form, plus a dense-grid sign-change search as
   a safety net);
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

Gain crossovers (|K·L(jω)| = 1, for the phase margin): |L(jν)|² = A(ν²)/B(ν²) with
A = |N|², B = |D|², so |L| is monotonic between the real roots of A'B − AB' (its extrema);
with the frequency grid merged in as further breakpoints, every crossover is a sign change
of log|K·L| between breakpoints (or beyond the last ones, towards |L(0)| and |L(∞)|) and is
solved by bracketing in the product form — no per-K polynomial roots.

Speed (issue 13 item 7): everything above except the K-dependent parts (closed-loop poles,
gain crossovers, bandwidth, the responses scaled by K) depends only on the loop shape and
the grid, and is cached keyed by *value* (gain and root bytes, grid bytes), so a K_C slider
move, the safety gate and the tuner's K_C sweeps reuse it; a changed plant or controller
is a different key. A new loop shape (a PID slider, the tuner's next candidate) is built
without model objects (C₀·D's roots straight from Eq. 5/6, the numbers of
``design.shape_model()``), with one response pass over the Bode, extremum and bandwidth
points, polynomial roots by LAPACK ``dgeev`` on the companion matrices (still five
eigenvalue problems: the phase and extremum polynomials, one interior gain per K_C interval
(batched), the poles at K_C, and C₀'s zeros), and bracketed root solves that start from the
grid's values.
"""

from __future__ import annotations

import cmath
import functools
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dgeev as _dgeev
from scipy.optimize import brentq

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign, PidParams
from afmcore.margins import (
    interval_margins_db,
    phase_margin_from_phase_deg,
    worst_phase_margin_deg,
)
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
      first frequency where |T| departs 3 dB from |T(0)| (up or down), by bracketing and
      root finding (not read off a grid).
    * ``closed_loop_peak_db``, ``closed_loop_peak_hz`` — the largest 20·log10(|T|/|T(0)|)
      (0 dB when |T| never rises above its DC value) and its frequency (None then); both
      None when the loop is unstable.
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
    closed_loop_peak_db: float | None = None
    closed_loop_peak_hz: float | None = None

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
            "closed_loop_peak_db": num(self.closed_loop_peak_db),
            "closed_loop_peak_hz": num(self.closed_loop_peak_hz),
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


# --- caches (keyed by value) -------------------------------------------------------------
#
# A slider move, the safety gate and the tuner analyse the same loop shape (same plant, same
# C₀·D) for many K_C. Everything that depends only on the shape (its polynomials, the phase
# crossovers, the stable K_C set, the magnitude extrema) and on the shape and the frequency
# grid (its response there) is computed once per *value*: the keys are the gain and the raw
# bytes of the roots (and of the grid), so a changed plant or controller never gets an old
# answer, and equal values built as new objects still hit. Entries are immutable (arrays
# read-only, per-call results are fresh copies); a small LRU bounds the memory.

_CACHE_MAX = 64
_cache: OrderedDict = OrderedDict()
_cache_lock = threading.Lock()


def _cached(key, build):
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    value = build()  # outside the lock: a concurrent duplicate build is harmless
    with _cache_lock:
        _cache[key] = value
        while len(_cache) > _CACHE_MAX:
            _cache.popitem(last=False)
    return value


def _cache_clear() -> None:
    """Forget every cached shape and grid (tests and the cold-path benchmark)."""
    with _cache_lock:
        _cache.clear()


def _model_key(m: ZpkModel) -> tuple:
    return (m.gain, m.zeros_hz.tobytes(), m.poles_hz.tobytes())


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


# --- polynomial helpers (scaled variable σ = s/ω₀, ν = ω/ω₀, u = ν²) -----------------------


def _poly_from_roots(roots: list[complex]) -> np.ndarray:
    """Real coefficients (highest power first) of ∏(σ − r) for conjugate-closed roots —
    ``np.real(np.poly(roots))``, multiplied out in Python (a few dozen complex products)."""
    c = [1.0 + 0j]
    for r in roots:
        c = [a - r * b for a, b in zip([*c, 0.0], [0.0, *c], strict=True)]
    return np.array([x.real for x in c])


def _scaled_polys_uncached(gain: float, zeros_rad, poles_rad) -> tuple[np.ndarray, np.ndarray]:
    z = (zeros_rad / _W0).tolist()
    p = (poles_rad / _W0).tolist()
    c = gain * _W0 ** (len(z) - len(p))
    return c * _poly_from_roots(z), _poly_from_roots(p)


def _pmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.convolve(a, b)


def _padd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if len(a) < len(b):
        a, b = b, a
    out = np.array(a, dtype=float)
    out[len(a) - len(b) :] += b
    return out


def _pder(p: np.ndarray) -> np.ndarray:
    n = len(p) - 1
    return p[:-1] * np.arange(n, 0, -1) if n >= 1 else np.zeros(1)


def _even_odd(coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P(jν) = Pe(ν²) + jν·Po(ν²) for a real P(σ): (Pe, Po) as polynomials in u = ν²
    (highest power first)."""
    a = coeffs[::-1]  # ascending powers of σ
    e = a[0::2].copy()
    o = a[1::2].copy()
    e[1::2] *= -1.0  # j^(2k) = (−1)^k
    o[1::2] *= -1.0  # j^(2k+1) = j·(−1)^k
    return e[::-1], (o[::-1] if len(o) else np.zeros(1))


def _bracketed_root(f, a: float, b: float, fa: float, fb: float, xtol: float) -> float:
    """A root of f in [a, b] to within xtol, given fa = f(a) and fb = f(b) of opposite signs
    (or one of them zero): regula falsi with the Anderson–Björck step, which keeps the
    bracket and converges superlinearly for a smooth f; it stops when the bracket or the last
    step is below xtol. The known end values save the two evaluations ``brentq`` spends on
    them (it remains the fallback should the iteration not settle)."""
    if fa == 0.0:
        return a
    if fb == 0.0:
        return b
    a0, b0 = a, b
    for _ in range(40):
        c = b - fb * (b - a) / (fb - fa)
        lo, hi = (a, b) if a < b else (b, a)
        if abs(c - b) <= 0.5 * xtol or hi - lo <= xtol:
            return c if lo <= c <= hi else b
        if not lo < c < hi:  # rounding at an end of the bracket: bisect
            c = 0.5 * (a + b)
        fc = f(c)
        if fc == 0.0:
            return c
        if (fc < 0.0) != (fb < 0.0):  # the root lies between c and b: b becomes the far end
            a, fa = b, fb
        else:  # a stays the far end; Anderson–Björck scaling of its value
            m = 1.0 - fc / fb
            fa *= m if m > 0.0 else 0.5
        b, fb = c, fc
    lo, hi = (a0, b0) if a0 < b0 else (b0, a0)
    return brentq(f, lo, hi, xtol=xtol, maxiter=200)


def _sorted_unique(values: list[float]) -> np.ndarray:
    """``np.unique`` of a handful of finite floats (as a float array)."""
    return np.array(sorted(set(values)), dtype=float)


def _trim(p: np.ndarray) -> np.ndarray:
    nz = np.flatnonzero(p)
    return p[nz[0] :] if len(nz) else p[-1:]


def _companions(c: np.ndarray) -> np.ndarray:
    """The companion matrix of each row of ``c`` (highest power first, nonzero first
    coefficient), as ``np.roots`` builds it: first row −c[1:]/c[0], ones on the
    subdiagonal. Shape (rows, m, m) for degree m."""
    k, m = c.shape[0], c.shape[1] - 1
    flat = np.zeros((k, m * m))
    flat[:, :m] = -c[:, 1:] / c[:, :1]
    flat[:, m :: m + 1] = 1.0  # the subdiagonal, as np.diag(np.ones(m - 1), -1)
    return flat.reshape(k, m, m)


def _roots(p: np.ndarray) -> np.ndarray:
    """``np.roots(p)``, the same numbers (eigenvalues of the same companion matrix), without
    its per-call overhead in the regular case (a nonzero first and last coefficient)."""
    if len(p) < 3 or p[0] == 0 or p[-1] == 0:
        return np.roots(p)
    return np.linalg.eigvals(_companions(p[None, :])[0])


def _poly_roots(p: np.ndarray) -> np.ndarray:
    """Roots of p (highest power first; nonzero first and last coefficients) as complex
    eigenvalues of its companion matrix, by LAPACK's dgeev directly (no wrapper checks; the
    numbers of ``np.roots`` up to rounding)."""
    if not np.isfinite(p).all():
        raise np.linalg.LinAlgError("the polynomial has non-finite coefficients")
    a = np.asfortranarray(_companions(p[None, :])[0])  # LAPACK's order: no copy inside
    wr, wi, _, _, info = _dgeev(a, compute_vl=0, compute_vr=0)
    if info != 0:
        raise np.linalg.LinAlgError("eigenvalues did not converge")
    return wr + 1j * wi


def _positive_real_roots_nu(poly_u: np.ndarray, tol: float) -> np.ndarray:
    """ν > 0 with poly_u(ν²) = 0: the roots u of poly_u mapped to ν = √u and kept when
    |Im ν| < tol·max(1, |ν|) and Re ν > 0 (the criterion on the roots in ν)."""
    p = _trim(poly_u)
    if len(p) < 2:
        return np.zeros(0)
    nu = np.sqrt(_poly_roots(p) if p[-1] != 0 else _roots(p).astype(complex))
    keep = (np.abs(nu.imag) < tol * np.maximum(1.0, np.abs(nu))) & (nu.real > 0)
    return nu[keep].real


class _Shape:
    """What depends on the loop shape only (immutable once built)."""

    __slots__ = (
        "gain",
        "zl",
        "pl",
        "num",
        "den",
        "k_inf",
        "w_poly",
        "w_extrema",
        "l0",
        "abs_inf",
        "abs_0",
    )

    def __init__(self, gain: float, zeros_rad: np.ndarray, poles_rad: np.ndarray):
        self.gain = complex(gain)
        self.zl = zeros_rad.tolist()
        self.pl = poles_rad.tolist()
        num, den = _scaled_polys_uncached(gain, zeros_rad, poles_rad)
        if not (np.isfinite(num).all() and np.isfinite(den).all()):
            raise ParameterError(
                "plant_sensor",
                "the loop's polynomial form is not finite (gain or roots out of range)",
            )
        self.num, self.den = _readonly(num), _readonly(den)
        self.k_inf = None
        if len(num) == len(den):  # biproper: a pole passes through s = ∞ at k = −1/L(∞)
            k_inf = -den[0] / num[0]
            if np.isfinite(k_inf) and k_inf > 0:
                self.k_inf = float(k_inf)
        # |N|², |D|² and N·D must be representable (as the polynomial forms were before they
        # were normalised): beyond that the loop is numerically absurd (a clear error)
        mn, md = float(np.abs(num).max()), float(np.abs(den).max())
        if not (math.isfinite(mn * mn) and math.isfinite(md * md) and math.isfinite(mn * md)):
            raise np.linalg.LinAlgError("the loop's polynomial products overflow")
        # root-finding polynomials, normalised (their roots do not depend on the scale)
        ne, no = _even_odd(num / mn)
        de, do = _even_odd(den / md)
        # Im{D(jν)·N*(jν)} = ν·(Do·Ne − De·No)(ν²): phase crossovers (plus ν = 0)
        q = _padd(_pmul(do, ne), -_pmul(de, no))
        self.w_poly = _readonly(self._polish_phase(_positive_real_roots_nu(q, 1e-6) * _W0))
        # |N|², |D|² in u; extrema of |shape|² = A/B: roots of A'·B − A·B' (u > 0). Between
        # consecutive extrema |shape(jω)| is monotonic, so each gain crossover is bracketed.
        a_ = _padd(_pmul(ne, ne), np.append(_pmul(no, no), 0.0))  # Ne² + u·No²
        b_ = _padd(_pmul(de, de), np.append(_pmul(do, do), 0.0))
        a_, b_ = a_ / np.abs(a_).max(), b_ / np.abs(b_).max()
        dq = _padd(_pmul(_pder(a_), b_), -_pmul(a_, _pder(b_)))
        try:
            ext = _positive_real_roots_nu(dq, 0.05)  # generous: extra breakpoints are harmless
        except np.linalg.LinAlgError:  # absurd scaling: fall back to the grid breakpoints
            ext = np.zeros(0)
        self.w_extrema = _readonly(_sorted_unique([*ext.tolist(), 1.0]) * _W0)
        self.l0 = self.at(0.0)  # not finite with an integrator
        self.abs_inf = abs(num[0] / den[0]) if len(num) == len(den) else 0.0
        # lim_{ω→0} |shape(jω)|: ∞ with an integrator, 0 with a zero at the origin
        z_nz = [abs(z) for z in self.zl if z != 0]
        p_nz = [abs(p) for p in self.pl if p != 0]
        z0, p0 = len(self.zl) - len(z_nz), len(self.pl) - len(p_nz)
        if p0 > z0:
            self.abs_0 = math.inf
        elif z0 > p0:
            self.abs_0 = 0.0
        else:
            lg = math.log(abs(gain)) + math.fsum(map(math.log, z_nz))
            lg -= math.fsum(map(math.log, p_nz))
            self.abs_0 = math.exp(min(lg, 700.0))

    # evaluation in the well-conditioned product form (ω in rad/s)
    def at(self, w: float) -> complex:
        s = 1j * w
        v = self.gain
        for z in self.zl:
            v *= s - z
        try:
            for p in self.pl:
                v /= s - p
        except ZeroDivisionError:  # on a pole (numpy would give inf/nan)
            return complex(math.inf, math.nan)
        return v

    def response(self, w: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(w, dtype=float)
        n = np.full(s.shape, self.gain, dtype=complex)
        d = np.ones(s.shape, dtype=complex)
        tmp = np.empty_like(s)
        for z in self.zl:
            np.subtract(s, z, out=tmp)
            n *= tmp
        for p in self.pl:
            np.subtract(s, p, out=tmp)
            d *= tmp
        out = n / d
        bad = ~np.isfinite(out)
        if bad.any():  # n or d overflowed there: interleave (the slow way) at those points
            sb = s[bad]
            v = np.full(sb.shape, self.gain, dtype=complex)
            for z in self.zl:
                v *= sb - z
            for p in self.pl:
                v /= sb - p
            out[bad] = v
        return out

    def at_many(self, w: np.ndarray) -> np.ndarray:
        """:meth:`at` at a few frequencies (cheaper than :meth:`response` for a handful)."""
        return np.array([self.at(x) for x in w.tolist()], dtype=complex)

    def _im_rel(self, w: float) -> float:
        v = self.at(w)
        a = abs(v)
        return v.imag / a if a else 0.0

    def _polish_phase(self, cands: np.ndarray) -> np.ndarray:
        """Polish polynomial phase-crossover roots in the product form (a sign change of
        Im L/|L| within ±1e-4 relative; otherwise the root is kept as it is)."""
        out = []
        f = self._im_rel
        for w in cands.tolist():
            lo, hi = w * (1 - 1e-4), w * (1 + 1e-4)
            flo, fhi = f(lo), f(hi)
            if flo * fhi < 0:
                w = _bracketed_root(f, lo, hi, flo, fhi, 1e-12 * w)
            out.append(w)
        return np.asarray(out, dtype=float)


def _shape_data_of(key: tuple) -> _Shape:
    """The shape data for a model key (gain, zeros_hz bytes, poles_hz bytes)."""

    def build():
        z = np.frombuffer(key[1], dtype=complex) * TWO_PI
        p = np.frombuffer(key[2], dtype=complex) * TWO_PI
        return _Shape(key[0], z, p)

    return _cached(("shape", *key), build)


def _shape_data(shape: ZpkModel) -> _Shape:
    return _shape_data_of(_model_key(shape))


def _scaled_polys(shape: ZpkModel) -> tuple[np.ndarray, np.ndarray]:
    """N(σ), D(σ) of the loop shape in the scaled variable σ = s/ω₀ (real coefficients)."""
    sd = _shape_data(shape)
    return sd.num, sd.den


def _shape_response_rad(shape: ZpkModel, w: np.ndarray | float) -> np.ndarray | complex:
    """shape(jω) in the well-conditioned product form (ω in rad/s)."""
    sd = _shape_data(shape)
    if np.ndim(w) == 0:
        return sd.at(float(w))
    return sd.response(w)


def _roots_rows(c: np.ndarray) -> list[np.ndarray]:
    """Roots of each row of c (highest power first), exactly as ``np.roots`` computes them
    (companion-matrix eigenvalues), with one batched eigenvalue call for the regular rows."""
    m_, n1 = c.shape
    out: list = [None] * m_
    regular = np.flatnonzero((c[:, 0] != 0) & (c[:, -1] != 0) & np.isfinite(c).all(axis=1))
    if n1 >= 2 and len(regular):
        ev = np.linalg.eigvals(_companions(c[regular]))
        for i, r in zip(regular.tolist(), ev, strict=True):
            out[i] = r
    for i in range(m_):
        if out[i] is None:
            out[i] = np.roots(c[i])
    return out


def _stable_rows(num: np.ndarray, den: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """Closed-loop stability (roots of D + k·N, relative tolerance) for each k in ks."""
    pad = np.concatenate([np.zeros(len(den) - len(num)), num])
    c = den[None, :] + ks[:, None] * pad[None, :]
    res = np.zeros(len(ks), bool)
    for i, r in enumerate(_roots_rows(c)):
        if len(r) == 0:
            res[i] = True
            continue
        scale = max(1.0, float(np.abs(r).max()))
        res[i] = bool(r.real.max() < -_STABILITY_TOL * scale)
    return res


def _char_poly(num: np.ndarray, den: np.ndarray, k: float) -> np.ndarray:
    return np.polyadd(den, k * num)


def _phase_crossings(sd: _Shape, grid_w: np.ndarray | None, grid_resp) -> np.ndarray:
    """All ω ≥ 0 where the loop shape is real (Im L(jω) = 0), including ω = 0: the real
    roots of Im{D(jν)·N*(jν)}/ν (a polynomial in ν², polished in the product form), plus a
    sign-change search of Im L on the grid as a safety net."""
    polished = np.concatenate([[0.0], sd.w_poly])
    if grid_w is not None and len(grid_w) > 1:
        sg = np.sign(grid_resp.imag)
        idx = np.flatnonzero(sg[:-1] * sg[1:] < 0)
        if len(idx):
            known = np.sort(polished)
            a, b = grid_w[idx], grid_w[idx + 1]
            j = np.searchsorted(known, a, side="left")
            inside = (j < len(known)) & (known[np.minimum(j, len(known) - 1)] <= b)
            extra = []
            for ai, bi in zip(a[~inside].tolist(), b[~inside].tolist(), strict=True):
                try:
                    extra.append(brentq(sd._im_rel, ai, bi, xtol=1e-12 * bi, maxiter=80))
                except (ValueError, RuntimeError):
                    pass
            if extra:
                polished = np.concatenate([polished, extra])
    return _sorted_unique(polished.tolist())


def _phase_crossover_freqs_rad(shape: ZpkModel, grid_w: np.ndarray | None = None) -> np.ndarray:
    """All ω ≥ 0 where the loop shape is real (Im L(jω) = 0), including ω = 0."""
    sd = _shape_data(shape)
    resp = None if grid_w is None else sd.response(grid_w)
    return _phase_crossings(sd, grid_w, resp)


def _interior_gain(lo: float, hi: float) -> float:
    """A gain strictly inside (lo, hi), far from both ends on a log scale."""
    if lo == 0.0:
        return hi / 2 if math.isfinite(hi) else 1.0
    if not math.isfinite(hi):
        return lo * 2
    return float(np.sqrt(lo) * np.sqrt(hi))  # no overflow for huge ends


def _stable_set(sd: _Shape, grid_w: np.ndarray | None, grid_resp):
    """(intervals, crossover frequencies in Hz, crossover gains) — see stable_gain_intervals."""
    w_pc = _phase_crossings(sd, grid_w, grid_resp)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        vals = sd.at_many(w_pc)
        k_cand = -1.0 / vals.real
    positive = np.isfinite(k_cand) & (k_cand > 0)
    # reported crossovers: the loop really is real there; boundaries: every candidate that
    # may be one (an extra boundary only splits an interval, a missing one would merge two)
    exact = positive & (np.abs(vals.imag) <= 1e-6 * np.abs(vals) + 1e-300)
    loose = positive & (np.abs(vals.imag) <= 1e-2 * np.abs(vals) + 1e-300)
    w_rep, k_rep = w_pc[exact], k_cand[exact]
    k_bounds = [k_cand[loose]]
    if sd.k_inf is not None:
        w_rep = np.append(w_rep, np.inf)
        k_rep = np.append(k_rep, sd.k_inf)
        k_bounds.append([sd.k_inf])
    order = np.argsort(k_rep, kind="stable")
    w_rep, k_rep = w_rep[order], k_rep[order]
    bounds = _sorted_unique(np.concatenate(k_bounds).tolist())
    edges = np.concatenate([[0.0], bounds, [np.inf]])
    lows, highs = edges[:-1], edges[1:]
    tests = np.array([_interior_gain(lo, hi) for lo, hi in zip(lows, highs, strict=True)])
    ok = _stable_rows(sd.num, sd.den, tests)
    intervals: list[tuple[float, float]] = []
    for lo, hi, s in zip(lows.tolist(), highs.tolist(), ok.tolist(), strict=True):
        if s:
            if intervals and intervals[-1][1] == lo:
                intervals[-1] = (intervals[-1][0], float(hi))  # a pole only touched the axis
            else:
                intervals.append((float(lo), float(hi)))
    return intervals, w_rep / TWO_PI, k_rep


def stable_gain_intervals(shape: ZpkModel, grid_w: np.ndarray | None = None):
    """Intervals (k_lo, k_hi) of loop gain k > 0 for which 1 + k·shape is stable.

    Boundaries are every k > 0 where a closed-loop pole crosses the imaginary axis (at a
    phase crossover of ``shape``, ω = 0 included) or passes through s = ∞ (a biproper
    ``shape``, at k = −1/shape(∞)); stability inside each interval is decided from the
    closed-loop poles (roots of D + k·N) at an interior gain (see the module docstring).
    ``k_hi`` may be ``inf``. Returns ``(intervals, crossover_freqs_hz, crossover_gains)``,
    sorted by gain; a crossing at s = ∞ has frequency ``inf``.
    """
    sd = _shape_data(shape)
    resp = None
    if grid_w is not None:
        grid_w = np.asarray(grid_w, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            resp = sd.response(grid_w)
    return _stable_set(sd, grid_w, resp)


def closed_loop_poles_hz(shape: ZpkModel, k: float) -> np.ndarray:
    """Poles of k·shape/(1 + k·shape), in Hz (s/2π)."""
    sd = _shape_data(shape)
    return _roots(_char_poly(sd.num, sd.den, k)) * _W0 / TWO_PI


class _Grid:
    """What depends on the loop shape and the frequency grid (immutable once built)."""

    __slots__ = ("sd", "resp", "intervals", "pc_f", "pc_k", "bp", "log_bp", "bw_f", "bw_resp")

    def __init__(self, sd: _Shape, freq_hz: np.ndarray):
        # freq_hz is positive and strictly increasing (_check_freq, or the default grid)
        self.sd = sd
        grid_w = TWO_PI * np.asarray(freq_hz, dtype=float)
        ext = sd.w_extrema
        self.bw_f = _bandwidth_grid_hz(float(freq_hz[-1]))
        n, m = len(grid_w), len(ext)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # one pass over the Bode grid, the magnitude extrema and the bandwidth grid
            resp = sd.response(np.concatenate([grid_w, ext, TWO_PI * self.bw_f]))
            self.resp = _readonly(resp[:n])
            self.bw_resp = _readonly(resp[n + m :])
            self.intervals, pc_f, pc_k = _stable_set(sd, grid_w, self.resp)
            self.pc_f, self.pc_k = _readonly(pc_f), _readonly(pc_k)
            # gain-crossover breakpoints: the grid with the magnitude extrema merged in (an
            # extremum on a grid point is that point)
            pos = np.searchsorted(grid_w, ext)
            new = grid_w[np.minimum(pos, n - 1)] != ext
            at = pos[new] + np.arange(np.count_nonzero(new))  # their places in the merge
            on_grid = np.ones(n + len(at), dtype=bool)
            on_grid[at] = False
            bp = np.empty(len(on_grid))
            bp[on_grid], bp[at] = grid_w, ext[new]
            mag = np.empty(len(on_grid))
            mag[on_grid], mag[at] = np.abs(self.resp), np.abs(resp[n : n + m][new])
            self.bp = _readonly(bp)
            self.log_bp = _readonly(np.log(np.clip(mag, 1e-300, 1e300)))


@functools.lru_cache(maxsize=8)
def _bandwidth_grid_hz(fmax_hz: float) -> np.ndarray:
    """The grid the −3 dB search scans: 600 log-spaced points, 1e-4 Hz to 10× the top of the
    Bode grid."""
    return _readonly(np.logspace(-4, np.log10(fmax_hz * 10), 600))


def _grid_data(mkey: tuple, freq_hz: np.ndarray) -> _Grid:
    key = ("grid", *mkey, freq_hz.dtype.str, freq_hz.tobytes())
    return _cached(key, lambda: _Grid(_shape_data_of(mkey), freq_hz))


def _limit_sign(mag: float, k: float) -> float:
    """Sign of log(k·mag) for a limit magnitude mag ∈ [0, ∞] (0 when undefined)."""
    if math.isnan(mag):
        return 0.0
    if mag == 0:
        return -1.0
    if math.isinf(mag):
        return 1.0
    return float(np.sign(math.log(k * mag)))


def _gain_crossings(gd: _Grid, k: float) -> np.ndarray:
    """All ω > 0 where |k·shape(jω)| = 1.

    |shape(jω)| is monotonic between consecutive breakpoints (its extrema, the roots of
    d|shape|²/dν² — a polynomial in ν² — merged with the grid), so every crossing is a sign
    change of log|k·shape| between breakpoints, or beyond the first/last one towards the
    limits at ω → 0 and ω → ∞; each is solved by bracketing (brentq) in the product form.
    """
    sd = gd.sd

    def g(w):
        return math.log(min(max(k * abs(sd.at(w)), 1e-300), 1e300))

    v = gd.log_bp + math.log(k)
    sg = np.sign(v)
    idx = np.flatnonzero(sg[:-1] * sg[1:] < 0)
    bp = gd.bp
    # the grid's values of log|k·shape| start each bracket (the same numbers up to rounding)
    out = [
        _bracketed_root(g, a, b, fa, fb, 1e-12 * b)
        for a, b, fa, fb in zip(
            bp[idx].tolist(),
            bp[idx + 1].tolist(),
            v[idx].tolist(),
            v[idx + 1].tolist(),
            strict=True,
        )
    ]
    # below the first breakpoint, towards |shape(0)| (∞ with an integrator)
    s0 = _limit_sign(sd.abs_0, k)
    if s0 != 0 and sg[0] != 0 and s0 != sg[0]:
        hi, a = float(bp[0]), float(bp[0])
        for _ in range(100):
            a /= 8.0
            if np.sign(g(a)) == s0:
                out.append(_bracketed_root(g, a, hi, g(a), g(hi), 1e-12 * hi))
                break
            hi = a
    # above the last breakpoint, towards |shape(∞)|
    s_inf = _limit_sign(sd.abs_inf, k)
    if s_inf != 0 and sg[-1] != 0 and s_inf != sg[-1]:
        lo, b = float(bp[-1]), float(bp[-1])
        for _ in range(100):
            b *= 8.0
            if np.sign(g(b)) == s_inf:
                out.append(_bracketed_root(g, lo, b, g(lo), g(b), 1e-12 * b))
                break
            lo = b
    return _sorted_unique(out)


def _closed_loop_extrema_hz(sd: _Shape, k: float) -> np.ndarray:
    """The ω > 0 (Hz) where |T(jω)|, T = k·N/(D + k·N), has an extremum: the roots u = ν²
    of A'·C − A·C' with A = |N(jν)|², C = |(D + k·N)(jν)|² (as for |shape|'s extrema)."""
    num = k * np.asarray(sd.num)
    cl = _padd(np.asarray(sd.den), num)
    ne, no = _even_odd(num / np.abs(num).max())
    ce, co = _even_odd(cl / np.abs(cl).max())
    a_ = _padd(_pmul(ne, ne), np.append(_pmul(no, no), 0.0))
    c_ = _padd(_pmul(ce, ce), np.append(_pmul(co, co), 0.0))
    a_, c_ = a_ / np.abs(a_).max(), c_ / np.abs(c_).max()
    try:
        ext = _positive_real_roots_nu(_padd(_pmul(_pder(a_), c_), -_pmul(a_, _pder(c_))), 0.05)
    except np.linalg.LinAlgError:
        ext = np.zeros(0)
    return ext * _W0 / TWO_PI


def _bandwidth_and_peak(
    gd: _Grid, k: float, t0: complex, poles_hz: np.ndarray | None = None
) -> tuple[float | None, float | None, float | None]:
    """Fig. 4's ω_b and the closed-loop peak: ``(bandwidth_hz, peak_db, peak_hz)``.

    * bandwidth — the first frequency where |T(jω)| differs from |T(0)| by 3 dB (up *or*
      down, §3.1: "at which the closed-loop gain changes by 3 dB from the DC gain").
      The deviation d(f) = |20·log10|T(j2πf)/T(0)|| − 3 dB is evaluated on breakpoints: the
      600-point bandwidth grid, the exact extrema of |T| (roots of a polynomial in ω², so
      a narrow peak between grid points is never stepped over) and the closed-loop poles'
      frequencies (|p| and Im p, where a lightly damped pole makes |T| change fastest).
      The first breakpoint with d ≥ 0 brackets the crossing with its predecessor (d < 0),
      and the crossing is solved to a relative 1e-9 by bracketed root finding — exact up
      to rounding, not read off the grid.
    * peak — max over those breakpoints of 20·log10(|T|/|T(0)|) (dB, ≥ 0 when |T| never
      rises above |T(0)|, i.e. 0 dB at f → 0) and where it is (Hz; None when the maximum
      is the DC value itself). Between consecutive extrema |T| is monotonic, so the
      maximum over the extrema and the ends is the exact peak.
    """
    if not cmath.isfinite(t0) or t0 == 0:
        return None, None, None
    ref = 20.0 * math.log10(abs(t0))
    l_ = k * gd.bw_resp
    tdb = db(l_ / (1 + l_)) - ref
    grid = gd.bw_f
    sd = gd.sd

    def rel_db(f):
        lf = k * sd.at(TWO_PI * f)
        at = abs(lf / (1 + lf))
        return 20.0 * math.log10(at) - ref if at > 0 else -math.inf

    def dev(f):
        return abs(rel_db(f)) - 3.0

    extra = _closed_loop_extrema_hz(sd, k).tolist()
    if poles_hz is not None and len(poles_hz):
        p = np.asarray(poles_hz)
        extra += np.abs(p[p.imag >= 0]).tolist() + p.imag[p.imag > 0].tolist()
    ext = np.array([f for f in extra if grid[0] < f < grid[-1] and math.isfinite(f)])
    if ext.size:
        order = np.argsort(np.concatenate([grid, ext]), kind="stable")
        grid = np.concatenate([grid, ext])[order]
        tdb = np.concatenate([tdb, [rel_db(f) for f in ext.tolist()]])[order]
    d = np.abs(tdb) - 3.0
    j = int(np.argmax(tdb))
    peak_db = float(max(tdb[j], 0.0))
    peak_hz = float(grid[j]) if tdb[j] > 0 else None
    idx = np.flatnonzero(d >= 0)
    if len(idx) == 0:
        return None, peak_db, peak_hz
    i = int(idx[0])
    if i == 0:
        return float(grid[0]), peak_db, peak_hz
    b = float(grid[i])
    bw = float(_bracketed_root(dev, float(grid[i - 1]), b, float(d[i - 1]), float(d[i]), 1e-9 * b))
    return bw, peak_db, peak_hz


def _bandwidth_hz(gd: _Grid, k: float, t0: complex, poles_hz=None) -> float | None:
    """Fig. 4's ω_b (see :func:`_bandwidth_and_peak`)."""
    return _bandwidth_and_peak(gd, k, t0, poles_hz)[0]


def _check_freq(freq_hz) -> np.ndarray:
    freq_hz = check_finite_array(freq_hz, "freq_hz", ndim=1, min_len=2)
    if not np.all(freq_hz > 0) or not np.all(np.diff(freq_hz) > 0):
        raise ParameterError("freq_hz", "must be positive and strictly increasing")
    return freq_hz


@functools.lru_cache(maxsize=8)
def _default_grid(n_points: int) -> np.ndarray:
    return _readonly(default_freq_hz(n_points))


def analyze_open_loop(
    shape: ZpkModel,
    kc: float = 1.0,
    freq_hz: np.ndarray | None = None,
) -> LoopAnalysis:
    """Analyse the unity-feedback loop kc·shape (shape = C₀·D·G, or any loop shape)."""
    check_positive(kc, "kc")
    freq_hz = _default_grid(2000).copy() if freq_hz is None else _check_freq(freq_hz)
    return _open_loop(_model_key(shape), kc, freq_hz)


def _open_loop(mkey: tuple, kc: float, freq_hz: np.ndarray) -> LoopAnalysis:
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _analyze(_grid_data(mkey, freq_hz), float(kc), freq_hz)


def _analyze(gd: _Grid, kc: float, freq_hz: np.ndarray) -> LoopAnalysis:
    sd = gd.sd
    notes: list[str] = []
    ol = kc * gd.resp
    cl = ol / (1 + ol)
    intervals = list(gd.intervals)
    pc_f, pc_k = gd.pc_f, gd.pc_k
    char = _char_poly(sd.num, sd.den, kc)
    regular = len(char) > 1 and char[0] != 0 and char[-1] != 0
    poles = (_poly_roots(char) if regular else _roots(char)) * (_W0 / TWO_PI)
    im = interval_margins_db(intervals, kc)  # the definitions: afmcore.margins
    stable, kc_range = im.stable, im.kc_range
    gm_db, gm_f, lgm_db = im.gain_margin_db, None, im.lower_gain_margin_db
    if kc_range:
        edge = im.edge
        # np.isclose(pc_k, edge, rtol=1e-9) (atol 1e-8; an infinite edge matches only itself)
        j = [
            i
            for i, k in enumerate(pc_k.tolist())
            if (k == edge if math.isinf(edge) else abs(k - edge) <= 1e-8 + 1e-9 * abs(edge))
        ]
        gm_f = float(pc_f[j[0]]) if j else None
        if gm_f is not None and not math.isfinite(gm_f):
            gm_f = None
            notes.append(
                "the nearest K_C limit is where a closed-loop pole passes through s = ∞ "
                "(biproper loop, K_C·L(∞) = −1)"
            )
    else:
        notes.append("no K_C > 0 stabilizes this loop")

    pcs = [
        Crossover(f, 20.0 * math.log10(k / kc))
        for f, k in zip(pc_f.tolist(), pc_k.tolist(), strict=True)
        if math.isfinite(f)
    ]
    gcs = [
        Crossover(w / TWO_PI, phase_margin_from_phase_deg(math.degrees(cmath.phase(kc * sd.at(w)))))
        for w in _gain_crossings(gd, kc).tolist()
    ]
    pm_deg = worst_phase_margin_deg(c.margin for c in gcs)
    pm_f = next((c.freq_hz for c in gcs if c.margin == pm_deg), None)

    l0 = kc * sd.l0
    t0 = complex(l0 / (1 + l0)) if cmath.isfinite(l0) else 1.0 + 0j
    if not cmath.isfinite(l0):
        notes.append("loop has an integrator: closed-loop DC gain is 1")
    bw, peak_db, peak_hz = _bandwidth_and_peak(gd, kc, t0, poles) if stable else (None, None, None)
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
        closed_loop_peak_db=peak_db,
        closed_loop_peak_hz=peak_hz,
    )


def _pid_zpk(pid: PidParams) -> tuple[float, np.ndarray, np.ndarray]:
    """Gain, zeros and poles (Hz) of C₀ (Eq. 6): the very numbers of ``pid.model()`` (the
    same coefficients, roots and closed-form poles) without building the model object."""
    num, den = pid.tf_coefficients()
    if num[0] == 0:  # K_P = 0 (the z tuner's designs): np.trim_zeros(num, "f"), cheaper
        lead = 0
        while lead < len(num) and num[lead] == 0:
            lead += 1
        num = num[lead:]
    zeros_hz = _roots(num) / TWO_PI if len(num) > 1 else np.zeros(0)
    poles_hz = np.array([-pid.pi_hz, -pid.sigma_hz, -pid.sigma_hz], dtype=complex)
    return float(num[0] / den[0]), zeros_hz.astype(complex), poles_hz


def _controller_zpk(design: ControllerDesign) -> tuple[float, np.ndarray, np.ndarray]:
    """(gain, zeros_hz, poles_hz) of C₀·D (or C₀ alone): the numbers of
    ``design.shape_model()``, with D's model cached by value (read-only arrays)."""
    gain, zeros_hz, poles_hz = _pid_zpk(design.pid)
    if not (np.isfinite(zeros_hz).all() and math.isfinite(gain) and gain != 0):
        m = design.shape_model()  # the models' own checks and errors
        return m.gain, _readonly(m.zeros_hz), _readonly(m.poles_hz)
    if design.notch_enabled:  # D (Eq. 5), as NotchParams.model() writes it
        n = design.notch
        z = complex(-n.zero_damping_hz, n.zero_freq_hz)
        gain = gain * float(n.gain)
        zeros_hz = np.concatenate([zeros_hz, [z, z.conjugate()]])
        poles_hz = np.concatenate([poles_hz, [-n.pole1_hz, -n.pole2_hz]])
    return gain, _readonly(zeros_hz), _readonly(poles_hz)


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
        freq_hz = _default_grid(check_int(n_points, "n_points", 2, 200_000)).copy()
    else:
        freq_hz = _check_freq(freq_hz)
    # C₀·D once per value of (PID, notch); the loop shape C₀·D·G is keyed by its value
    # (exactly the roots and gain of design.shape_model() * plant_sensor, not rebuilt)
    c_gain, c_zeros, c_poles = _cached(
        ("ctrl", design.pid, design.notch, design.notch_enabled),
        lambda: _controller_zpk(design),
    )
    gain = c_gain * plant_sensor.gain
    if not (math.isfinite(gain) and gain != 0):
        design.shape_model() * plant_sensor  # raises the model's own error for the gain
    mkey = (
        gain,
        np.concatenate([c_zeros, plant_sensor.zeros_hz]).tobytes(),
        np.concatenate([c_poles, plant_sensor.poles_hz]).tobytes(),
    )
    if design.kc == 0:
        raise ParameterError("kc", "must be > 0 for loop analysis")
    check_positive(design.kc, "kc")
    try:
        return _open_loop(mkey, float(design.kc), freq_hz)  # (sets its own errstate)
    except np.linalg.LinAlgError as exc:
        raise ParameterError(
            "plant_sensor", f"loop analysis is numerically singular ({exc})"
        ) from None
