"""DeviceBackend: the server's scanner over any scan device — the link, the epochs and the
translation to API errors around the one raster runner.

For every raster line the service asks for, the backend hands the command's model, mode,
inversion weights, controller and raster to :class:`afmcore.pipeline.runner.RasterRunner`
(calibration of Eq. 11's k, planning of Eqs. 9–12, positioning, the block, the measurement
of Eqs. 14–16, the learned feedforward of mode "ilc") and turns what it played into the
service's :class:`~server.scanner.base.LineData`. What is the server's own:

* the **link**: an :class:`~afmcore.pipeline.device.OpenableDevice` is opened and closed
  with the backend; a :class:`~afmcore.pipeline.device.LinkedDevice` (the bridge) is
  checked before every line; when its ``link_epoch`` changes (a reconnect:
  maybe another rig) the runner forgets what it configured, calibrated and positioned;
* **frames**: a :class:`~afmcore.pipeline.device.FramedDevice` (the twin) is told each
  frame's size and seed, and gives the frame's extras (the image distortion);
* **errors**: a setting the runner or the device refuses (ParameterError, ValueError)
  becomes a :class:`~server.scanner.base.BackendError` naming the scanner;
* the **z axis** of a :class:`~afmcore.pipeline.device.ZAxisDevice` (the twin): each line
  configures it from the command (imaging "constant_force": the controller's ``z``
  section; else off), and its line becomes the stream's ``z`` traces, the image channels
  and the z metrics; a guard trip (force limit, crash guard) is the line's ``fault``;
  constant force on a device without a z axis is refused;
* the learner's **REST views** (status with its history, reset, snapshot, restore), over
  the runner's :class:`~afmcore.ilc.LearnedFeedforward` source; its guard keeps the learned
  drive within the amplifier's range and slew (:meth:`DeviceBackend.set_ilc_limits`); the
  stated model uncertainty defaults to the paper's (Fig. 2: < 27 % below 1 kHz).
"""

from __future__ import annotations

import contextlib
import math
import threading

import numpy as np

from afmcore.errors import ParameterError
from afmcore.ilc import (
    DriveLimits,
    IlcKey,
    IlcLearner,
    IlcSnapshot,
    LearnedFeedforward,
    ModelUncertainty,
)
from afmcore.pipeline.device import (
    FramedDevice,
    IdentifyingDevice,
    LinkedDevice,
    OpenableDevice,
    ZAxisDevice,
)
from afmcore.pipeline.plan import model_fingerprint
from afmcore.pipeline.runner import FrameAccumulator, RasterRunner
from server.scanner.base import BackendError, FrameSpec, LineCommand, LineData, LinkLost

__all__ = ["DeviceBackend", "METRIC_KEYS"]

#: The Eq. 16 entries of a line's metrics dict (besides e_max_pct / e_rms_pct).
METRIC_KEYS = ("e_s_db", "e_n_db", "f_n_hz", "harmonic")


def _z_fault(zl, cmd: LineCommand) -> str | None:
    """The fault text of a z line the guard stopped (None when it ran to the end)."""
    if zl.stop_index < 0:
        return None
    where = (
        f"line {cmd.line} of frame {cmd.frame.frame_id} (sample {zl.stop_index} of {zl.samples})"
    )
    if zl.stop_reason == "force limit":
        what = (
            f"z force limit: the measured force passed the {zl.force_limit_nn:g} nN limit on "
            f"{where}"
        )
    else:
        what = f"z crash guard: the z drive reached its rails on {where}"
    return what + "; the z piezo retracted and the scan stopped"


@contextlib.contextmanager
def _refused(name: str, what: str):
    """A ParameterError/ValueError inside becomes "<name> refused <what>: …"."""
    try:
        yield
    except BackendError:
        raise
    except (ParameterError, ValueError) as exc:
        raise BackendError(f"{name} refused {what}: {exc}") from exc


