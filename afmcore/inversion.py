"""Optimal-inverse feedforward for periodic trajectories (§3.2, Eqs. 7–11).

For a periodic desired trajectory x_d sampled over one period, the optimal inverse is
computed bin by bin on the FFT grid (the jω axis), so it is non-causal and periodic and
stays well defined for non-minimum-phase models:

    u_opt(jω) = G*(jω)Q(ω) / [R(ω) + G*(jω)Q(ω)G(jω)] · x_d(jω)        (Eq. 9)
    x_opt(jω) = G(jω)·u_opt(jω)                                          (Eq. 10)
    x̂_ref     = 0.053 · x_opt                                            (Fig. 3)

The paper's weights (§4.2): R = 0, Q = 1 for f ≤ 650 Hz; R = 1, Q = 0 above.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmcore.errors import ParameterError
from afmcore.models import PAPER_REFERENCE_SCALE, ZpkModel
from afmcore.validation import (
    CheckedFields,
    check_finite_array,
    check_nonnegative,
    check_positive,
    checked,
)

__all__ = [
    "InversionWeights",
    "InverseResult",
    "optimal_inverse",
    "tracking_fraction",
    "dc_gain_input",
    "mode_feedforward",
]


def _check_cutoff_hz(value, name: str) -> None:
    """A cutoff frequency: > 0 Hz, ``inf`` allowed (inversion at every frequency)."""
    if not (isinstance(value, int | float) and (value > 0)) or value != value:
        raise ParameterError(name, f"must be > 0 (inf allowed), got {value}")


@dataclass(frozen=True)
class InversionWeights(CheckedFields):
    """Frequency-dependent weights R(ω) (input energy) and Q(ω) (tracking error), Eq. 8.

    Below ``cutoff_hz`` the weights are (R, Q) = (``r_low``, ``q_low``), above it
    (``r_high``, ``q_high``). ``transition_hz`` > 0 blends the two with a raised cosine
    centred on the cutoff (smooth transition); 0 is the paper's hard switch.
    ``cutoff_hz = inf`` inverts at every frequency (exact inversion when r_low = 0, Eq. 7).
    """

    cutoff_hz: float = checked(650.0, _check_cutoff_hz)
    transition_hz: float = checked(0.0, check_nonnegative)
    r_low: float = checked(0.0, check_nonnegative)
    q_low: float = checked(1.0, check_nonnegative)
    r_high: float = checked(1.0, check_nonnegative)
    q_high: float = checked(0.0, check_nonnegative)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.q_low == 0 and self.r_low == 0:
            raise ParameterError("r_low", "r_low and q_low both zero make R + G*QG = 0")
        if self.q_high == 0 and self.r_high == 0:
            raise ParameterError("r_high", "r_high and q_high both zero make R + G*QG = 0")

    @classmethod
    def exact(cls) -> InversionWeights:
        """R = 0, Q = 1 everywhere: u_opt = G⁻¹ x_d (Eq. 7, Remark 2)."""
        return cls(cutoff_hz=float("inf"))

    def band_weights(self, freq_hz) -> tuple[np.ndarray, np.ndarray]:
        """(w_low, w_high) = (1 − b, b), the weights of the low and high band at ``freq_hz``,
        each computed directly (no 1 − b cancellation), exactly 1/0 outside the transition."""
        f = np.abs(np.asarray(freq_hz, dtype=float))
        if self.transition_hz > 0 and np.isfinite(self.cutoff_hz):
            with np.errstate(over="ignore"):  # a subnormal width: x = ±inf, clipped
                x = np.clip(0.5 + (f - self.cutoff_hz) / self.transition_hz, 0.0, 1.0)
            c = np.cos(np.pi * x)
            return 0.5 + 0.5 * c, 0.5 - 0.5 * c
        high = (f > self.cutoff_hz).astype(float)
        return 1.0 - high, high

    def evaluate(self, freq_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R(f) and Q(f) on the grid ``freq_hz`` (Hz, ≥ 0): (1 − b)·low + b·high, so each
        band's values are reproduced exactly. Eq. 9 depends only on R/Q: for extreme
        magnitudes use :meth:`log_ratio`, which neither underflows nor overflows."""
        w_lo, w_hi = self.band_weights(freq_hz)
        r = w_lo * self.r_low + w_hi * self.r_high
        q = w_lo * self.q_low + w_hi * self.q_high
        return r, q

    def log_ratio(self, freq_hz: np.ndarray) -> np.ndarray:
        """ln(R(f)/Q(f)) on ``freq_hz``, computed in log space: −inf where R = 0 (exact
        inversion), +inf where Q = 0 (no tracking). Subnormal or huge weights keep their
        ratio (R, Q = 5e-324, 1e-323 gives ln 0.5), because Eq. 9 is invariant under a
        common scaling of R and Q."""
        w_lo, w_hi = self.band_weights(freq_hz)
        with np.errstate(divide="ignore"):
            l_lo, l_hi = np.log(w_lo), np.log(w_hi)
            log_r = np.logaddexp(l_lo + np.log(self.r_low), l_hi + np.log(self.r_high))
            log_q = np.logaddexp(l_lo + np.log(self.q_low), l_hi + np.log(self.q_high))
        return log_r - log_q  # R = Q = 0 cannot occur: each band has R + Q > 0

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        if not np.isfinite(d["cutoff_hz"]):
            d["cutoff_hz"] = None
        return d


