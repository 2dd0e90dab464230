"""The ``sim`` device: the digital twin behind the bridge's driver interface.

A thin adapter over :class:`afmcore.twin.device.TwinDevice` (the twin behind the device
contract of :mod:`afmcore.pipeline`): it builds the device for the bridge's sample rate and
output limit, maps the server's controller JSON onto ``TwinDevice.configure``, sets the
sample for the scan, and records every output written. The twin plays the real rig of
Fig. 3: an analog notch + PID controller (its parameters come with ``configure``), the
piezo with its mismatch, hysteresis and creep, the x sensor and the cantilever reading a
collagen-like sample.

* ``x_ref_v`` is x̂_ref (V), the reference of the twin's feedback loop;
* ``u_ff_v`` is added at the plant input (Eq. 12); in mode "dc" the loop is open and
  u = u_ff (Eq. 11);
* ``y_v`` moves the slow axis (``y_um_per_v``); the y axis is not dynamic in the twin, so
  a block is imaged at the y of its first sample;
* ``v_z_v`` is the deflection at every sample (constant-height contact mode).

Every output value written is recorded (``record_path``: CSV lines
``t_s,x_ref_v,u_ff_v,y_v,u_v`` for the last sample of each block and every sample of a
fail-safe ramp), so tests can check that the outputs reach 0 V after a link loss.
"""

from __future__ import annotations

import os
import threading

import numpy as np

from bridge.drivers.base import BlockResult, DaqDriver

Y_UM_PER_V = 3.2  # slow-axis calibration of the simulated stage (µm/V)


class SimTwinDriver(DaqDriver):
    name = "sim"

    def __init__(
        self,
        seed: int = 0,
        record_path: str | None = None,
        sample_rate_hz: float = 100_000.0,
        amp_limit_v: float = 10.0,
    ) -> None:
        self.seed = int(seed)
        self.record_path = record_path
        self.sample_rate_hz = float(sample_rate_hz)
        self.amp_limit_v = float(amp_limit_v)
        self.device = None
        self.profile = None
        self.mode = "dc"
        self._last = {"x_ref": 0.0, "u_ff": 0.0, "y": 0.0, "u": 0.0}
        self._sample_key = None
        self._lock = threading.Lock()
        self._rec = None

    @property
    def engine(self):
        """The device's :class:`~afmcore.twin.engine.TwinEngine` (None before ``open``)."""
        return None if self.device is None else self.device.engine

    # -- helpers -------------------------------------------------------------------------
    def _build(self, sample_rate_hz: float) -> None:
        import dataclasses

        from afmcore.twin.device import TwinDevice
        from afmcore.twin.profile import default_twin_profile

        base = default_twin_profile()
        amp = dataclasses.replace(base.amplifier, v_min=-self.amp_limit_v, v_max=self.amp_limit_v)
        self.profile = dataclasses.replace(base, amplifier=amp).with_sample_rate(sample_rate_hz)
        self.sample_rate_hz = float(self.profile.sample_rate_hz)
        self.device = TwinDevice(
            self.profile, np.random.default_rng(self.seed), y_um_per_v=Y_UM_PER_V
        )
        self.mode = "dc"
        self._sample_key = None

    def _record(self, t_s: float, x_ref: float, u_ff: float, y: float, u: float) -> None:
        if self._rec is not None:
            self._rec.write(f"{t_s:.6f},{x_ref:.6g},{u_ff:.6g},{y:.6g},{u:.6g}\n")
            self._rec.flush()
            os.fsync(self._rec.fileno())

    # -- DaqDriver ---------------------------------------------------------------------------
    def open(self) -> dict:
        self._build(self.sample_rate_hz)
        if self.record_path:
            self._rec = open(self.record_path, "a", encoding="utf-8")  # noqa: SIM115
        # compile the loop now, not on the first block
        self.device.run_block(np.zeros(8), np.zeros(8), np.zeros(8))
        return {
            "driver": self.name,
            "sample_rate_hz": self.sample_rate_hz,
            "limit_v": self.amp_limit_v,
            "y_um_per_v": Y_UM_PER_V,
            "reference_scale": self.profile.scanner.reference_scale,
            "sensor_um_per_v": self.profile.scanner.sensor_um_per_v,
            "controller": "analog-equivalent notch + PID (configure sets it)",
        }

    def close(self) -> None:
        if self._rec is not None:
            self._rec.close()
            self._rec = None

    def configure(self, sample_rate_hz: float, controller: dict | None) -> dict:
        from afmcore.feedback import ControllerDesign

        if abs(sample_rate_hz - self.sample_rate_hz) > 1e-9 * self.sample_rate_hz:
            self._build(sample_rate_hz)
        applied: dict = {"sample_rate_hz": self.sample_rate_hz}
        if controller:
            mode = controller.get("mode", "inv")
            if mode not in ("dc", "fb", "inv"):
                raise ValueError(f"controller.mode: must be dc, fb or inv, got {mode!r}")
            fields = {
                k: controller[k] for k in ("kc", "pid", "notch", "notch_enabled") if k in controller
            }
            design = ControllerDesign.from_dict(fields)
            self.mode = mode if design.kc > 0 else "dc"
            self.device.configure(design if design.kc > 0 else None, self.mode != "dc")
            applied.update({"mode": self.mode, "kc": design.kc})
        scan = (controller or {}).get("scan") or {}
        if scan:
            self._set_sample(float(scan.get("scan_size_um", 2.4)), int(scan.get("seed", 0)))
            applied["scan_size_um"] = float(scan.get("scan_size_um", 2.4))
        return applied

    def _set_sample(self, scan_size_um: float, seed: int) -> None:
        from afmcore.twin.sample import generate_collagen

        key = (scan_size_um, seed)
        if key == self._sample_key:
            return
        raw = generate_collagen(scan_size_um, np.random.default_rng(seed), self.profile.sample)
        self.device.set_topography(raw.dilated(self.profile.imaging.tip_radius_nm))
        self._sample_key = key

    def run_block(self, x_ref_v, u_ff_v, y_v) -> BlockResult:
        with self._lock:
            res = self.device.run_block(x_ref_v, u_ff_v, y_v)
            self._last = {
                "x_ref": float(np.asarray(x_ref_v)[-1]),
                "u_ff": float(np.asarray(u_ff_v)[-1]),
                "y": float(np.asarray(y_v)[-1]),
                "u": float(res.u_v[-1]),
            }
            self._record(self.device.t_s, *self._last.values())
            res.info = {"saturation": dict(res.saturation), "t0_s": res.t0_s}
            return res

    def ramp_to_zero(self, duration_s: float) -> None:
        """Open the loop and ramp the drive (and the other outputs) linearly to 0 V."""
        with self._lock:
            if self.device is None:
                return
            dev = self.device
            n = max(2, int(round(duration_s * self.sample_rate_hz)))
            frac = np.linspace(1.0, 0.0, n)
            t0 = dev.t_s
            dev.ramp_to_zero(duration_s)
            u_applied = dev.last_ramp_u_v
            last = dict(self._last)
            for i in np.unique(np.linspace(0, n - 1, 11).astype(int)):
                self._record(
                    t0 + (i + 1) / self.sample_rate_hz,
                    last["x_ref"] * frac[i],
                    last["u_ff"] * frac[i],
                    last["y"] * frac[i],
                    float(u_applied[i]),
                )
            self._last = {"x_ref": 0.0, "u_ff": 0.0, "y": 0.0, "u": dev.last_drive_v}

    def outputs_v(self) -> dict[str, float]:
        return dict(self._last)
