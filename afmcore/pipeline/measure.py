"""Measure a line once, after the device: errors, the image row and Eqs. 14–16.

:func:`measure_line` measures one block; :func:`measure_lines` the lines of a batch (k
lines of one drive, as 2-D arrays) in a few vectorized operations, with the same results
per line (the same formulas, applied row-wise). Per line, max|e| and Σe² come from one
compiled pass over the readings (:func:`_error_stats`: no error array is formed; the
positions and errors themselves are formed only when read, :attr:`LinesMeasurement.x_um`
and :attr:`LinesMeasurement.error_um`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numba import njit

from afmcore.errors import ParameterError
from afmcore.metrics import TrackingMetrics, tracking_metrics
from afmcore.pipeline.device import BlockResult
from afmcore.pipeline.plan import LineDrive

__all__ = [
    "LineMeasurement",
    "LinesMeasurement",
    "bin_row",
    "bin_rows",
    "measure_batch",
    "measure_line",
    "measure_lines",
]


@njit(cache=True, nogil=True, error_model="numpy")
def _error_stats(x_opt, x, scale, a_pp, e_max_pct, e_rms_pct, e_sumsq_norm):  # pragma: no cover
    """Per row j of ``x`` (k, n ≥ 1): e = x_opt − scale·x[j] (each sample rounded as
    numpy forms ``x_opt - x * scale``: no fast-math, no fused multiply-add, so max|e| is
    numpy's bit for bit, NaN if any e is), and Σe² (four interleaved partial sums,
    samples i ≡ 0…3 mod 4, added at the end: within rounding of numpy's own pairwise
    order, and a four times shorter chain of dependent additions than one running sum);
    written as Eqs. 14–15 with A_x,opt = ``a_pp`` (the same operations as numpy's
    ``100 * max / a``, ``100 * sqrt(ss / n) / a``, ``ss / a / a``)."""
    k, n = x.shape
    n4 = n - n % 4
    for j in range(k):
        m0 = m1 = m2 = m3 = 0.0
        s0 = s1 = s2 = s3 = 0.0
        for i in range(0, n4, 4):
            e0 = x_opt[i] - x[j, i] * scale
            e1 = x_opt[i + 1] - x[j, i + 1] * scale
            e2 = x_opt[i + 2] - x[j, i + 2] * scale
            e3 = x_opt[i + 3] - x[j, i + 3] * scale
            m0 = max(m0, abs(e0))
            m1 = max(m1, abs(e1))
            m2 = max(m2, abs(e2))
            m3 = max(m3, abs(e3))
            s0 += e0 * e0
            s1 += e1 * e1
            s2 += e2 * e2
            s3 += e3 * e3
        for i in range(n4, n):
            e0 = x_opt[i] - x[j, i] * scale
            m0 = max(m0, abs(e0))
            s0 += e0 * e0
        ss = (s0 + s1) + (s2 + s3)
        # a NaN error leaves Σe² NaN (max() would not carry it)
        e_abs_max = np.nan if ss != ss else max(max(m0, m1), max(m2, m3))
        e_max_pct[j] = 100.0 * e_abs_max / a_pp
        e_rms_pct[j] = 100.0 * np.sqrt(ss / n) / a_pp
        e_sumsq_norm[j] = ss / a_pp / a_pp  # a² alone may underflow for a tiny A_x,opt


def bin_row(v_z_v: np.ndarray, n_forward: int, pixels: int) -> np.ndarray:
    """The image row: the forward half's deflection averaged into ``pixels`` bins by sample
    index, i.e. against the *desired* position (constant-height imaging, §4.3)."""
    vz = np.asarray(v_z_v, dtype=float)[:n_forward]
    bins = (np.arange(vz.shape[0]) * pixels) // max(vz.shape[0], 1)
    counts = np.bincount(bins, minlength=pixels)
    return np.bincount(bins, weights=vz, minlength=pixels) / np.maximum(counts, 1)


def bin_rows(v_z_v: np.ndarray, n_forward: int, pixels: int) -> np.ndarray:
    """:func:`bin_row` of every row of a (k, n) deflection array: bin j of a row averages
    its samples i < ``n_forward`` with (i·pixels) // n_forward == j."""
    vz = np.asarray(v_z_v, dtype=float)[:, :n_forward]
    m = vz.shape[1]
    if m < pixels:
        return np.stack([bin_row(r, n_forward, pixels) for r in vz]) if len(vz) else vz
    starts = (np.arange(pixels) * m + pixels - 1) // pixels
    counts = np.diff(np.append(starts, m))
    return np.add.reduceat(vz, starts, axis=1) / counts


