"""Measure a line once, after the device: errors, the image row and Eqs. 14–16."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from afmcore.metrics import TrackingMetrics, tracking_metrics
from afmcore.pipeline.device import BlockResult
from afmcore.pipeline.plan import LineDrive

__all__ = ["LineMeasurement", "bin_row", "measure_line"]


def bin_row(v_z_v: np.ndarray, n_forward: int, pixels: int) -> np.ndarray:
    """The image row: the forward half's deflection averaged into ``pixels`` bins by sample
    index, i.e. against the *desired* position (constant-height imaging, §4.3)."""
    vz = np.asarray(v_z_v, dtype=float)[:n_forward]
    bins = (np.arange(vz.shape[0]) * pixels) // max(vz.shape[0], 1)
    counts = np.bincount(bins, minlength=pixels)
    return np.bincount(bins, weights=vz, minlength=pixels) / np.maximum(counts, 1)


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
    if block.x_hat_v.shape[0] != n:
        raise ValueError(f"block: {block.x_hat_v.shape[0]} samples for a line of {n}")
    if use_true_position and block.x_true_um is not None:
        x = np.asarray(block.x_true_um, dtype=float)
        on_true = True
    else:
        x = np.asarray(block.x_hat_v, dtype=float) * sensor_um_per_v
        on_true = False
    err = drive.x_opt_um - x
    a = drive.a_pp_um
    e_abs_max = float(np.max(np.abs(err))) if n else 0.0
    ss = float(np.dot(err, err))
    row = bin_row(block.v_z_v, drive.n_forward, pixels) if pixels else None
    return LineMeasurement(
        drive=drive,
        x_um=x,
        error_um=err,
        row_v=row,
        e_max_pct=100.0 * e_abs_max / a,
        e_rms_pct=100.0 * math.sqrt(ss / n) / a,
        e_sumsq_norm=ss / (a * a),
        resonance_hz=float(resonance_hz),
        on_true_position=on_true,
    )
