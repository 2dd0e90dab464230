"""A light backend on the linear model alone: the periodic steady state of Fig. 3
(:func:`afmcore.tracking.predict_tracking`) for every line, a synthetic sample, no
hysteresis, creep or noise (unless ``noise_v`` > 0).

It needs no compiled code, so tests, demos and benchmarks can run the whole server
quickly and deterministically; the digital twin (:mod:`server.scanner.sim`) is the real
simulation. ``fail_after_lines`` injects a :class:`BackendError` (fault tests).
"""

from __future__ import annotations

import threading

import numpy as np

from afmcore.models import ScannerProfile, paper_scanner_profile
from afmcore.tracking import predict_tracking
from server.scanner.base import BackendError, FrameSpec, LineCommand, LineData

__all__ = ["LinearBackend"]


def _sample(x_um: np.ndarray, y_um: float, seed: int) -> np.ndarray:
    """A smooth fibril-like height pattern (V) at positions (x, y) µm."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(2.0, 6.0, size=3)
    ph = rng.uniform(0, 2 * np.pi, size=3)
    ang = rng.uniform(0, np.pi, size=3)
    z = np.zeros_like(x_um, dtype=float)
    for ki, pi, ai in zip(k, ph, ang, strict=True):
        u = x_um * np.cos(ai) + y_um * np.sin(ai)
        z += np.maximum(0.0, np.sin(ki * u + pi)) ** 3
    return 0.05 * z / 3.0


class LinearBackend:
    name = "linear"

    def __init__(
        self,
        plant: ScannerProfile | None = None,
        sample_rate_hz: float = 100_000.0,
        noise_v: float = 0.0,
        fail_after_lines: int | None = None,
        compute_delay_s: float = 0.0,
    ):
        self.plant = plant or paper_scanner_profile()
        self.sample_rate_hz = float(sample_rate_hz)
        self.noise_v = float(noise_v)
        self.fail_after_lines = fail_after_lines
        self.compute_delay_s = float(compute_delay_s)
        self._cache: dict = {}
        self._t = 0.0
        self._lines = 0
        self._open = False
        self._lock = threading.Lock()
        self.frames_begun = 0
        self.aborts = 0
        self.seen_commands: list[LineCommand] = []

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def connected(self) -> bool:
        return self._open

    def begin_frame(self, frame: FrameSpec) -> None:
        self.frames_begun += 1

    def abort(self) -> None:
        self.aborts += 1

    def frame_info(self) -> dict:
        return {"backend": "linear"}

    def _steady(self, cmd: LineCommand):
        n = max(16, round(self.sample_rate_hz / cmd.scan.scan_rate_hz))
        key = (
            cmd.controller.model_dump_json(),
            cmd.scan.scan_rate_hz,
            cmd.frame.scan_size_um,
            cmd.profile_version,
            n,
        )
        hit = self._cache.get(key)
        if hit is None:
            c = cmd.controller
            pt = predict_tracking(
                cmd.profile,
                c.design(),
                c.mode,
                cmd.frame.scan_size_um,
                self.sample_rate_hz / n,
                c.weights(),
                samples_per_period=n,
            )
            hit = (pt, n)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def run_line(self, cmd: LineCommand) -> LineData:
        if not self._open:
            raise BackendError("linear backend is not open")
        with self._lock:
            self._lines += 1
            if self.fail_after_lines is not None and self._lines > self.fail_after_lines:
                raise BackendError(f"injected failure after {self.fail_after_lines} lines")
        if self.compute_delay_s:
            import time

            time.sleep(self.compute_delay_s)
        self.seen_commands.append(cmd)
        if len(self.seen_commands) > 1000:
            del self.seen_commands[:500]
        pt, n = self._steady(cmd)
        p = cmd.frame.pixels
        half = n // 2
        a = cmd.frame.scan_size_um
        y = -a / 2 + a * (cmd.line + 0.5) / p
        # image against the desired x: sample the topography at the actual x on the forward half
        x_fwd = pt.x_um[:half]
        idx = np.linspace(0, half - 1, p).round().astype(int)
        row = _sample(x_fwd[idx], y, cmd.frame.seed)
        if self.noise_v > 0:
            rng = np.random.default_rng(cmd.frame.seed * 100_003 + cmd.line)
            row = row + rng.normal(0, self.noise_v, size=row.shape)
        t0 = self._t
        period = n / self.sample_rate_hz
        self._t += period
        m = pt.metrics.to_dict()
        return LineData(
            x_um=pt.x_um,
            x_opt_um=pt.inverse.x_opt_um,
            error_um=pt.error_um,
            deflection=row,
            line_period_s=period,
            t0_s=t0,
            metrics={k: m[k] for k in ("e_max_pct", "e_rms_pct", "e_s_db", "e_n_db", "f_n_hz")},
            saturation={"samples": 0, "total": 0},
        )

    def measure(self, u_v: np.ndarray, sample_rate_hz: float, seed: int = 0) -> np.ndarray:
        """Periodic response of the plant's G_x̂ to ``u_v`` (FFT, as if repeated)."""
        u = np.asarray(u_v, dtype=float)
        f = np.fft.rfftfreq(u.size, 1.0 / sample_rate_hz)
        y = np.fft.irfft(self.plant.g_sensor.freqresp(f) * np.fft.rfft(u), n=u.size)
        if self.noise_v > 0:
            y = y + np.random.default_rng(seed).normal(0, self.noise_v, size=y.shape)
        return y
