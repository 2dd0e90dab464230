"""The hardware-bridge backend: ``--scanner bridge://HOST:PORT`` (docs/bridge-protocol.md).

The server computes every drive waveform itself — x_opt and the feedforward from the
active model (Eqs. 9–11), x̂_ref = 0.053·x_opt, the y raster — and the bridge plays them on
the DAQ and returns the sampled sensor x̂ and deflection V_z. Errors, metrics and the
image row are formed here exactly as for the twin, so the UI, API and runs do not change.

Link loss: a line in flight fails with :class:`BackendError` (the service stops the scan,
reports the fault to every client; completed runs are already committed). A background
connector reconnects; after a reconnect nothing is replayed — the next line configures the
bridge afresh from the *current* settings and starts a new frame.

Authentication: the shared token comes from ``AFM_BRIDGE_TOKEN`` (or ``token=``); the
client answers the bridge's challenge with HMAC-SHA256(token, nonce). A refused token is
logged once per distinct reason and retried only every ``AUTH_RETRY_S``.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable

import numpy as np

from afmcore.inversion import mode_feedforward, optimal_inverse
from afmcore.metrics import tracking_metrics
from afmcore.trajectory import RasterScan, triangle_wave
from bridge.client import BridgeClient, BridgeError, BridgeUnavailable
from server.scanner.base import BackendError, FrameSpec, LineCommand, LineData

__all__ = ["BridgeBackend"]

log = logging.getLogger("afmtune.scanner.bridge")

TOKEN_ENV = "AFM_BRIDGE_TOKEN"
AUTH_RETRY_S = 5.0  # back off after the bridge refused our token (it logs every attempt)
CALIBRATION_RATE_HZ = 5.0  # slow triangle for the DC-gain calibration (§4.2)
SETTLE_LINES = 2


class BridgeBackend:
    def __init__(
        self,
        host: str,
        port: int,
        sample_rate_hz: float = 100_000.0,
        reconnect_period_s: float = 0.25,
        heartbeat_period_s: float = 0.1,
        link_timeout_s: float = 2.0,
        token: str | None = None,
    ) -> None:
        self.name = f"bridge://{host}:{port}"
        self._token = token if token is not None else (os.environ.get(TOKEN_ENV) or None)
        self._last_refusal: str | None = None
        self._auth_refused = False
        if self._token is None and host not in ("127.0.0.1", "::1", "localhost"):
            log.warning(
                "%s: %s is not set; a bridge on another host refuses unauthenticated links",
                self.name,
                TOKEN_ENV,
            )
        self.host, self.port = host, int(port)
        self.sample_rate_hz = float(sample_rate_hz)
        self.reconnect_period_s = reconnect_period_s
        self.heartbeat_period_s = heartbeat_period_s
        self.link_timeout_s = link_timeout_s
        self.notify: Callable[[bool, str], None] | None = None  # set by the service
        self._client: BridgeClient | None = None
        self._closing = threading.Event()
        self._connector: threading.Thread | None = None
        self._lock = threading.RLock()
        self._device: dict = {}
        self._configured_key: str | None = None
        self._last_config: tuple | None = None
        self._spec: FrameSpec | None = None
        self._positioned = False
        self._k_dc: dict = {}
        self._cache: dict = {}
        self._resonance: dict = {}
        self._link_epoch = 0
        self._frame_epoch = -1
        self.reconnects = 0

    # --- link -------------------------------------------------------------------------------
    def _on_link(self, up: bool, reason: str) -> None:
        log.warning("bridge link %s: %s", "up" if up else "down", reason)
        if self.notify is not None:
            try:
                self.notify(up, reason)
            except Exception:  # noqa: BLE001
                log.exception("link notification failed")

    def _try_connect(self) -> bool:
        client = BridgeClient(
            self.host,
            self.port,
            heartbeat_period_s=self.heartbeat_period_s,
            link_timeout_s=self.link_timeout_s,
            # "up" is announced below, once this client is the live one
            on_link_change=lambda up, why: None if up else self._on_link(False, why),
            token=self._token,
        )
        try:
            info = client.connect(timeout_s=2.0)
        except BridgeError as exc:
            self._auth_refused = exc.code == "auth"
            if str(exc) != self._last_refusal:  # log each distinct refusal once
                log.warning("bridge %s refused the connection: %s", self.name, exc)
                self._last_refusal = str(exc)
            return False
        except (OSError, BridgeUnavailable) as exc:
            log.debug("bridge connect failed: %s", exc)
            return False
        self._last_refusal = None
        self._auth_refused = False
        with self._lock:
            self._client = client
            self._device = info.get("device", {})
            self._configured_key = None  # configure afresh: never replay old settings
            self._positioned = False
            self._link_epoch += 1
            self._k_dc.clear()
        self.reconnects += 1
        self._on_link(True, "connected")
        return True

    def _connect_loop(self) -> None:
        # open() made the first attempt; wait, then retry (slowly after an auth refusal)
        while not self._closing.wait(
            AUTH_RETRY_S if self._auth_refused else self.reconnect_period_s
        ):
            c = self._client
            if c is None or not c.connected:
                self._try_connect()

    def open(self) -> None:
        """Start the background connector (the API runs whether or not the bridge is up)."""
        self._closing.clear()
        self._try_connect()
        self._connector = threading.Thread(
            target=self._connect_loop, daemon=True, name="bridge-connect"
        )
        self._connector.start()

    def close(self) -> None:
        self._closing.set()
        c = self._client
        if c is not None and c.connected:
            try:
                c.make_safe()
            except (BridgeError, BridgeUnavailable):
                pass
        if c is not None:
            c.close()
        if self._connector is not None:
            self._connector.join(timeout=2)

    def connected(self) -> bool:
        c = self._client
        return bool(c is not None and c.connected)

    def _live_client(self) -> BridgeClient:
        c = self._client
        if c is None or not c.connected:
            raise BackendError(f"bridge link lost: scanner disconnected ({self.name})")
        return c

    def _request(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except BridgeUnavailable as exc:
            raise BackendError(str(exc)) from exc
        except BridgeError as exc:
            raise BackendError(f"bridge refused: {exc}") from exc

    # --- configuration ------------------------------------------------------------------------
    def _configure(self, client: BridgeClient, controller: dict, scan: dict | None) -> None:
        key = json.dumps([self.sample_rate_hz, controller, scan], sort_keys=True)
        if key == self._configured_key:
            return
        self._request(client.configure, self.sample_rate_hz, {**controller, "scan": scan})
        self._configured_key = key
        self._last_config = (controller, scan)

    def _block(self, client, x_ref, u_ff, y):
        try:
            return client.run_block(x_ref, u_ff, y)
        except BridgeUnavailable as exc:
            raise BackendError(str(exc)) from exc
        except BridgeError as exc:
            if exc.code != "order" or self._last_config is None:
                raise BackendError(f"bridge refused: {exc}") from exc
        # the bridge failed safe since our last configure (e.g. a heartbeat gap): it has
        # dropped its configuration, so send the *current* one again — nothing older
        self._configured_key = None
        self._configure(client, *self._last_config)
        return self._request(client.run_block, x_ref, u_ff, y)

    def _dc_gain(self, client, profile, size_um: float, scan: dict) -> float:
        """k of Eq. 11, calibrated on a slow open-loop triangle of the scan size (§4.2)."""
        key = (size_um, json.dumps(profile.to_dict(), sort_keys=True))
        if key in self._k_dc:
            return self._k_dc[key]
        k0 = profile.g_position.dc_gain()
        n = int(round(self.sample_rate_hz / CALIBRATION_RATE_HZ))
        x_d = np.roll(triangle_wave(n, size_um), -(n // 4))
        u = x_d / k0
        self._configure(client, {"mode": "dc", "kc": 0.0}, scan)
        zeros = np.zeros(n)
        self._block(client, zeros, u, zeros)
        _, arrs = self._block(client, zeros, u, zeros)
        x = arrs["x_hat_v"] * profile.sensor_um_per_v
        k = float(np.ptp(x) / np.ptp(u)) if np.ptp(x) > 0 else k0
        self._k_dc[key] = k
        return k

    def _line_drive(self, cmd: LineCommand, k_dc: float):
        c, s = cmd.controller, cmd.scan
        raster = RasterScan(s.scan_size_um, s.scan_rate_hz, cmd.frame.pixels, self.sample_rate_hz)
        key = (
            c.mode,
            c.inversion.model_dump_json(),
            s.scan_size_um,
            raster.samples_per_line,
            cmd.profile_version,
            k_dc,
        )
        hit = self._cache.get(key)
        if hit is None:
            g = cmd.profile.g_position
            g_cal = g.scaled(k_dc / g.dc_gain())
            inv = optimal_inverse(
                raster.x_line_um(),
                self.sample_rate_hz,
                g_cal,
                c.weights(),
                reference_scale=cmd.profile.reference_scale,
            )
            u_ff = mode_feedforward(c.mode, inv, k_dc)
            hit = (inv.x_opt_um, inv.x_ref_v, u_ff)
            if len(self._cache) > 32:
                self._cache.clear()
            self._cache[key] = hit
        return raster, hit

    # --- ScannerBackend -------------------------------------------------------------------------
    def begin_frame(self, frame: FrameSpec) -> None:
        self._spec = frame
        self._positioned = False

    def run_line(self, cmd: LineCommand) -> LineData:
        with self._lock:
            client = self._live_client()
            if self._spec is None or cmd.frame.frame_id != self._spec.frame_id:
                self.begin_frame(cmd.frame)
            if self._frame_epoch != self._link_epoch:
                self._positioned = False
            scan = {"scan_size_um": cmd.frame.scan_size_um, "seed": cmd.frame.seed}
            k_dc = self._dc_gain(client, cmd.profile, cmd.frame.scan_size_um, scan)
            ctrl = cmd.controller.model_dump(
                include={"kc", "mode", "notch_enabled", "notch", "pid"}
            )
            self._configure(client, ctrl, scan)
            raster, (x_opt, x_ref, u_ff) = self._line_drive(cmd, k_dc)
            y_um_per_v = float(self._device.get("y_um_per_v", 1.0))
            y = raster.y_line_um(cmd.line) / y_um_per_v
            if not self._positioned:
                # settle on the raster start before imaging (nothing is recorded)
                for _ in range(SETTLE_LINES):
                    self._block(client, x_ref, u_ff, y)
                self._positioned = True
                self._frame_epoch = self._link_epoch
            t_start = time.perf_counter()
            reply, arrs = self._block(client, x_ref, u_ff, y)
            elapsed = time.perf_counter() - t_start
        x = arrs["x_hat_v"] * cmd.profile.sensor_um_per_v
        err = x_opt - x
        n = raster.samples_per_line
        n_img = raster.forward_slice.stop
        vz = arrs["v_z_v"][:n_img]
        bins = (np.arange(n_img) * cmd.frame.pixels) // n_img
        row = np.bincount(bins, weights=vz, minlength=cmd.frame.pixels) / np.maximum(
            np.bincount(bins, minlength=cmd.frame.pixels), 1
        )
        pv = cmd.profile_version
        if pv not in self._resonance:
            self._resonance = {pv: cmd.profile.g_sensor.resonance_hz()}
        try:
            m = tracking_metrics(
                err, x_opt, raster.line_rate_hz, self.sample_rate_hz, self._resonance[pv]
            ).to_dict()
        except ValueError:
            m = {}
        sat = int(reply.get("saturated_samples", 0))
        return LineData(
            x_um=x,
            x_opt_um=x_opt,
            error_um=err,
            deflection=row,
            line_period_s=n / self.sample_rate_hz,
            metrics={
                k: m.get(k)
                for k in ("e_max_pct", "e_rms_pct", "e_s_db", "e_n_db", "f_n_hz", "harmonic")
            },
            saturation={"samples": sat, **(reply.get("info", {}).get("saturation") or {})},
            extra={"scan_rate_hz": raster.line_rate_hz, "bridge_block_s": elapsed},
        )

    def abort(self) -> None:
        self._spec = None
        self._positioned = False
        c = self._client
        if c is not None and c.connected:
            try:
                c.make_safe()
            except (BridgeError, BridgeUnavailable):
                pass
            self._configured_key = None  # the bridge needs configure again after a safe

    def measure(self, u_v: np.ndarray, sample_rate_hz: float, seed: int = 0) -> np.ndarray:
        """Open-loop response x̂ (V) of the real (or sim) scanner to ``u_v``."""
        if abs(sample_rate_hz - self.sample_rate_hz) > 1e-6 * self.sample_rate_hz:
            raise BackendError(
                f"measure: the bridge runs at {self.sample_rate_hz:g} Hz, not {sample_rate_hz:g}"
            )
        with self._lock:
            client = self._live_client()
            self._configure(client, {"mode": "dc", "kc": 0.0}, None)
            u = np.asarray(u_v, dtype=float)
            z = np.zeros_like(u)
            _, arrs = self._block(client, z, u, z)
            self.abort()
            return np.asarray(arrs["x_hat_v"], dtype=float)
