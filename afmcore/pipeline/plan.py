"""The line planner: (model, controller mode and weights, scan, line) → the line's drive.

For one raster line of the fast axis (one period of the x triangle, forward half imaged):

* x_d: the desired triangle of the scan size (§4.1);
* x_opt and u_opt: the optimal inverse of the calibrated model (Eqs. 8–10,
  :func:`afmcore.inversion.optimal_inverse`);
* x̂_ref = reference_scale · x_opt: the reference of the feedback loop (Fig. 3);
* u_ff: the feedforward of the mode (Eq. 11 for "dc", none for "fb", u_opt for "inv",
  Eq. 12, :func:`afmcore.inversion.mode_feedforward`; "ilc" is planned as "inv", its
  learned u_ff replaces the planned one through :meth:`LineDrive.with_feedforward`).

Plans are pure functions of their inputs and cached by a key built from the inputs' values
(never from object identity), so a repeated line costs a dictionary lookup.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace

import numpy as np
from cachetools import LRUCache

from afmcore.errors import ParameterError
from afmcore.inversion import InversionWeights, mode_feedforward, optimal_inverse
from afmcore.models import ZpkModel
from afmcore.trajectory import RasterScan, triangle_wave

__all__ = ["MODES", "LineDrive", "LinePlanner", "model_fingerprint"]

#: Operating modes: DC-gain open loop (Eq. 11), feedback alone, feedback + optimal inverse,
#: feedback + learned feedforward (:mod:`afmcore.ilc`; planned as "inv": u_ff = u_opt is the
#: learning's seed, which :meth:`afmcore.ilc.IlcLearner.line_drive` replaces line by line).
MODES = ("dc", "fb", "inv", "ilc")


@dataclass(frozen=True, eq=False)
class LineDrive:
    """The drive of one raster line (arrays are shared between lines: do not modify).

    ``x_d_um`` desired triangle, ``x_opt_um`` optimal trajectory (Eq. 10), ``x_ref_v``
    = reference_scale · x_opt (the loop's reference x̂_ref, V), ``u_ff_v`` feedforward added
    at the plant input (V), ``closed_loop`` whether the feedback loop runs (all modes but
    "dc"), ``k_dc_um_per_v`` the DC gain k of Eq. 11, ``n_forward`` the imaged samples
    (forward half), ``a_pp_um`` = peak-to-peak of x_opt (A_x,opt of Eqs. 14–15).
    """

    mode: str
    sample_rate_hz: float
    line_rate_hz: float
    scan_size_um: float
    x_d_um: np.ndarray
    x_opt_um: np.ndarray
    x_ref_v: np.ndarray
    u_ff_v: np.ndarray
    closed_loop: bool
    k_dc_um_per_v: float
    reference_scale: float
    n_forward: int
    a_pp_um: float

    @property
    def samples_per_line(self) -> int:
        return int(self.x_opt_um.shape[0])

    def with_feedforward(self, u_ff_v: np.ndarray, mode: str | None = None) -> LineDrive:
        """This drive with another feedforward (e.g. the learned one of mode "ilc"): a
        finite array of ``samples_per_line`` values, stored read-only."""
        u = np.array(u_ff_v, dtype=float)
        if u.shape != self.x_opt_um.shape or not np.all(np.isfinite(u)):
            raise ParameterError(
                "u_ff_v", f"need {self.samples_per_line} finite values, got shape {u.shape}"
            )
        u.setflags(write=False)
        return replace(self, u_ff_v=u, mode=self.mode if mode is None else mode)


def model_fingerprint(model: ZpkModel) -> tuple:
    """A hashable key of a model's values (gain, zeros, poles)."""
    return (
        float(model.gain),
        tuple(complex(z) for z in model.zeros_hz),
        tuple(complex(p) for p in model.poles_hz),
    )


class LinePlanner:
    """Plans raster lines at ``sample_rate_hz``; thread-safe; caches ``cache_size`` plans."""

    def __init__(self, sample_rate_hz: float, cache_size: int = 64) -> None:
        fs = float(sample_rate_hz)
        if not (fs > 0 and np.isfinite(fs)):
            raise ParameterError("sample_rate_hz", f"must be finite and > 0, got {sample_rate_hz}")
        self.sample_rate_hz = fs
        self._cache: LRUCache = LRUCache(maxsize=int(cache_size))
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self._last_raster: tuple | None = None

    def raster(self, scan_size_um: float, scan_rate_hz: float, pixels: int) -> RasterScan:
        """The raster at this planner's sample rate (validates the combination). The same
        arguments as the last call give the same (frozen) raster object, so the runner's
        caches, which compare by identity, hold from line to line."""
        # typed, so that 256.0 pixels is validated again rather than taken for 256
        key = tuple((type(a), a) for a in (scan_size_um, scan_rate_hz, pixels))
        last = self._last_raster
        if last is not None and last[0] == key:
            return last[1]
        r = RasterScan(scan_size_um, scan_rate_hz, pixels, self.sample_rate_hz)
        self._last_raster = (key, r)
        return r

    def plan(
        self,
        *,
        model: ZpkModel,
        reference_scale: float,
        mode: str,
        weights: InversionWeights,
        scan: RasterScan,
        k_dc_um_per_v: float,
    ) -> LineDrive:
        """The drive of one line of ``scan`` (Eqs. 9–12).

        ``model`` is G_x (V → µm) the feedforward inverts; it is scaled to the DC gain
        ``k_dc_um_per_v`` (the §4.2 calibration) before inversion, so that Eq. 9 and Eq. 11
        agree at DC.
        """
        if mode not in MODES:
            raise ParameterError("mode", f"must be one of {MODES}, got {mode!r}")
        if abs(scan.sample_rate_hz - self.sample_rate_hz) > 1e-9 * self.sample_rate_hz:
            raise ParameterError(
                "scan.sample_rate_hz",
                f"{scan.sample_rate_hz} Hz differs from the planner's {self.sample_rate_hz} Hz",
            )
        k = float(k_dc_um_per_v)
        if not (np.isfinite(k) and k != 0):
            raise ParameterError("k_dc_um_per_v", f"must be finite and non-zero, got {k}")
        n = scan.samples_per_line
        key = (
            model_fingerprint(model),
            float(reference_scale),
            mode,
            weights,
            float(scan.scan_size_um),
            n,
            k,
        )
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self.hits += 1
                return hit
        drive = self._build(model, float(reference_scale), mode, weights, scan, k)
        with self._lock:
            self.misses += 1
            self._cache[key] = drive
        return drive

    def _build(self, model, reference_scale, mode, weights, scan, k) -> LineDrive:
        n = scan.samples_per_line
        x_d = triangle_wave(n, scan.scan_size_um)
        g_cal = model.scaled(k / model.dc_gain())
        inv = optimal_inverse(
            x_d, self.sample_rate_hz, g_cal, weights, reference_scale=reference_scale
        )
        x_opt = np.ascontiguousarray(inv.x_opt_um, dtype=float)
        ff_mode = "inv" if mode == "ilc" else mode  # ILC is seeded with u_opt
        u_ff = np.ascontiguousarray(mode_feedforward(ff_mode, inv, k), dtype=float)
        x_ref = np.ascontiguousarray(reference_scale * x_opt)
        for a in (x_d, x_opt, x_ref, u_ff):
            a.setflags(write=False)
        return LineDrive(
            mode=mode,
            sample_rate_hz=self.sample_rate_hz,
            line_rate_hz=scan.line_rate_hz,
            scan_size_um=float(scan.scan_size_um),
            x_d_um=x_d,
            x_opt_um=x_opt,
            x_ref_v=x_ref,
            u_ff_v=u_ff,
            closed_loop=mode != "dc",
            k_dc_um_per_v=k,
            reference_scale=reference_scale,
            n_forward=scan.forward_slice.stop,
            a_pp_um=float(np.ptp(x_opt)),
        )
