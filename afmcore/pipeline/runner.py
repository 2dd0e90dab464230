"""RasterRunner: the one scan loop, over any :class:`~afmcore.pipeline.device.ScanDevice`.

Every device goes through it — the twin in a notebook (:class:`afmcore.twin.TwinScanner`),
the twin, the linear device or the bridge behind the server
(:class:`server.scanner.device_backend.DeviceBackend`). It holds, once:

* **calibration** (§4.2): the DC gain k of Eq. 11 from two periods of a slow triangle of
  the scan size played open loop (``calibration_rate_hz``, starting at 0, rising) with
  u = x_d / k₀ (k₀ the model's DC gain); k = ptp(x) / ptp(u) over the second period, x the
  sensor's reading. Both pass the same 0.2 ms moving average first: it keeps the sensor's
  white noise out of the peak-to-peak and, for a linear scanner, shaves both peaks alike,
  so the ratio stays exact. An :class:`~afmcore.pipeline.device.IdentifyingDevice` (the
  twin) measures it off the scan, on a fresh copy of itself; any other device plays it
  (outputs ramped to 0 V first, the scan re-positioned after). Cached per (size, model);
* **planning** through the :class:`~afmcore.pipeline.LinePlanner` (Eqs. 9–12) and the
  **span check**: a reference x_opt spanning less than
  :data:`~afmcore.scan_rules.MIN_REFERENCE_FRACTION` of the scan size is refused;
* **positioning**: a raised-cosine move from the last commanded outputs to the raster
  start, then at least ``max(settle_lines, ceil(settle_s · line rate))`` settle lines at
  the first row's y; nothing is recorded. It runs before the first line, after a stop,
  and whenever the trajectory changes (line rate or scan size): switching from one
  steady line to another at full speed rings the resonance for several lines (measured
  on the twin, 150 → 300 Hz in mode "inv": 31 % e_max on the first line, 5 % steady);
* **block play**: a line is one block; a
  :class:`~afmcore.pipeline.device.BatchingDevice` plays several lines of one drive in one
  call, and the lines a caller does not use are rewound exactly (:meth:`Played.keep`);
* **measurement** once, after the device (:func:`~afmcore.pipeline.measure_batch`,
  Eqs. 14–15; Eq. 16 on demand) and **frame accumulation** (:class:`FrameAccumulator`);
* the **z axis** of a :class:`~afmcore.pipeline.device.ZAxisDevice` (constant-force
  imaging, configured by the caller with ``configure_z``): while it is on, each recorded
  line is one block and the device runs its z loop over it (``run_z_line``), the result in
  :attr:`Played.z`;
* a **feedforward source** (:class:`FeedforwardSource`, e.g. the learned feedforward of
  :mod:`afmcore.ilc`) that prepares the drive of mode "ilc" from the plan and learns from
  each block played; a line counts as back to back with the last learned one only if no
  other block (positioning, settle lines, calibration, another mode) came between.

Settings the runner refuses raise :class:`~afmcore.errors.ParameterError` naming the
field; the device's own errors pass through. The server translates both to API errors.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from afmcore.errors import ParameterError
from afmcore.pipeline.device import (
    BatchingDevice,
    BlockResult,
    IdentifyingDevice,
    ScanDevice,
    ZAxisDevice,
)
from afmcore.pipeline.measure import LinesMeasurement, bin_rows, measure_batch
from afmcore.pipeline.plan import LineDrive, LinePlanner, model_fingerprint
from afmcore.scan_rules import MIN_REFERENCE_FRACTION
from afmcore.trajectory import RasterScan, triangle_wave

__all__ = ["FeedforwardSource", "FrameAccumulator", "Played", "RasterRunner"]

_SMOOTH_S = 2e-4  # moving average of the calibration's sensor reading and drive


@runtime_checkable
class FeedforwardSource(Protocol):
    """A feedforward that is learned from the blocks played (mode "ilc")."""

    def prepare(self, drive: LineDrive, *, model: Any, design: Any) -> LineDrive:
        """The drive to play for the planned line ``drive`` (seeded from its u_opt)."""

    def learn(self, block: BlockResult, *, contiguous: bool) -> dict:
        """Learn from the block just played with the prepared drive; returns the status."""


@dataclass
class Played:
    """``lines`` lines of one drive as the device read them, measured (row j = line
    ``first_line + j``): ``x_hat_v``, ``x_true_um`` (or None), ``u_v`` (or None) (k, n);
    ``sat`` (k, len(sat_keys)) clipped samples; ``t0_s`` (k,); ``rows_v`` the image rows
    (k, pixels) or None; ``measured`` the :class:`LinesMeasurement`; ``block_s`` the
    device call's wall time; ``learned`` the feedforward source's status (mode "ilc")."""

    drive: LineDrive
    first_line: int
    x_hat_v: np.ndarray
    x_true_um: np.ndarray | None
    u_v: np.ndarray | None
    sat: np.ndarray
    sat_keys: tuple
    t0_s: np.ndarray
    rows_v: np.ndarray | None = None
    measured: LinesMeasurement | None = None
    block_s: float = 0.0
    learned: dict | None = None
    #: the z line of a ZAxisDevice with its z loop on (the device's type), else None
    z: Any = None
    _rewind: Any = field(default=None, repr=False)

    @property
    def lines(self) -> int:
        return int(self.x_hat_v.shape[0])

    def saturation(self, j: int) -> dict[str, int]:
        return dict(zip(self.sat_keys, self.sat[j].tolist(), strict=True))

    def keep(self, n: int) -> None:
        """Keep the first ``n`` lines; the device is rewound exactly past the others."""
        if n < self.lines and self._rewind is not None:
            self._rewind(n)
        self._rewind = None


class FrameAccumulator:
    """A frame being scanned: the image (rows not scanned are NaN), the max of e_max and
    the sample-weighted RMS over its lines, the modes in order, clipped samples by kind."""

    def __init__(self, raster: RasterScan) -> None:
        self.raster = raster
        self.image = np.full((raster.pixels, raster.pixels), np.nan)
        self.lines = 0
        self.e_max_pct = 0.0
        self._ss = 0.0
        self._n = 0
        self.modes: list[str] = []
        self._sat: dict[tuple, list[int]] = {}  # clipped samples per kind, per key order
        self._of: tuple = (None, None)  # (played, its per-line lists)

    def add(self, played: Played, j: int) -> None:
        """Add line ``j`` of ``played`` (per line: a few list lookups, no numpy)."""
        if self._of[0] is not played:
            m = played.measured
            lists = (m.e_max_pct.tolist(), m.e_sumsq_norm.tolist(), played.sat.tolist())
            self._of = (played, lists)
        e_max, ss, sat = self._of[1]
        rows = played.measured.row_v
        if rows is not None:
            self.image[played.first_line + j] = rows[j]
        self.lines += 1
        if e_max[j] > self.e_max_pct:
            self.e_max_pct = e_max[j]
        self._ss += ss[j]
        self._n += played.drive.samples_per_line
        self._count(played, sat[j])

    def add_block(self, played: Played, k: int | None = None) -> None:
        """Add the first ``k`` lines of ``played`` (default all) at once: the same
        frame, bit for bit, as :meth:`add` of each line in order (the sums and maxima
        taken in line order; the image rows and clipped counts as one slice each)."""
        n_lines = played.lines
        if k is None:
            k = n_lines
        elif isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k <= n_lines:
            raise ParameterError("k", f"must be an int in [0, {n_lines}], got {k!r}")
        if k == 0:
            return
        m = played.measured
        rows = m.row_v
        if rows is not None:
            self.image[played.first_line : played.first_line + k] = rows[:k]
        self.lines += k
        e_max = self.e_max_pct
        for v in m.e_max_pct[:k].tolist():
            if v > e_max:
                e_max = v
        self.e_max_pct = e_max
        ss = self._ss
        for v in m.e_sumsq_norm[:k].tolist():
            ss += v
        self._ss = ss
        self._n += k * played.drive.samples_per_line
        self._count(played, played.sat[:k].sum(axis=0).tolist())

    def _count(self, played: Played, clipped) -> None:
        """:meth:`add`'s and :meth:`add_block`'s common step: the drive's mode (once per
        run of lines in one mode) and ``clipped`` samples by kind (``played.sat_keys``)."""
        mode = played.drive.mode
        if not self.modes or self.modes[-1] != mode:
            self.modes.append(mode)
        acc = self._sat.get(played.sat_keys)
        if acc is None:
            acc = self._sat[played.sat_keys] = [0] * len(played.sat_keys)
        for q, v in enumerate(clipped):
            acc[q] += v

    @property
    def saturation(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for keys, counts in self._sat.items():
            for k, v in zip(keys, counts, strict=True):
                out[k] = out.get(k, 0) + int(v)
        return out

    @property
    def e_rms_pct(self) -> float:
        return 100.0 * math.sqrt(self._ss / self._n) if self._n else 0.0

    @property
    def metrics(self) -> dict:
        return {"lines": self.lines, "e_max_pct": self.e_max_pct, "e_rms_pct": self.e_rms_pct}


class RasterRunner:
    """The scan loop over ``device`` (see the module docstring for what it holds).

    ``feedforward``: the source of mode "ilc" (None: that mode is refused);
    ``use_true_position``: measure against the device's true position where it knows it
    (the twin's ``metrics_on="true"``); ``ramp_s``: the ramp to 0 V on :meth:`safe`.
    """

    def __init__(
        self,
        device: ScanDevice,
        *,
        settle_s: float = 0.05,
        settle_lines: int = 2,
        preroll_s: float = 0.02,
        calibrate_dc_gain: bool = True,
        calibration_rate_hz: float = 5.0,
        use_true_position: bool = False,
        ramp_s: float = 0.05,
        planner_cache: int = 64,
        feedforward: FeedforwardSource | None = None,
    ) -> None:
        if not isinstance(device, ScanDevice):
            raise ParameterError("device", "does not implement the ScanDevice contract")
        self.device = device
        # capabilities, checked once (a runtime-checkable isinstance walks the protocol)
        self._batching = isinstance(device, BatchingDevice)
        self._identifying = isinstance(device, IdentifyingDevice)
        self._z_axis = isinstance(device, ZAxisDevice)
        self.sample_rate_hz = float(device.sample_rate_hz)
        self.planner = LinePlanner(self.sample_rate_hz, cache_size=planner_cache)
        self.settle_s = float(settle_s)
        self.settle_lines = int(settle_lines)
        self.preroll_s = float(preroll_s)
        self.calibrate = bool(calibrate_dc_gain)
        self.calibration_rate_hz = float(calibration_rate_hz)
        self.use_true_position = bool(use_true_position)
        self.ramp_s = float(ramp_s)
        self.feedforward = feedforward
        self.positioned = False
        self.dc_gains: dict = {}  # (size, model fingerprint) → k
        self._configured: tuple | None = None
        self._last = (0.0, 0.0, 0.0)  # last commanded x̂_ref, u_ff, y (V)
        self.clock_samples = 0
        self.saturation_total: dict[str, int] = {}
        self._learned_end = -1
        self._shape: tuple | None = None  # (samples per line, scan size) last played
        self._last_fp: tuple = (None, None)
        self._last_plan: tuple = (None, None, None, None, None)  # see plan()
        self._last_y: tuple = (None, None)  # (raster, its pixel_y_um())
        # what was planned last, and counts (for tests and diagnostics)
        self.last_drive: LineDrive | None = None
        self.configures = 0
        self.calibrations = 0

    # --- state ---------------------------------------------------------------------------
    def forget(self) -> None:
        """Forget what was configured, calibrated and positioned (e.g. another link)."""
        self._configured = None
        self.positioned = False
        self.dc_gains.clear()

    def safe(self) -> None:
        """Outputs to 0 V (the device ramps); configure and position again afterwards."""
        self.positioned = False
        self._configured = None
        self.device.ramp_to_zero(self.ramp_s)
        self._last = (0.0, 0.0, 0.0)

    def configure(self, design, closed_loop: bool) -> None:
        """Install ``design`` and open/close the loop, only when either changed."""
        key = (design, bool(closed_loop))
        if key == self._configured:
            return
        self.device.configure(design, bool(closed_loop))
        self._configured = key
        self.configures += 1

    def play_block(self, x_ref_v, u_ff_v, y_v) -> BlockResult:
        """Play one block as it is (the outputs and the clock are tracked)."""
        n = len(x_ref_v)
        block = self.device.run_block(x_ref_v, u_ff_v, y_v)
        if np.shape(block.x_hat_v) != (n,) or np.shape(block.v_z_v) != (n,):
            raise ParameterError(
                "block", f"the device returned {np.shape(block.x_hat_v)} samples for {n}"
            )
        self._last = (float(x_ref_v[-1]), float(u_ff_v[-1]), float(y_v[-1]))
        self._count(n, block.saturation)
        return block

    def _count(self, n: int, saturation: dict) -> None:
        self.clock_samples += n
        tot = self.saturation_total
        for k, v in saturation.items():
            tot[k] = tot.get(k, 0) + int(v)

    # --- calibration and planning ----------------------------------------------------------
    def dc_gain(self, model, scan_size_um: float) -> float:
        """k of Eq. 11 (§4.2, module docstring); the model's DC gain when not calibrating."""
        if not self.calibrate:
            return float(model.dc_gain())
        key = (float(scan_size_um), self._fingerprint(model))
        k = self.dc_gains.get(key)
        if k is not None:
            return k
        k0 = float(model.dc_gain())
        fs = self.sample_rate_hz
        n = max(8, int(round(fs / self.calibration_rate_hz)))
        u = np.ascontiguousarray(np.roll(triangle_wave(n, scan_size_um), -(n // 4)) / k0)
        if self._identifying:
            x_hat = np.asarray(self.device.identify(np.tile(u, 2), fs, 0), dtype=float)[n:]
        else:
            zeros = np.zeros(n)
            self.safe()
            self.configure(None, False)
            self.play_block(zeros, u, zeros)
            x_hat = np.asarray(self.play_block(zeros, u, zeros).x_hat_v, dtype=float)
            self.positioned = False
        w = np.ones(max(1, int(round(_SMOOTH_S * fs))))
        xs = np.convolve(x_hat * self.device.sensor_um_per_v, w / w.size, "valid")
        us = np.convolve(u, w / w.size, "valid")
        k = float(np.ptp(xs) / np.ptp(us)) if np.ptp(xs) > 0 else k0
        if not (math.isfinite(k) and k != 0):
            raise ParameterError("calibration", f"the DC-gain calibration gave k = {k}")
        self.dc_gains[key] = k
        self.calibrations += 1
        return k

    def _fingerprint(self, model) -> tuple:
        """model_fingerprint, remembered for the last model object (models are frozen)."""
        last = self._last_fp
        if last[0] is not model:
            last = self._last_fp = (model, model_fingerprint(model))
        return last[1]

    def plan(self, *, model, reference_scale: float, mode: str, weights, raster) -> LineDrive:
        """The line's drive (Eqs. 9–12) with the calibrated k; refuses a reference that
        spans less than MIN_REFERENCE_FRACTION of the scan or a non-finite feedforward.
        The same objects as the last call (models, weights and rasters are frozen) with
        the same k give the last call's drive without asking the planner again."""
        k = self.dc_gain(model, raster.scan_size_um)
        last = self._last_plan
        if (
            last[0] is model
            and last[2] is weights
            and last[3] is raster
            and last[1] == (reference_scale, mode, k)
        ):
            return last[4]
        d = self.planner.plan(
            model=model,
            reference_scale=reference_scale,
            mode=mode,
            weights=weights,
            scan=raster,
            k_dc_um_per_v=k,
        )
        size = raster.scan_size_um
        if not (d.a_pp_um >= MIN_REFERENCE_FRACTION * size):
            raise ParameterError(
                "weights",
                f"the reference x_opt (Eq. 10) spans {d.a_pp_um:.3g} µm, less than "
                f"{MIN_REFERENCE_FRACTION:g} of the {size:g} µm scan: R/Q suppresses the "
                "harmonics of the line (Eq. 9), there is too little to track",
            )
        if not np.all(np.isfinite(d.u_ff_v)):
            raise ParameterError("weights", "the feedforward is not finite")
        self._last_plan = (model, (reference_scale, mode, k), weights, raster, d)
        return d

    def _pixel_y_um(self, raster: RasterScan) -> np.ndarray:
        """``raster.pixel_y_um()``, kept for the last raster (read-only)."""
        last = self._last_y
        if last[0] is not raster:
            ys = raster.pixel_y_um()
            ys.setflags(write=False)
            last = self._last_y = (raster, ys)
        return last[1]

    # --- playing ---------------------------------------------------------------------------
    def position(self, drive: LineDrive, y0_v: float) -> None:
        """Move smoothly (raised cosine) from the last commanded outputs to the raster
        start, then run the settle lines at the first row's y; nothing is recorded."""
        n = max(2, int(round(self.preroll_s * self.sample_rate_hz)))
        s = 0.5 * (1 - np.cos(np.pi * np.arange(1, n + 1) / n))
        xr0, uf0, y_last = self._last
        x_ref = xr0 + (drive.x_ref_v[0] - xr0) * s
        if drive.mode == "fb":
            u_ff = uf0 * (1 - s)
        else:  # the DC-gain input of the position (Eq. 11) carries the move
            u_ff = x_ref / drive.reference_scale / drive.k_dc_um_per_v
        y = y_last + (y0_v - y_last) * s
        self.play_block(np.ascontiguousarray(x_ref), np.ascontiguousarray(u_ff), y)
        y_hold = np.full(drive.samples_per_line, y0_v)
        lines = max(self.settle_lines, math.ceil(self.settle_s * drive.line_rate_hz))
        for _ in range(lines):
            self.play_block(drive.x_ref_v, drive.u_ff_v, y_hold)
        self.positioned = True

    def run(
        self,
        *,
        model,
        reference_scale: float,
        mode: str,
        weights,
        design,
        raster: RasterScan,
        line: int,
        lines: int = 1,
        image: bool = True,
        resonance_hz: float,
    ) -> Played:
        """Plan, configure, position if needed, play and measure ``lines`` lines of one
        drive from row ``line`` (several only on a BatchingDevice and never while
        learning); a caller that uses fewer calls :meth:`Played.keep`."""
        drive = self.plan(
            model=model, reference_scale=reference_scale, mode=mode, weights=weights, raster=raster
        )
        self.last_drive = drive
        self.configure(design, drive.closed_loop)
        learning = mode == "ilc"
        if learning:
            if self.feedforward is None:
                raise ParameterError("mode", "this scanner has no learning feedforward")
            drive = self.feedforward.prepare(drive, model=model, design=design)
        shape = (drive.samples_per_line, drive.scan_size_um)
        if shape != self._shape:  # a new trajectory: settle on it before recording
            self.positioned, self._shape = False, shape
        y_um_per_v = self.device.y_um_per_v
        if not self.positioned:
            self.position(drive, float(self._pixel_y_um(raster)[line]) / y_um_per_v)
        contiguous = self.clock_samples == self._learned_end
        batch = self._batching
        z_on = self._z_axis and self.device.z_enabled
        k = 1 if learning or z_on or not batch else max(1, min(int(lines), raster.pixels - line))
        played = self._play(drive, raster, line, k, image, batch)
        if z_on:  # the z loop over the line just played (the device's own record of it)
            played.z = self.device.run_z_line(drive.x_opt_um, drive.n_forward, raster.pixels)
        if learning:
            b = BlockResult(
                x_hat_v=played.x_hat_v[0],
                v_z_v=np.zeros(drive.samples_per_line),
                u_v=None if played.u_v is None else played.u_v[0],
                saturation=played.saturation(0),
            )
            played.learned = self.feedforward.learn(b, contiguous=contiguous)
            self._learned_end = self.clock_samples
        played.measured = measure_batch(
            drive,
            played.x_hat_v,
            sensor_um_per_v=self.device.sensor_um_per_v,
            resonance_hz=resonance_hz,
            row_v=played.rows_v,
            x_true_um=played.x_true_um,
            use_true_position=self.use_true_position,
        )
        return played

    def _play(self, drive, raster, line, k, image, batch) -> Played:
        n = drive.samples_per_line
        t_call = time.perf_counter()
        rewind = None
        if batch:  # each row's y held over its line (a batching device reads y per line)
            dev = self.device
            ys = np.ascontiguousarray(self._pixel_y_um(raster)[line : line + k] / dev.y_um_per_v)
            cp = dev.checkpoint() if k > 1 else None
            ln = dev.run_lines(
                drive.x_ref_v,
                drive.u_ff_v,
                ys,
                image_samples=drive.n_forward if image else 0,
                pixels=raster.pixels,
                checked=False,
            )
            keys = ln.sat_keys
            self._last = (float(drive.x_ref_v[-1]), float(drive.u_ff_v[-1]), float(ys[-1]))
            self._count(k * n, dict(zip(keys, ln.sat.sum(axis=0).tolist(), strict=True)))
            rows = ln.row_v if image else None
            x_hat, x_true, u_v, sat, t0 = ln.x_hat_v, ln.x_true_um, ln.u_v, ln.sat, ln.t0_s
            if cp is not None:

                def rewind(keep: int) -> None:
                    dev.rewind(cp, ln, keep)
                    self.clock_samples -= (k - keep) * n
                    for q, c in zip(keys, ln.sat[keep:].sum(axis=0).tolist(), strict=True):
                        self.saturation_total[q] -= c
                    self._last = self._last[:2] + (float(ys[max(keep - 1, 0)]),)

        else:
            y_v = raster.y_line_um(line) / self.device.y_um_per_v
            t_clock = self.clock_samples / self.sample_rate_hz
            b = self.play_block(drive.x_ref_v, drive.u_ff_v, y_v)
            keys = tuple(b.saturation)
            x_hat = np.asarray(b.x_hat_v, dtype=float)[None, :]
            x_true = None if b.x_true_um is None else np.asarray(b.x_true_um)[None, :]
            u_v = None if b.u_v is None else np.asarray(b.u_v)[None, :]
            sat = np.array([[int(v) for v in b.saturation.values()]], dtype=np.int64)
            t0 = np.array([b.t0_s if math.isfinite(b.t0_s) else t_clock])
            vz = np.asarray(b.v_z_v, dtype=float)[None, :]
            rows = bin_rows(vz, drive.n_forward, raster.pixels) if image else None
        return Played(
            drive=drive,
            first_line=line,
            x_hat_v=x_hat,
            x_true_um=x_true,
            u_v=u_v,
            rows_v=rows,
            sat=sat.reshape(x_hat.shape[0], len(keys)),
            sat_keys=keys,
            t0_s=t0,
            block_s=time.perf_counter() - t_call,
            _rewind=rewind,
        )
