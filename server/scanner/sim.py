"""The in-process digital-twin backend: :class:`afmcore.twin.scanner.TwinScanner`, line by line.

Mapping of a :class:`~server.scanner.base.LineCommand` onto the twin:

* mode, controller (notch + PID), inversion weights (cutoff, R/Q, transition), the model
  the feedforward inverts (the server's active model; None = the twin's nominal one when
  they agree) and scan rate → ``TwinScanner.update`` before the line (the twin applies
  them at the start of the next line);
* scan size and pixels → applied at a frame start; a new *seed* builds a new twin (the
  seed draws the sample and the noise), so the loop restarts from rest at that frame;
* the traces are what the instrument measures when the twin's ``metrics_on`` is
  "sensor" (x = 18.9·x̂ with noise and ADC), else the true position; the image row is the
  constant-height deflection (V).

Identification drives a *fresh* twin engine of the same profile open loop, so a measure
never disturbs the scan state. The twin's amplifier clamps at ±``amp_limit_v`` (the same
range the safety gate checks against) and counts every clipped sample.
"""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np

from server.scanner.base import BackendError, FrameSpec, LineCommand, LineData

__all__ = ["TwinBackend", "twin_available"]

log = logging.getLogger("afmtune.scanner.twin")


def twin_available() -> bool:
    try:
        from afmcore.twin.scanner import TwinScanner  # noqa: F401
    except Exception:  # noqa: BLE001 - numba missing, twin half-written, ...
        return False
    return True