@dataclass(frozen=True)
class InverseResult:
    """Output of :func:`optimal_inverse` over one period of ``n`` samples."""

    sample_rate_hz: float
    x_d_um: np.ndarray
    u_opt_v: np.ndarray
    x_opt_um: np.ndarray
    x_ref_v: np.ndarray
    freq_hz: np.ndarray
    g_opt: np.ndarray
    weights: InversionWeights

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(len(self.x_d_um)) / self.sample_rate_hz


# |G| below this gets G_opt = 0 (1/G would exceed ~1e149)
_MIN_GAIN = float(np.sqrt(np.finfo(float).tiny * 1e10))


def tracking_fraction(g: np.ndarray, log_ratio: np.ndarray) -> np.ndarray:
    """h = G·G_opt = |G|²Q/(R + |G|²Q) = 1/(1 + (R/Q)/|G|²) (Eqs. 9–10), the fraction of
    x_d that x_opt keeps in each bin, from ``log_ratio`` = ln(R/Q).

    Computed as the logistic function of z = ln|G|² − ln(R/Q), accurate for every z
    (h = e^z for z ≪ 0, no cancellation) and exact at z = ±inf (R = 0 → 1, Q = 0 → 0).
    Bins with G = 0 and R = 0 give 0.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        z = 2.0 * np.log(np.abs(g)) - np.asarray(log_ratio, dtype=float)
        e = np.exp(-np.abs(z))
        h = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return np.where(np.isnan(z), 0.0, h)


def optimal_inverse(
    x_d_um,
    sample_rate_hz: float,
    g_position: ZpkModel,
    weights: InversionWeights | None = None,
    reference_scale: float = PAPER_REFERENCE_SCALE,
) -> InverseResult:
    """Optimal inverse input u_opt (V) and trajectory x_opt (µm) for one period of x_d.

    ``x_d_um`` is one period of the desired position, uniformly sampled at
    ``sample_rate_hz``; ``g_position`` is G_x (drive V → µm, Eq. 4). Returns u_opt
    (Eq. 9), x_opt (Eq. 10) and x̂_ref = ``reference_scale``·x_opt (Fig. 3).

    Eq. 9 is evaluated as G_opt = h/G with h = |G|²/(R/Q + |G|²) from
    :func:`tracking_fraction` (R/Q in log space), so any weights the validation accepts,
    subnormal or huge, give a finite result; bins where |G| ≤ 1e-149 get G_opt = 0.
    """
    x_d = check_finite_array(x_d_um, "x_d_um", ndim=1, min_len=4).astype(float)
    fs = check_positive(sample_rate_hz, "sample_rate_hz")
    check_positive(reference_scale, "reference_scale")
    if not isinstance(g_position, ZpkModel):
        raise ParameterError("g_position", "expected a ZpkModel")
    weights = weights or InversionWeights()
    n = len(x_d)
    f = np.fft.rfftfreq(n, 1.0 / fs)
    g = g_position.freqresp(f)
    if not np.all(np.isfinite(g)):
        raise ParameterError("g_position", "model response is not finite on the FFT grid")
    h = tracking_fraction(g, weights.log_ratio(f))
    ok = np.abs(g) > _MIN_GAIN
    with np.errstate(divide="ignore", invalid="ignore"):
        g_opt = np.where(ok, h / np.where(ok, g, 1.0), 0.0)
    h = np.where(ok, h, 0.0)
    xd_f = np.fft.rfft(x_d)
    u_opt = np.fft.irfft(g_opt * xd_f, n=n)
    x_opt = np.fft.irfft(h * xd_f, n=n)  # G·G_opt = h, real (Eq. 10)
    return InverseResult(
        sample_rate_hz=fs,
        x_d_um=x_d,
        u_opt_v=u_opt,
        x_opt_um=x_opt,
        x_ref_v=reference_scale * x_opt,
        freq_hz=f,
        g_opt=g_opt,
        weights=weights,
    )


def dc_gain_input(x_opt_um, g_position: ZpkModel) -> np.ndarray:
    """The DC-gain baseline u_DC = x_opt / k (Eq. 11), k = G_x(0) in µm/V."""
    x = check_finite_array(x_opt_um, "x_opt_um", min_len=1).astype(float)
    if not isinstance(g_position, ZpkModel):
        raise ParameterError("g_position", "expected a ZpkModel")
    k = g_position.dc_gain()
    if not (abs(k) > 0):
        raise ParameterError("g_position", "DC gain is zero")
    return x / k


def mode_feedforward(mode: str, inverse: InverseResult, k_dc_um_per_v: float) -> np.ndarray:
    """The input added at the plant (Fig. 3) in each operating mode, over one period (V):

    * ``"dc"``  — u_DC = x_opt / k, open loop (Eq. 11), k in µm/V;
    * ``"fb"``  — none (feedback alone tracks x̂_ref);
    * ``"inv"`` — u_opt of Eq. 9, added to the feedback input (Eq. 12).
    """
    if mode == "dc":
        k = float(k_dc_um_per_v)
        if not (abs(k) > 0) or k != k or abs(k) == float("inf"):
            raise ParameterError(
                "k_dc_um_per_v", f"must be finite and non-zero, got {k_dc_um_per_v}"
            )
        return inverse.x_opt_um / k
    if mode == "fb":
        return np.zeros_like(inverse.x_opt_um)
    if mode == "inv":
        return np.ascontiguousarray(inverse.u_opt_v)
    raise ParameterError("mode", f"must be 'dc', 'fb' or 'inv', got {mode!r}")