@dataclass
class LineMeasurement:
    """One measured line. ``x_um`` is the position the metrics use (the sensor's reading
    sensor_um_per_v · x̂, or the true position when asked and known), ``error_um`` =
    x_opt − x, ``e_max_pct``/``e_rms_pct`` Eqs. 14–15; :attr:`metrics` adds Eq. 16 on first
    access."""

    drive: LineDrive
    x_um: np.ndarray
    error_um: np.ndarray
    row_v: np.ndarray | None
    e_max_pct: float
    e_rms_pct: float
    e_sumsq_norm: float  # Σ (e / A_x,opt)² over the line, for frame RMS aggregation
    resonance_hz: float
    on_true_position: bool
    _metrics: TrackingMetrics | None = field(default=None, repr=False)

    @property
    def metrics(self) -> TrackingMetrics:
        if self._metrics is None:
            d = self.drive
            self._metrics = tracking_metrics(
                self.error_um, d.x_opt_um, d.line_rate_hz, d.sample_rate_hz, self.resonance_hz
            )
        return self._metrics


def _check_lines(name: str, a, k: int | None, n: int) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != n or (k is not None and arr.shape[0] != k):
        want = f"({k}, {n})" if k is not None else f"(lines, {n})"
        raise ParameterError(name, f"shape {np.shape(a)} does not fit a line of {n} samples {want}")
    return arr


@dataclass(eq=False)
class LinesMeasurement:
    """``k`` measured lines of one drive as arrays (row j is line j): ``x_um`` and
    ``error_um`` (k, n; formed on first access from the readings), ``row_v`` (k, pixels)
    or None, ``e_max_pct``, ``e_rms_pct``, ``e_sumsq_norm`` (k,) — per line exactly
    :class:`LineMeasurement`'s quantities; :meth:`line` gives line j as one. ``readings``
    is what ``x_um`` is formed from: ``readings_scale`` · readings (the sensor's
    x̂ in V times its µm/V, or the true position in µm with scale None)."""

    drive: LineDrive
    readings: np.ndarray
    readings_scale: float | None
    row_v: np.ndarray | None
    e_max_pct: np.ndarray
    e_rms_pct: np.ndarray
    e_sumsq_norm: np.ndarray
    resonance_hz: float
    on_true_position: bool

    @cached_property
    def x_um(self) -> np.ndarray:
        """The position the metrics use (µm), (k, n)."""
        r = self.readings
        return r if self.readings_scale is None else r * self.readings_scale

    @cached_property
    def error_um(self) -> np.ndarray:
        """x_opt − x (µm), (k, n)."""
        return self.drive.x_opt_um - self.x_um

    @property
    def lines(self) -> int:
        return int(self.readings.shape[0])  # not x_um: that would form it

    def line(self, j: int) -> LineMeasurement:
        return LineMeasurement(
            drive=self.drive,
            x_um=self.x_um[j],
            error_um=self.error_um[j],
            row_v=None if self.row_v is None else self.row_v[j],
            e_max_pct=float(self.e_max_pct[j]),
            e_rms_pct=float(self.e_rms_pct[j]),
            e_sumsq_norm=float(self.e_sumsq_norm[j]),
            resonance_hz=self.resonance_hz,
            on_true_position=self.on_true_position,
        )