class DeviceBackend:
    """The :class:`~server.scanner.base.ScannerBackend` over ``device``.

    The runner's settings (``settle_s``, ``settle_lines``, ``preroll_s``,
    ``calibrate_dc_gain``, ``calibration_rate_hz``, ``use_true_position``, ``ramp_s``,
    ``planner_cache``) are passed on (:class:`RasterRunner`); ``ilc_limits`` the
    amplifier's range and slew for the learner (default ±10 V, no slew limit;
    :meth:`set_ilc_limits` from the server's amp limit), ``ilc_slew_v_per_s`` the slew
    :meth:`set_ilc_limits` uses, ``ilc_uncertainty`` the stated model uncertainty (default
    the paper's), ``ilc_prewarp_hz`` the device controller's prewarp frequency.
    """

    def __init__(
        self,
        device,
        *,
        name: str,
        ilc_limits: DriveLimits | None = None,
        ilc_slew_v_per_s: float = math.inf,
        ilc_uncertainty: ModelUncertainty | None = None,
        ilc_prewarp_hz: float | None = None,
        **runner_settings,
    ) -> None:
        self.device = device
        self.name = name
        self.sample_rate_hz = float(device.sample_rate_hz)
        self.ilc = LearnedFeedforward(
            IlcLearner(None, ilc_limits, ilc_uncertainty),
            sensor_um_per_v=device.sensor_um_per_v,
            prewarp_hz=ilc_prewarp_hz,
        )
        self.ilc_learner = self.ilc.learner
        self._ilc_slew = float(ilc_slew_v_per_s)
        self.runner = RasterRunner(device, feedforward=self.ilc, **runner_settings)
        self.planner = self.runner.planner
        self._link = device if isinstance(device, LinkedDevice) else None
        self._z_device = device if isinstance(device, ZAxisDevice) else None
        self._z_in = None  # the ZIn the z axis was last configured from
        self._epoch = self._link.link_epoch if self._link else 0
        self._lock = threading.RLock()
        self._open = False
        self._spec: FrameSpec | None = None
        self._frame: FrameAccumulator | None = None
        self._frame_info: dict = {}
        self._resonance: tuple | None = None  # (profile_version, f_r)
        # what a line is planned from, derived once per (controller, profile) object: the
        # live state's records are immutable, so the same objects give the same derivation
        # (and the runner's own caches, which compare by identity, then hold across lines)
        self._derived: tuple | None = None
        # what the last line was planned from (for tests and diagnostics)
        self.last_model = None
        self.last_weights = None

    # --- link (a LinkedDevice's) -------------------------------------------------------------
    @property
    def notify(self):
        """The link's up/down hook (None without a link: nothing to report)."""
        return self._link.notify if self._link is not None else None

    @notify.setter
    def notify(self, fn) -> None:
        if self._link is not None:
            self._link.notify = fn

    def open(self) -> None:
        if isinstance(self.device, OpenableDevice):
            try:
                self.device.open()
            except BackendError:
                raise
            except Exception as exc:  # noqa: BLE001 - numba, the twin, the network...
                raise BackendError(f"{self.name} failed to start: {exc}") from exc
        self._open = True

    def close(self) -> None:
        with self._lock:
            if isinstance(self.device, OpenableDevice):
                self._open = False
                self.device.close()
            else:
                self._safe()
                self._open = False

    def connected(self) -> bool:
        return bool(self._link.connected()) if self._link is not None else self._open

    def _check_link(self) -> None:
        if not self.connected():
            if self._link is not None:
                raise LinkLost(f"{self.name} link lost: scanner disconnected")
            raise BackendError(f"{self.name} is not running")
        epoch = self._link.link_epoch if self._link is not None else 0
        if epoch != self._epoch:  # reconnected: maybe another device, never replay
            self._epoch = epoch
            self.runner.forget()

    def _safe(self) -> None:
        """Outputs to 0 V (the device ramps), when the scanner can be reached."""
        if self.connected():
            with contextlib.suppress(BackendError):
                self.runner.safe()
        else:
            self.runner.forget()

    # --- frames ------------------------------------------------------------------------------
    def begin_frame(self, frame: FrameSpec) -> None:
        with self._lock:
            self._spec = frame
            self.runner.positioned = False
            self._frame = None
            self._frame_info = {}
            if isinstance(self.device, FramedDevice):
                self.device.begin_frame(frame.scan_size_um, frame.seed)

    def abort(self) -> None:
        with self._lock:
            self._spec = None
            self._frame = None
            self._safe()

    def frame_info(self) -> dict:
        return dict(self._frame_info)

    def _finish_frame(self, fr: FrameAccumulator) -> None:
        info: dict = {"saturation": dict(fr.saturation), "modes": list(fr.modes)}
        if isinstance(self.device, FramedDevice):
            try:
                info.update(self.device.frame_extras(fr.image, fr.raster) or {})
            except Exception:  # noqa: BLE001 - extras must not fail a frame
                pass
        self._frame_info = info

    # --- lines ---------------------------------------------------------------------------------
    def _resonance_hz(self, cmd: LineCommand) -> float:
        r = self._resonance
        if r is None or r[0] != cmd.profile_version:
            r = self._resonance = (cmd.profile_version, cmd.profile.g_sensor.resonance_hz())
        return r[1]

    def _derive(self, cmd: LineCommand) -> tuple:
        """(G_x of Eq. 4, the inversion weights, the feedback design, the learning
        settings or None) of the command's profile and controller, built once per pair of
        objects (they are immutable records of the live state)."""
        c, p = cmd.controller, cmd.profile
        d = self._derived
        if d is None or d[0] is not c or d[1] is not p:
            ilc = c.ilc_settings() if c.mode == "ilc" else None
            d = self._derived = (c, p, p.g_position, c.weights(), c.design(), ilc)
        return d[2:]

    def run_line(self, cmd: LineCommand) -> LineData:
        with self._lock:
            if not self._open:
                raise BackendError(f"{self.name} is not open")
            self._check_link()
            if self._spec is None or cmd.frame.frame_id != self._spec.frame_id:
                self.begin_frame(cmd.frame)
            c = cmd.controller
            self._configure_z(cmd)
            with _refused(self.name, "the settings"):
                raster = self.planner.raster(
                    cmd.frame.scan_size_um, cmd.scan.scan_rate_hz, cmd.frame.pixels
                )
                model, weights, design, ilc_settings = self._derive(cmd)
                if ilc_settings is not None and ilc_settings != self.ilc_learner.settings:
                    self.ilc_learner.configure(settings=ilc_settings)
                played = self.runner.run(
                    model=model,
                    reference_scale=cmd.profile.reference_scale,
                    mode=c.mode,
                    weights=weights,
                    design=design,
                    raster=raster,
                    line=cmd.line,
                    resonance_hz=self._resonance_hz(cmd),
                )
            self.last_model, self.last_weights = model, weights
            fr = self._frame
            if fr is None or fr.raster.pixels != raster.pixels:
                fr = self._frame = FrameAccumulator(raster)
            fr.raster = raster
            fr.add(played, 0)
            if cmd.line == cmd.frame.pixels - 1:
                self._finish_frame(fr)
            frame_metrics = fr.metrics
            ilc = self._ilc_line(played.learned)
        meas = played.measured.line(0)
        drive = played.drive
        try:
            m = meas.metrics.to_dict()
        except ValueError:  # e.g. a line too short for Eq. 16
            m = {}
        zl = played.z
        return LineData(
            z=None if zl is None else zl.traces,
            channels={} if zl is None else zl.rows,
            fault=None if zl is None else _z_fault(zl, cmd),
            x_um=meas.x_um,
            x_opt_um=drive.x_opt_um,
            error_um=meas.error_um,
            deflection=meas.row_v,
            line_period_s=drive.samples_per_line / self.sample_rate_hz,
            t0_s=float(played.t0_s[0]),
            metrics={
                "e_max_pct": meas.e_max_pct,
                "e_rms_pct": meas.e_rms_pct,
                **{k: m.get(k) for k in METRIC_KEYS},
                "frame_e_max_pct": frame_metrics["e_max_pct"],
                "frame_e_rms_pct": frame_metrics["e_rms_pct"],
                "metrics_on": "true" if meas.on_true_position else "sensor",
                **({"ilc": ilc} if ilc is not None else {}),
                **({} if zl is None else zl.metrics),
            },
            saturation={
                "samples": int(played.sat[0].sum()),
                **played.saturation(0),
                "total": dict(self.runner.saturation_total),
            },
            extra={"scan_rate_hz": drive.line_rate_hz, "device_block_s": played.block_s},
        )

    # --- the z axis ------------------------------------------------------------------------------
    def _configure_z(self, cmd: LineCommand) -> None:
        """The z axis for this line: the controller's ``z`` in constant force, else off."""
        force = cmd.scan.imaging == "constant_force"
        if self._z_device is None:
            if force:
                raise BackendError(
                    f"{self.name} refused imaging constant_force: the scanner has no z axis"
                )
            return
        z = cmd.controller.z if force else None
        if z is not self._z_in:
            with _refused(self.name, "the z settings"):
                self._z_device.configure_z(None if z is None else z.loop_settings())
            self._z_in = z

    # --- mode "ilc" -----------------------------------------------------------------------------
    def _ilc_line(self, status) -> dict | None:
        if status is None:
            return None
        return {**status.to_dict(), "contiguous": self.ilc.contiguous, "note": self.ilc.note}

    def set_ilc_limits(self, amp_limit_v: float, slew_v_per_s: float | None = None) -> None:
        """The learner's drive limits: ±``amp_limit_v`` (the gate's range) and the slew
        limit (default ``ilc_slew_v_per_s``: the device's amplifier slew where known)."""
        slew = self._ilc_slew if slew_v_per_s is None else float(slew_v_per_s)
        lim = DriveLimits(-float(amp_limit_v), float(amp_limit_v), slew)
        with self._lock:
            self.ilc_learner.configure(limits=lim)

    def ilc_status(self) -> dict:
        """The learner as GET /controller/ilc shows it (:meth:`LearnedFeedforward.describe`)."""
        with self._lock:
            return self.ilc.describe()

    def ilc_reset(self) -> dict:
        """Forget what was learned: the next line plays u_opt again."""
        with self._lock:
            self.ilc.reset()
        return self.ilc_status()

    def ilc_snapshot(self) -> IlcSnapshot:
        """What was learned (ParameterError "snapshot" when nothing was)."""
        with self._lock:
            return self.ilc_learner.snapshot()

    def ilc_expected_key(self, controller, scan, profile) -> tuple[IlcKey, bool]:
        """The key a line with these settings would have, and whether its model part is
        exact (False until the DC gain for this size and model is calibrated)."""
        with self._lock:
            model, run = profile.g_position, self.runner
            raster = self.planner.raster(scan.scan_size_um, scan.scan_rate_hz, scan.pixels)
            known = run.dc_gains.get((float(scan.scan_size_um), model_fingerprint(model)))
            k = known if known is not None else float(model.dc_gain())
            drive = self.planner.plan(
                model=model,
                reference_scale=profile.reference_scale,
                mode="ilc",
                weights=controller.weights(),
                scan=raster,
                k_dc_um_per_v=k,
            )
            g_cal = model.scaled(k / model.dc_gain())
            key = IlcKey.build(drive, g_cal, controller.design(), self.device.sensor_um_per_v)
            return key, known is not None or not run.calibrate

    def ilc_check_restore(self, snapshot: IlcSnapshot, controller, scan, profile) -> None:
        """ParameterError naming the first key field in which ``snapshot`` differs from
        what these settings would learn (the model only once calibrated: else the check
        of the model is left to the line, where the restore is checked in full)."""
        key, exact = self.ilc_expected_key(controller, scan, profile)
        diff = snapshot.key.first_difference(key)
        if diff is None or (diff == "model" and not exact):
            return
        raise ParameterError(
            diff,
            f"the learned drive is for another {diff} "
            f"({IlcKey.why(diff).split(':')[0]}): not restored",
        )

    def ilc_queue_restore(self, snapshot: IlcSnapshot, label: str) -> None:
        """Restore ``snapshot`` right after the next mode-"ilc" line's prepare."""
        with self._lock:
            self.ilc.queue_restore(snapshot, label)

    # --- identification ------------------------------------------------------------------------
    def measure(self, u_v: np.ndarray, sample_rate_hz: float, seed: int = 0) -> np.ndarray:
        """Open-loop response x̂ (V) of the scanner to ``u_v`` (V), for identification."""
        if abs(sample_rate_hz - self.sample_rate_hz) > 1e-6 * self.sample_rate_hz:
            raise BackendError(
                f"measure: {self.name} runs at {self.sample_rate_hz:g} Hz, not {sample_rate_hz:g}"
            )
        if isinstance(self.device, IdentifyingDevice):
            with _refused(self.name, "the measurement"):
                return np.asarray(self.device.identify(u_v, sample_rate_hz, seed), dtype=float)
        with self._lock:
            self._check_link()
            u = np.ascontiguousarray(u_v, dtype=float)
            z = np.zeros_like(u)
            with _refused(self.name, "the block"):
                self.runner.configure(None, False)
                block = self.runner.play_block(z, u, z)
            self._spec = None
            self._safe()
            return np.asarray(block.x_hat_v, dtype=float)