class TwinBackend:
    name = "sim"

    def __init__(
        self,
        sample_rate_hz: float = 100_000.0,
        amp_limit_v: float = 10.0,
        profile=None,
        settle_s: float = 0.05,
    ):
        from afmcore.twin.profile import default_twin_profile

        base = profile or default_twin_profile()
        amp = dataclasses.replace(
            base.amplifier, v_min=-float(amp_limit_v), v_max=float(amp_limit_v)
        )
        self.profile = dataclasses.replace(base, amplifier=amp).with_sample_rate(
            float(sample_rate_hz)
        )
        self.sample_rate_hz = float(self.profile.sample_rate_hz)
        self.settle_s = float(settle_s)
        self._scanner = None
        self._seed: int | None = None
        self._gen = None
        self._applied: dict = {}
        self._spec: FrameSpec | None = None
        self._lock = threading.Lock()
        self._open = False
        self._frame_info: dict = {}

    # --- lifecycle ------------------------------------------------------------------------
    def open(self) -> None:
        """Build a twin and run one short line, so that numba compiles before the first scan."""
        try:
            self._make(seed=0, size=2.4, pixels=16, rate=150.0)
            gen = self._scanner.scan_frame(max_lines=1)
            for _ in gen:
                pass
        except Exception as exc:  # noqa: BLE001
            raise BackendError(f"digital twin failed to start: {exc}") from exc
        self._open = True

    def close(self) -> None:
        self._close_gen()
        self._open = False

    def connected(self) -> bool:
        return self._open

    # --- frames and lines -------------------------------------------------------------------
    def _make(self, seed: int, size: float, pixels: int, rate: float, mode="inv") -> None:
        from afmcore.twin.scanner import TwinScanner

        self._close_gen()
        self._scanner = TwinScanner(
            self.profile,
            mode=mode,
            scan_size_um=size,
            scan_rate_hz=rate,
            pixels=pixels,
            seed=seed,
            settle_s=self.settle_s,
        )
        self._seed = seed
        self._applied = {}

    def _close_gen(self) -> None:
        gen, self._gen = self._gen, None
        if gen is not None:
            try:
                gen.close()
            except Exception:  # noqa: BLE001
                pass

    def begin_frame(self, frame: FrameSpec) -> None:
        self._close_gen()
        self._spec = frame
        self._frame_info = {}
        if self._scanner is None or frame.seed != self._seed:
            self._make(frame.seed, frame.scan_size_um, frame.pixels, rate=30.0)
        else:
            self._scanner.update(scan_size_um=frame.scan_size_um, pixels=frame.pixels)

    def _inverse_model(self, profile):
        """The G_x the feedforward inverts: None while the active model is the twin's own."""
        nominal = self.profile.scanner
        same = (
            profile.sensor_um_per_v == nominal.sensor_um_per_v
            and profile.g_sensor.gain == nominal.g_sensor.gain
            and np.array_equal(
                np.sort_complex(profile.g_sensor.poles_hz),
                np.sort_complex(nominal.g_sensor.poles_hz),
            )
            and np.array_equal(
                np.sort_complex(profile.g_sensor.zeros_hz),
                np.sort_complex(nominal.g_sensor.zeros_hz),
            )
        )
        return None if same else profile.g_position

    def _line_changes(self, cmd: LineCommand) -> dict:
        c = cmd.controller
        key = {
            "mode": c.mode,
            "design": c.model_dump_json(include={"kc", "notch_enabled", "notch", "pid"}),
            "weights": c.inversion.model_dump_json(),
            "inverse_model": cmd.profile_version,
            "scan_rate_hz": float(cmd.scan.scan_rate_hz),
        }
        lazy = {
            "mode": lambda: c.mode,
            "design": c.design,
            "weights": c.weights,
            "inverse_model": lambda: self._inverse_model(cmd.profile),
            "scan_rate_hz": lambda: key["scan_rate_hz"],
        }
        want = {k: lazy[k]() for k in key if self._applied.get(k) != key[k]}
        self._applied.update({k: key[k] for k in want})
        return want

    def run_line(self, cmd: LineCommand) -> LineData:
        if not self._open or self._scanner is None:
            raise BackendError("digital twin is not running")
        if self._spec is None or cmd.frame.frame_id != self._spec.frame_id:
            self.begin_frame(cmd.frame)
        changes = self._line_changes(cmd)
        try:
            if changes:
                self._scanner.update(**changes)
            if self._gen is None:
                self._gen = self._scanner.scan_frame()
            lr = next(self._gen)
        except StopIteration:
            raise BackendError("twin frame ended early") from None
        except ValueError as exc:
            raise BackendError(f"twin refused the settings: {exc}") from exc
        sensor = getattr(lr, "metrics_on", "sensor") == "sensor"
        x = lr.x_sensor_um if sensor else lr.x_um
        err = lr.error_sensor_um if sensor else lr.error_um
        try:
            m = lr.metrics.to_dict()
        except ValueError:
            m = {}
        metrics = {
            "e_max_pct": lr.e_max_pct,
            "e_rms_pct": lr.e_rms_pct,
            **{k: m.get(k) for k in ("e_s_db", "e_n_db", "f_n_hz", "harmonic")},
            "frame_e_max_pct": lr.metrics_so_far.get("e_max_pct"),
            "frame_e_rms_pct": lr.metrics_so_far.get("e_rms_pct"),
            "metrics_on": "sensor" if sensor else "true",
        }
        sat = dict(lr.saturation)
        total = dict(lr.saturation_total)
        row = lr.deflection_row_v
        if row is None:
            row = np.zeros(cmd.frame.pixels)
        if lr.index == cmd.frame.pixels - 1:  # the frame is complete: collect its extras
            self._finish_frame()
        return LineData(
            x_um=x,
            x_opt_um=lr.x_opt_um,
            error_um=err,
            deflection=row,
            line_period_s=lr.n_samples / lr.sample_rate_hz,
            t0_s=lr.t0_s,
            metrics=metrics,
            saturation={"samples": int(sum(sat.values())), **sat, "total": total},
            extra={"scan_rate_hz": lr.scan_rate_hz},
        )

    def _finish_frame(self) -> None:
        self._close_gen()
        fr = getattr(self._scanner, "last_frame", None)
        info: dict = {}
        if fr is not None:
            try:
                info["distortion"] = fr.distortion
            except Exception:  # noqa: BLE001 - extras must not fail a frame
                pass
            info["saturation"] = dict(fr.saturation)
            info["modes"] = list(fr.modes)
        self._frame_info = info

    def frame_info(self) -> dict:
        return dict(self._frame_info)

    def abort(self) -> None:
        self._close_gen()
        self._spec = None

    # --- identification -------------------------------------------------------------------
    def measure(self, u_v: np.ndarray, sample_rate_hz: float, seed: int = 0) -> np.ndarray:
        """Open-loop response x̂ (V) of a fresh twin of the same profile to ``u_v`` (V)."""
        from afmcore.twin.engine import TwinEngine

        if abs(sample_rate_hz - self.sample_rate_hz) > 1e-6 * self.sample_rate_hz:
            raise BackendError(
                f"measure: the twin runs at {self.sample_rate_hz:g} Hz, not {sample_rate_hz:g}"
            )
        u = np.ascontiguousarray(u_v, dtype=float)
        eng = TwinEngine(self.profile, None, np.random.default_rng(seed))
        seg = eng.run(np.zeros_like(u), u, fb=False)
        return np.asarray(seg.sensor_v, dtype=float)
