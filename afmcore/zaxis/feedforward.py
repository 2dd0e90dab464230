"""Feedforward in z: the previous line's height and x→z coupling cancellation by inversion.

The z loop rejects an output disturbance d = surface + coupling (nm) through
S = 1/(1 + L). A feedforward drive u_ff with G_z·u_ff ≈ −(d − d̄) removes most of it
before the loop sees it. u_ff comes from the x axis's optimal inverse
(:func:`afmcore.inversion.optimal_inverse`, Eqs. 8–9 of the paper) of the nominal z model
G_z (V → nm) over one line period (the raster line is periodic: forward then back), with
weights that invert below ``cutoff_hz`` and not above (the resonance is only known to a
few %), advanced by the loop delay; the line mean d̄ is left to the integrator.

What d is predicted from:

* ``"coupling"`` — the x→z coupling, ratio·x_opt (the x trajectory planned for this line:
  known before the line runs; the ratio is the stated one, :class:`CouplingParams`);
* ``"previous_line"`` — the previous line's surface as the loop saw it,
  d̂ = δ̂ − z (measured deflection minus z position, nm): adjacent lines are alike, and the
  previous line contains the same coupling, so this alone also cancels most of it;
* ``"both"`` — the previous line's estimate with *its* predicted coupling replaced by
  this line's (the height from the past line, the coupling from this line's plan);
* ``"none"`` — zero.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.fft as sp_fft

from afmcore.errors import ParameterError
from afmcore.inversion import InversionWeights, optimal_inverse
from afmcore.zaxis import kernel as K
from afmcore.zaxis.loop import FEEDFORWARD_MODES
from afmcore.zaxis.physics import ZTwinParams, z_position_model

__all__ = [
    "inverse_filter",
    "inverse_drive_v",
    "coupling_prediction_nm",
    "FeedforwardState",
]


def inverse_filter(n: int, params: ZTwinParams, cutoff_frac: float = 0.5) -> np.ndarray:
    """G_opt on the rfft grid of an ``n``-sample period: the optimal inverse of the nominal
    G_z (:func:`afmcore.inversion.optimal_inverse` of a unit impulse gives its G_opt),
    exact below ``cutoff_frac``·f_z (raised-cosine transition of the same width),
    advanced by the loop delay, DC removed (the integrator holds the line mean)."""
    f_z = params.piezo.resonance_hz
    w = InversionWeights(cutoff_hz=cutoff_frac * f_z, transition_hz=cutoff_frac * f_z)
    impulse = np.zeros(n)
    impulse[0] = 1.0
    g_z = z_position_model(params.piezo)
    inv = optimal_inverse(impulse, params.sample_rate_hz, g_z, w, 1.0)
    k = np.arange(n // 2 + 1)
    g = inv.g_opt * np.exp(2j * np.pi * k * params.delay_samples / n)
    g[0] = 0.0
    return g


def inverse_drive_v(
    disturbance_nm, params: ZTwinParams, cutoff_frac: float = 0.5, g_opt=None
) -> np.ndarray:
    """u_ff (V) over one period with G_z·u_ff ≈ −(d − d̄) (:func:`inverse_filter`;
    ``g_opt`` a precomputed filter for this length), through scipy.fft. The reference the
    compiled inverse of :class:`FeedforwardState` and the frame path
    (:func:`afmcore.zaxis.kernel.inverse_line`, DUCC0) is checked against."""
    d = np.asarray(disturbance_nm, float)
    g = inverse_filter(len(d), params, cutoff_frac) if g_opt is None else g_opt
    return sp_fft.irfft(-g * sp_fft.rfft(d), n=len(d))


def _line_filter(params: ZTwinParams, n: int) -> tuple:
    """:func:`inverse_filter` of an ``n``-sample line (default cutoff) and its negative,
    both read-only — kept per equal
    ``params`` and ``n`` (:func:`_kept_line_filter`: a frame's FeedforwardState takes its
    line's filter from there instead of designing it again, ~2 ms, ~8 µs a line of a
    256-line frame); params that do not hash (a field holding an array) are designed anew.
    The same numbers either way."""
    try:
        return _kept_line_filter(params, n)
    except TypeError:  # unhashable params: not kept
        return _design_line_filter(params, n)


def _design_line_filter(params: ZTwinParams, n: int) -> tuple:
    g = inverse_filter(n, params)
    neg_g = -g
    for a in (g, neg_g):
        a.flags.writeable = False
    return g, neg_g


_kept_line_filter = functools.lru_cache(maxsize=16)(_design_line_filter)


def coupling_prediction_nm(x_opt_um, params: ZTwinParams) -> np.ndarray:
    """The x→z coupling predicted from the planned x: ratio·x_opt (nm)."""
    c = params.coupling
    return (c.ratio if c.enabled else 0.0) * np.asarray(x_opt_um, float) * 1e3


class FeedforwardState:
    """Carries the previous line between lines: :meth:`drive_v` for the next line,
    :meth:`learn` after it ran."""

    def __init__(self, params: ZTwinParams, mode: str) -> None:
        if mode not in FEEDFORWARD_MODES:
            raise ParameterError("z.feedforward", f"one of {FEEDFORWARD_MODES}, got {mode!r}")
        self.params = params
        self.mode = mode
        self._prev_nm: np.ndarray | None = None  # previous line's d̂ minus its coupling
        self._g: np.ndarray | None = None  # the inverse filter for the line length
        self._neg_g: np.ndarray | None = None  # −G_opt (the product's first factor)
        self._n = -1  # the line length of the filter
        self._coup_x = None
        self._coup_nm: np.ndarray | None = None

    def neg_filter(self, n: int) -> np.ndarray:
        """−G_opt on the rfft grid of an ``n``-sample line (read-only, kept for the last
        length): what :func:`afmcore.zaxis.kernel.inverse_line` multiplies by."""
        if self._g is None or self._n != n:  # (n and n + 1 can share len(G_opt))
            self._g, self._neg_g = _line_filter(self.params, n)
            self._n = n
        return self._neg_g

    def _inv(self, d: np.ndarray) -> np.ndarray:
        """:func:`inverse_drive_v` of ``d`` with the filter kept for its length, compiled
        (:func:`afmcore.zaxis.kernel.inverse_line`: DUCC0's FFT, within rounding of
        scipy.fft's) — the same function the frame path's :func:`~afmcore.zaxis.kernel.frame_block`
        calls, so a line-by-line frame and the frame path agree bit for bit."""
        d = np.ascontiguousarray(d, dtype=float)
        if not d.flags.writeable:  # one compiled signature: a read-only line is copied
            d = d.copy()
        out = np.empty(len(d))
        K.inverse_line(d, self.neg_filter(len(d)), out)
        return out

    def inverse(self, d: np.ndarray) -> np.ndarray:
        """u_ff (V) for the disturbance ``d`` (nm) over one line (:func:`inverse_drive_v`
        with this state's filter, compiled: :meth:`_inv`)."""
        return self._inv(d)

    def coupling(self, x_opt_um) -> np.ndarray:
        """:func:`coupling_prediction_nm` of ``x_opt_um``, kept for the last planned x
        (the same array while the plan is the same object)."""
        return self._coupling(x_opt_um)

    def drive_v(self, x_opt_um) -> np.ndarray:
        """The feedforward drive (V) for the next line, whose planned x is ``x_opt_um``."""
        n = len(x_opt_um)
        if self.mode == "none":
            return np.zeros(n)
        coup = self._coupling(x_opt_um)
        if self.mode == "coupling":
            return self._inv(coup)
        if self._prev_nm is None or len(self._prev_nm) != n:
            return np.zeros(n) if self.mode == "previous_line" else self._inv(coup)
        if self.mode == "previous_line":
            return self._inv(self._prev_nm + self._prev_coupling)
        return self._inv(self._prev_nm + coup)  # "both"

    def _coupling(self, x_opt_um) -> np.ndarray:
        """coupling_prediction_nm, kept for the last planned x (shared between lines)."""
        if self._coup_x is not x_opt_um:
            self._coup_x, self._coup_nm = x_opt_um, coupling_prediction_nm(x_opt_um, self.params)
        return self._coup_nm

    def learn(self, line, x_opt_um) -> None:
        """Keep the surface estimate of the line just run (``line``: a ZLine)."""
        self.learn_arrays(line.deflection_v, line.z_nm, line.deflection_v_per_nm, x_opt_um)

    def learn_arrays(self, deflection_v, z_nm, deflection_v_per_nm: float, x_opt_um) -> None:
        """:meth:`learn` from the line's measured deflection (V) and z (nm) arrays (they
        are not kept: the estimate is a new array)."""
        if self.mode in ("none", "coupling"):
            return
        d_hat = deflection_v / deflection_v_per_nm - z_nm
        coup = self._coupling(x_opt_um)
        self._prev_coupling = coup
        self._prev_nm = d_hat - coup
