"""Rate-independent piezo hysteresis: a Prandtl–Ishlinskii (PI) sum of play operators.

    v(t) = w₀·u(t) + Σᵢ wᵢ·Fᵣᵢ[u](t),   Fᵣ[u](t) = min(max(Fᵣ[u](t⁻), u − r), u + r)

with thresholds rᵢ log-spaced between ``r_min_v`` and ``r_max_v`` and weights
wᵢ = ``density_per_v`` · Δrᵢ (a *uniform* threshold density). A uniform density is the
PI form of Rayleigh's law for piezoceramics at low and medium fields: for a symmetric
triangle of half-amplitude a (V) below r_max,

* the effective gain is w₀ + c·a/2 (it grows with amplitude),
* the loop is two parabolas; its widest opening is c·a²/2, so the loop relative to the
  peak-to-peak output is ≈ c·a/(4·w₀) — hysteresis grows linearly with drive amplitude,
* after the DC gain is calibrated on the peak-to-peak (as in §4.2), the largest deviation
  from the straight line is (c·a/4)/(2w₀ + c·a) of the peak-to-peak, at mid-stroke
  (Table 2: "large tracking errors … in the middle of two successive turn-arounds").

w₀ = 1 keeps the small-signal gain equal to the linear model's (a frequency response
identified with small sine sweeps sees no hysteresis). Rayleigh's law holds at low and
medium fields only, so the thresholds stop at ``r_max_v`` = 4 V (≈ ±21 µm on the paper
scanner): beyond it the loop stops widening and the incremental gain is bounded by
w₀ + c·r_max ≈ 1.5. (Letting the density run to the 10 V rails would raise the
large-signal gain to 2.2, above the true loop's K_C margin, and sustain a rail-to-rail
limit cycle once excited.) The default density is chosen so
that the open-loop mid-stroke error of a 32 µm scan (a ≈ 3.1 V on the paper scanner) is
about 4 %, and hence ≈ 0.35 % at 2.4 µm: the paper reports a 5.9 % DC-gain error at
32 µm / 5 Hz, of which ~1–2 % is linear-dynamics lag (its 2.4 µm / 5 Hz value is 2.01 %).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from afmcore.twin.provenance import ParameterProvenance as _P
from afmcore.validation import CheckedFields, check_int, check_nonnegative, check_positive, checked

__all__ = ["HysteresisParams", "pi_operators", "apply_hysteresis", "midstroke_error_fraction"]


@dataclass(frozen=True)
class HysteresisParams(CheckedFields):
    """Prandtl–Ishlinskii hysteresis on the drive voltage (see module docstring)."""

    _check_prefix = "hysteresis"  # errors name the fields "hysteresis.<field>"

    enabled: bool = True
    density_per_v: float = checked(0.12, check_nonnegative)
    linear_weight: float = checked(1.0, check_positive)
    n_operators: int = checked(16, check_int, 1, 512)
    r_min_v: float = checked(2e-3, check_positive)
    r_max_v: float = checked(4.0, check_positive)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.r_max_v > self.r_min_v:
            raise ValueError("hysteresis.r_max_v: must exceed r_min_v")

    def to_dict(self) -> dict:
        return asdict(self)


#: Where each :class:`HysteresisParams` default comes from (:mod:`afmcore.twin.provenance`).
PROVENANCE = (
    _P("enabled", "", "choice", "Hysteresis on by default (piezo scanners have it; §1, Fig. 9)."),
    _P(
        "density_per_v",
        "1/V",
        "table",
        "Table 2, DC-gain e_max 5.9 % at 32 µm, 5 Hz: chosen so that the open-loop mid-stroke "
        "error of a 32 µm scan is ≈ 4 %, the rest being linear lag (Table 1's 2.01 % at 2.4 µm).",
    ),
    _P("linear_weight", "", "choice", "w₀ = 1 keeps the small-signal gain equal to the model's."),
    _P("n_operators", "", "choice", "Number of play operators (a resolution choice)."),
    _P("r_min_v", "V", "choice", "Smallest threshold (a resolution choice)."),
    _P(
        "r_max_v",
        "V",
        "physical",
        "Rayleigh's law holds at low/medium fields only; 4 V ≈ ±21 µm on this scanner keeps the "
        "large-signal gain below the true loop's K_C margin.",
    ),
)


def pi_operators(p: HysteresisParams) -> tuple[np.ndarray, np.ndarray, float]:
    """Thresholds r (V), weights w and linear weight w₀; empty arrays when disabled.

    The thresholds are the geometric centres of log-spaced cells; each weight is the
    density times its cell width, so Σ w ≈ c·(r_max − r_min)."""
    if not p.enabled or p.density_per_v == 0:
        return np.zeros(0), np.zeros(0), float(p.linear_weight if p.enabled else 1.0)
    edges = np.geomspace(p.r_min_v, p.r_max_v, p.n_operators + 1)
    edges[0] = 0.0
    r = 0.5 * (edges[:-1] + edges[1:])
    w = p.density_per_v * np.diff(edges)
    return r, w, float(p.linear_weight)


@njit(cache=True, nogil=True)
def _pi_run(u, r, w, w0, y, out):  # pragma: no cover - compiled
    for k in range(len(u)):
        uk = u[k]
        acc = w0 * uk
        for i in range(len(r)):
            yi = y[i]
            lo = uk - r[i]
            hi = uk + r[i]
            if yi < lo:
                yi = lo
            elif yi > hi:
                yi = hi
            y[i] = yi
            acc += w[i] * yi
        out[k] = acc
    return out


def apply_hysteresis(u_v, params: HysteresisParams, state: np.ndarray | None = None):
    """Run the PI operator on the sequence ``u_v`` (V). Returns (v, state); ``state`` (the
    play-operator outputs) starts at zero (virgin material) unless given."""
    u = np.ascontiguousarray(u_v, dtype=float)
    r, w, w0 = pi_operators(params)
    y = np.zeros(len(r)) if state is None else np.array(state, dtype=float)
    out = np.empty_like(u)
    _pi_run(u, r, w, w0, y, out)
    return out, y


def midstroke_error_fraction(params: HysteresisParams, half_amplitude_v: float) -> float:
    """Closed-form mid-stroke deviation / peak-to-peak after DC-gain calibration, for a
    symmetric triangle of ``half_amplitude_v`` below ``r_max_v`` (continuous density)."""
    if not params.enabled:
        return 0.0
    x = params.density_per_v * half_amplitude_v / params.linear_weight
    return (x / 4) / (2 + x)