def measure_batch(
    drive: LineDrive,
    x_hat_v: np.ndarray,
    *,
    sensor_um_per_v: float,
    resonance_hz: float,
    pixels: int | None = None,
    v_z_v: np.ndarray | None = None,
    row_v: np.ndarray | None = None,
    x_true_um: np.ndarray | None = None,
    use_true_position: bool = False,
) -> LinesMeasurement:
    """Measure ``k`` lines of ``drive`` at once: ``x_hat_v`` (k, n) the sensor readings,
    ``x_true_um`` (k, n) the true positions where known; the image rows either given
    (``row_v``, (k, pixels), binned by the device) or binned here from ``v_z_v`` (k, n)
    when ``pixels`` is given. Per line: error e = x_opt − x (x = sensor_um_per_v · x̂,
    or the true position when ``use_true_position`` and it is known), e_max =
    100·max|e|/A_x,opt (Eq. 14), e_rms = 100·√(Σe²/n)/A_x,opt (Eq. 15), A_x,opt the
    peak-to-peak of x_opt."""
    n = drive.samples_per_line
    xh = _check_lines("x_hat_v", x_hat_v, None, n)
    k = xh.shape[0]
    if use_true_position and x_true_um is not None:
        x, scale = _check_lines("x_true_um", x_true_um, k, n), None
    else:
        x, scale = xh, float(sensor_um_per_v)
    e_max, e_rms, ss_norm = np.zeros(k), np.zeros(k), np.zeros(k)
    if n:
        x_opt = np.ascontiguousarray(drive.x_opt_um, dtype=float)
        scale_x = 1.0 if scale is None else scale
        a = float(drive.a_pp_um)
        _error_stats(x_opt, np.ascontiguousarray(x), scale_x, a, e_max, e_rms, ss_norm)
    if row_v is not None:
        rows = np.asarray(row_v, dtype=float)
        if rows.ndim == 1:
            rows = rows[None, :]
        if rows.shape[0] != k or (pixels is not None and rows.shape[1] != pixels):
            raise ParameterError("row_v", f"shape {np.shape(row_v)}: need ({k}, {pixels})")
    elif pixels:
        if v_z_v is None:
            raise ParameterError("v_z_v", "needed to form the image rows")
        rows = bin_rows(_check_lines("v_z_v", v_z_v, k, n), drive.n_forward, pixels)
    else:
        rows = None
    return LinesMeasurement(
        drive=drive,
        readings=x,
        readings_scale=scale,
        row_v=rows,
        e_max_pct=e_max,
        e_rms_pct=e_rms,
        e_sumsq_norm=ss_norm,
        resonance_hz=float(resonance_hz),
        on_true_position=scale is None,
    )


def measure_lines(drive: LineDrive, x_hat_v: np.ndarray, **kw) -> list[LineMeasurement]:
    """:func:`measure_batch` as one :class:`LineMeasurement` per line (same arguments)."""
    b = measure_batch(drive, x_hat_v, **kw)
    return [b.line(j) for j in range(b.lines)]


def measure_line(
    drive: LineDrive,
    block: BlockResult,
    *,
    sensor_um_per_v: float,
    pixels: int | None,
    resonance_hz: float,
    use_true_position: bool = False,
) -> LineMeasurement:
    """Errors and Eqs. 14–15 of ``block`` (one line of ``drive``); the image row when
    ``pixels`` is given. ``use_true_position`` measures against the block's true position
    (the twin's ``metrics_on="true"``) instead of the sensor."""
    n = drive.samples_per_line
    for name in ("x_hat_v", "v_z_v", "x_true_um"):
        a = getattr(block, name)
        if a is not None and np.shape(a) != (n,):
            raise ParameterError(f"block.{name}", f"shape {np.shape(a)}, the line has {n} samples")
    return measure_lines(
        drive,
        np.asarray(block.x_hat_v, dtype=float)[None, :],
        sensor_um_per_v=sensor_um_per_v,
        resonance_hz=resonance_hz,
        pixels=pixels,
        v_z_v=None if not pixels else np.asarray(block.v_z_v, dtype=float)[None, :],
        x_true_um=None if block.x_true_um is None else np.asarray(block.x_true_um)[None, :],
        use_true_position=use_true_position,
    )[0]
