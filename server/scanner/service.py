"""The live scanner: one worker thread that runs raster lines at real-time pace.

State machine::

    idle ──start──▶ running ──stop──▶ idle
                       │  backend error
                       ▼
                     fault ──start──▶ running      fault ──stop──▶ idle (acknowledge)

Each line the worker takes a consistent snapshot of the live configuration (so a REST
change applies from the next line), asks the backend for the line, paces it to
``line_period / speed_factor`` of wall time, appends the row to the frame and broadcasts
the line (traces decimated for display). A scan session (start → stop, or a fault) is one
run of the store: each completed frame is committed to the session's run before the next
line starts; then the next frame begins (continuous scanning) unless a frame count was
given. A change of scan size, pixels or seed starts a new frame (the partial one is
discarded). When the store cannot keep a frame (:class:`~server.store.StorageFull`: the
retention budget is full of kept runs, or the disk is full) the scan goes on without
storing, and the status says ``storage: "full"`` with the reason until a frame is stored
again.

A link drop (the bridge) logs one line (the bridge backend's); the worker logs no
traceback for it, and the status carries the link (``up``, ``since``, ``reason``,
``attempts``) while the backend reconnects.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from afmcore.scan_rules import line_rate_hz
from server.errors import Refused
from server.safety import clean_json
from server.scanner.base import (
    BackendError,
    FrameSpec,
    LineCommand,
    LineData,
    LinkLost,
    ScannerBackend,
)
from server.schemas.stream import (
    FrameMessage,
    IlcLineStatus,
    LinkMessage,
    ScanMessage,
    ZLineTraces,
)
from server.store import StorageFull

__all__ = ["ScannerService", "FrameBuffer", "check_imaging"]

log = logging.getLogger("afmtune.scanner")

MAX_LAG_S = 0.5  # if the worker falls this far behind real time, resynchronize the clock


def check_imaging(backend, scan) -> None:
    """409 naming ``imaging`` when ``scan`` asks for constant force and ``backend`` has no
    z axis (:func:`server.capabilities.z_axis_device`: the in-process twin has one)."""
    from server.capabilities import z_axis_device

    if scan.imaging != "constant_force" or z_axis_device(backend) is not None:
        return
    message = (
        f"imaging: constant_force needs a z axis, and the scanner ({backend.name}) has "
        "none (only the in-process twin has one until a bridge z channel exists); use "
        "constant_height"
    )
    raise Refused(
        message,
        reasons=[
            {
                "code": "imaging",
                "field": "imaging",
                "message": message,
                "hint": 'set imaging to "constant_height"',
            }
        ],
    )


@functools.lru_cache(maxsize=32)
def _decimation_index(size: int, n: int) -> np.ndarray:
    """The ``n`` sample indices a trace of ``size`` samples is shown at (evenly spaced,
    first and last included; read-only, kept per (size, n))."""
    idx = np.linspace(0, size - 1, n).round().astype(int)
    idx.setflags(write=False)
    return idx


def _decimate(a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.size <= n:
        return a
    return a[_decimation_index(a.size, n)]


def _rounded_array(a: np.ndarray, decimals: int = 6) -> np.ndarray:
    """``a`` rounded to ``decimals`` with non-finite values as 0, as a float array: the
    hub's encoder writes it as the same JSON list as ``.tolist()`` would give."""
    a = np.asarray(a, dtype=float)
    if not np.isfinite(a).all():
        a = np.where(np.isfinite(a), a, 0.0)
    return np.round(a, decimals)


#: the traces a constant-force line must carry (ZLineTraces' required fields)
_Z_TRACES = frozenset(k for k, f in ZLineTraces.model_fields.items() if f.is_required())


def line_payload(
    *,
    line_seq: int,
    frame_id: int,
    line: int,
    lines_total: int,
    mode: str,
    scan_rate_hz: float,
    scan_size_um: float,
    d: LineData,
    points: int,
) -> dict:
    """The :class:`~server.schemas.stream.LineMessage` of line ``d`` as the dict the hub
    encodes: the traces decimated to ``points`` and rounded (non-finite → 0) as NumPy
    arrays, which the hub's encoder writes as JSON lists without a Python float per
    sample; the learner's status through :class:`IlcLineStatus` (its defaults filled in).
    ``LineMessage.model_validate`` of it gives the message field for field
    (``tests/test_line_payload.py``)."""
    metrics = d.metrics
    ilc = (metrics or {}).get("ilc")
    if ilc is not None:
        ilc = IlcLineStatus.model_validate(ilc).model_dump()
    z = None
    if d.z is not None:
        z = {k: _rounded_array(_decimate(v, points), 4) for k, v in d.z.items()}
        missing = _Z_TRACES.difference(z)
        if missing:
            raise BackendError(f"the backend's z line lacks the traces {sorted(missing)}")
    return {
        "seq": None,
        "type": "line",
        "line_seq": int(line_seq),
        "frame_id": int(frame_id),
        "line": int(line),
        "lines_total": int(lines_total),
        "t0_s": float(d.t0_s),
        "line_period_s": float(d.line_period_s),
        "mode": str(mode),
        "scan_rate_hz": float(scan_rate_hz),
        "scan_size_um": float(scan_size_um),
        "x_um": _rounded_array(_decimate(d.x_um, points)),
        "x_opt_um": _rounded_array(_decimate(d.x_opt_um, points)),
        "error_um": _rounded_array(_decimate(d.error_um, points)),
        "deflection": _rounded_array(np.asarray(d.deflection, dtype=np.float32), 7),
        "metrics": metrics,
        "saturation": d.saturation,
        "ilc": ilc,
        "z": z,
    }


def frame_e_max(per_line: list) -> dict:
    """The frame's e_max (Eq. 14) over its lines that had a finite value: the worst line
    (``frame_e_max_pct``; the backend's own frame figure takes precedence where it gives
    one) and the median line (``frame_e_max_median_pct``)."""
    e = np.asarray(
        [v for v in per_line if isinstance(v, int | float | np.number) and not isinstance(v, bool)],
        dtype=float,
    )
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {}
    return {
        "frame_e_max_median_pct": float(np.median(e)),
        "frame_e_max_lines": int(e.size),
        "frame_e_max_pct": float(e.max()),
    }


@dataclass
class FrameBuffer:
    spec: FrameSpec
    image: np.ndarray
    lines_done: int = 0
    started_at: float = 0.0
    mixed: bool = False  # controller or rate changed during the frame
    first_key: tuple = ()
    last_metrics: dict | None = None
    metrics_sum: dict | None = None
    saturated_samples: int = 0
    line_e_max: dict = field(default_factory=dict)  # line index → its e_max_pct (Eq. 14)
    imaging: str = "constant_height"
    #: the other image channels (constant force: topography, error, force), name → image
    channels: dict = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return self.lines_done >= self.spec.pixels


class ScannerService:
    def __init__(
        self,
        backend: ScannerBackend,
        live,
        store,
        hub,
        *,
        speed_factor: float = 1.0,
        stream_points: int = 256,
        resume_after_reconnect: bool = True,
    ):
        self.backend = backend
        self.live = live
        self.store = store
        self.hub = hub
        self.speed_factor = float(speed_factor)
        self.stream_points = int(stream_points)
        self.resume_after_reconnect = bool(resume_after_reconnect)
        self._lost_link = False  # the current fault is a lost link (resumable)
        self.resumes = 0
        self._lock = threading.RLock()
        self._state = "idle"
        self._fault: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._busy: str | None = None  # e.g. "identify"
        self._frame: FrameBuffer | None = None
        self._frame_counter = 0
        self._frames_target: int | None = None
        self._frames_done = 0
        self._last_line: dict | None = None
        self.latest_frame: dict | None = None  # {"image", "spec", "scan", "run_id", ...}
        self.lines_total = 0
        self.late_lines = 0
        self.max_lag_s = 0.0
        self.lost_s = 0.0
        self._opened = False
        self._run_id: int | None = None  # the session's run (created with its first frame)
        self._session_t0 = 0.0
        self._storage: dict = {"storage": "ok", "storage_reason": None}
        self._link: dict | None = None  # {"up", "since", "reason", "attempts"} once reported
        backend.notify = self._on_link  # link-aware backends (the bridge) report up/down

    def _on_link(self, up: bool, reason: str, attempts: int = 0, attempt: bool = False) -> None:
        """The backend's link went up or down, or (``attempt``) another reconnect failed
        while it is down (any thread): tell every client at once."""
        with self._lock:
            prev = self._link
            since = prev["since"] if prev and prev["up"] == bool(up) else time.time()
            self._link = {
                "up": bool(up),
                "since": since,
                "reason": str(reason),
                "attempts": int(attempts),
            }
        self.hub.publish(LinkMessage(up=bool(up), reason=str(reason)))
        self._publish_state()
        if attempt:
            return
        if up and self.resume_after_reconnect:
            threading.Thread(target=self._resume, daemon=True, name="afmtune-resume").start()

    def _resume(self) -> None:
        """The link is back after it was lost mid-scan: start a fresh scan from the
        *current* settings (a new frame; the partial one was discarded), never a replay."""
        with self._lock:
            if not (self._state == "fault" and self._lost_link):
                return
            self._state, self._fault, self._lost_link = "idle", None, False
        try:
            self.start()
            self.resumes += 1
            log.info("scan resumed after the scanner link returned")
        except Refused as exc:
            with self._lock:
                self._state, self._fault = "fault", f"could not resume after reconnect: {exc}"
            self._publish_state()

    # --- lifecycle --------------------------------------------------------------------------
    def open(self) -> None:
        if not self._opened:
            self.backend.open()
            self._opened = True

    def close(self) -> None:
        try:
            if self.state == "running":
                self.stop(wait=True)
        except Refused:
            pass
        if self._opened:
            try:
                self.backend.close()
            finally:
                self._opened = False

    # --- status -----------------------------------------------------------------------------
    @property
    def state(self) -> str:
        return self._state

    @property
    def fault(self) -> str | None:
        return self._fault

    def status(self) -> dict:
        with self._lock:
            snap = self.live.snapshot()
            s = snap.scan
            fr = self._frame
            line_rate = line_rate_hz(self.live.sample_rate_hz, s.scan_rate_hz)
            last = self._last_line or {}
            return clean_json(
                {
                    **s.model_dump(),
                    "state": self._state,
                    "fault": self._fault,
                    "frame_id": fr.spec.frame_id if fr else self._frame_counter or None,
                    "line": fr.lines_done if fr else 0,
                    "lines_total": fr.spec.pixels if fr else s.pixels,
                    "line_rate_hz": line_rate,
                    "sample_rate_hz": self.live.sample_rate_hz,
                    "speed_factor": self.speed_factor,
                    "metrics": last.get("metrics"),
                    "saturation": last.get("saturation"),
                    "backend": self.backend.name,
                    "connected": self.connected(),
                    "busy": self._busy,
                    "frames_done": self._frames_done,
                    "lines_run": self.lines_total,
                    "late_lines": self.late_lines,
                    "max_lag_s": self.max_lag_s,
                    "lost_s": self.lost_s,
                    "frames_target": self._frames_target,
                    "run_id": self._run_id,
                    **self._storage,
                    "link": dict(self._link) if self._link else None,
                }
            )

    def mark_fault(self, reason: str) -> None:
        """Enter the fault state with ``reason`` (e.g. the backend failed to open at start);
        clients are told, and ``POST /scan/stop`` acknowledges it."""
        with self._lock:
            self._state, self._fault = "fault", str(reason)
        self._publish_state()

    def connected(self) -> bool:
        """Whether the backend reports its device connected (False if it cannot say)."""
        try:
            return bool(self.backend.connected())
        except Exception:  # noqa: BLE001
            return False

    def _publish_state(self) -> None:
        self.hub.publish(ScanMessage(scan=self.status()))

    # --- transitions ------------------------------------------------------------------------
    def start(self, frames: int | None = None) -> dict:
        with self._lock:
            if self._state == "running":
                raise Refused("scan is already running", state=self._state)
            if self._busy:
                raise Refused(f"scanner is busy ({self._busy})", state=self._state)
            check_imaging(self.backend, self.live.scan)
            verdict = self.live.verdict()
            if not verdict.ok:
                raise Refused(
                    f"refused: the active configuration is unsafe: {verdict.message()}",
                    reasons=verdict.reasons,
                )
            if not self.connected():
                raise Refused("scanner is not connected", state=self._state)
            self._stop.clear()
            self._fault = None
            self._lost_link = False
            self._frame = None
            self._frames_target = frames
            self._frames_done = 0
            self._run_id = None  # a new session: its run is created with its first frame
            self._session_t0 = time.time()
            self._state = "running"
            self._thread = threading.Thread(target=self._run, name="afmtune-scanner", daemon=True)
            self._thread.start()
        self._publish_state()
        return self.status()

    def stop(self, wait: bool = True) -> dict:
        with self._lock:
            if self._state == "idle":
                raise Refused("scan is not running", state=self._state)
            if self._state == "fault":  # acknowledge the fault
                self._state = "idle"
                self._fault = None
                self._lost_link = False
                thread = None
            else:
                self._stop.set()
                thread = self._thread
        if thread is not None and wait and thread is not threading.current_thread():
            thread.join(timeout=10.0)
        with self._lock:
            if self._state == "running":
                self._state = "idle"
        self._publish_state()
        return self.status()

    def wait_idle(self, timeout: float = 30.0) -> bool:
        t = self._thread
        if t is not None:
            t.join(timeout)
        return self._state != "running"

    # --- identification (no scan may run) -------------------------------------------------------
    def measure(self, u_v: np.ndarray, sample_rate_hz: float, seed: int = 0) -> np.ndarray:
        with self._lock:
            if self._state == "running":
                raise Refused("stop the scan before identifying the scanner", state=self._state)
            if self._busy:
                raise Refused(f"scanner is busy ({self._busy})", state=self._state)
            self._busy = "identify"
        try:
            return self.backend.measure(u_v, sample_rate_hz, seed)
        finally:
            with self._lock:
                self._busy = None

    # --- changes of the scanner itself (no scan may run) ----------------------------------------
    @contextlib.contextmanager
    def idle_change(self, what: str, refusal: str) -> Iterator[None]:
        """Hold the scanner idle while the body changes it (e.g. the twin's true plant):
        409 ``refusal`` while a scan runs, 409 while it is busy (an identification); while
        the body runs the scanner is busy with ``what`` (a start is refused, GET /scan
        says so)."""
        with self._lock:
            if self._state == "running":
                raise Refused(refusal, state=self._state)
            if self._busy:
                raise Refused(f"scanner is busy ({self._busy})", state=self._state)
            self._busy = what
        try:
            yield
        finally:
            with self._lock:
                self._busy = None

    # --- the worker ---------------------------------------------------------------------------
    def _new_frame(self, snap) -> FrameBuffer:
        self._frame_counter += 1
        s = snap.scan
        spec = FrameSpec(
            frame_id=self._frame_counter,
            scan_size_um=s.scan_size_um,
            pixels=s.pixels,
            seed=s.seed,
            sample_rate_hz=self.live.sample_rate_hz,
        )
        self.backend.begin_frame(spec)
        img = np.full((s.pixels, s.pixels), np.nan, dtype=np.float32)
        return FrameBuffer(spec=spec, image=img, started_at=time.time(), imaging=s.imaging)

    def _run(self) -> None:
        clock0 = time.perf_counter()
        scanner_t = 0.0
        try:
            while not self._stop.is_set():
                t_call = time.perf_counter()
                snap = self.live.snapshot()
                s = snap.scan
                fr = self._frame
                if (
                    fr is None
                    or fr.complete
                    or (fr.spec.scan_size_um, fr.spec.pixels, fr.spec.seed, fr.imaging)
                    != (s.scan_size_um, s.pixels, s.seed, s.imaging)
                ):
                    fr = self._frame = self._new_frame(snap)
                key = snap.key  # size, pixels and seed are the frame's own (a new frame)
                if fr.lines_done == 0:
                    fr.first_key = key
                elif key != fr.first_key:
                    fr.mixed = True
                cmd = LineCommand(
                    frame=fr.spec,
                    line=fr.lines_done,
                    controller=snap.controller,
                    scan=s,
                    profile=snap.profile,
                    profile_version=snap.profile_version,
                )
                data = self.backend.run_line(cmd)
                t_call = time.perf_counter() - t_call
                self._check_line(data, fr.spec)
                # pace to real time / speed factor
                scanner_t += float(data.line_period_s)
                due = clock0 + scanner_t / self.speed_factor
                lag = time.perf_counter() - due
                if cmd.line == 0 and lag > 0:
                    # a frame's first line may include positioning, DC-gain calibration and
                    # sample generation (twin): that compute time is set-up, not lateness
                    setup = min(lag, t_call)
                    clock0 += setup
                    lag -= setup
                if lag > MAX_LAG_S:  # fell behind (CPU starved): count it, do not catch up
                    self.late_lines += 1
                    self.lost_s += lag
                    clock0 += lag
                elif lag < 0:
                    if self._stop.wait(-lag):
                        break
                if cmd.line:
                    self.max_lag_s = max(self.max_lag_s, lag)
                self._commit_line(fr, cmd, data)
                if data.fault:  # the line is recorded (its metrics count the trip); no frame
                    raise BackendError(data.fault)
                if fr.complete:
                    self._finish_frame(fr, snap)
                    self._frames_done += 1
                    if self._frames_target and self._frames_done >= self._frames_target:
                        break
        except Exception as exc:  # noqa: BLE001 - any failure becomes a reported fault
            msg = str(exc) if isinstance(exc, BackendError) else f"{type(exc).__name__}: {exc}"
            if isinstance(exc, LinkLost):
                # the link's own "bridge link down: …" line already said it
                log.debug("scan stopped: %s", msg)
            elif isinstance(exc, BackendError):
                log.warning("scan stopped by a scanner fault: %s", msg)
            else:
                log.exception("scanner worker failed")
            self._end_session()
            try:
                self.backend.abort()
            except Exception:  # noqa: BLE001
                pass
            with self._lock:
                self._state = "fault"
                self._fault = msg or type(exc).__name__
                self._lost_link = isinstance(exc, LinkLost) or not self.connected()
                self._frame = None
            self._publish_state()
            if self._lost_link and self.resume_after_reconnect and self.connected():
                # the link came back before the fault was recorded
                threading.Thread(target=self._resume, daemon=True, name="afmtune-resume").start()
            return
        try:
            if self._frame is not None and not self._frame.complete:
                self.backend.abort()
        except Exception:  # noqa: BLE001
            pass
        self._end_session()
        with self._lock:
            self._frame = None
            self._state = "idle"
        self._publish_state()

    def _end_session(self) -> None:
        """The session's run (if a frame was stored) is stopped now."""
        run_id = self._run_id
        if run_id is None:
            return
        try:
            self.store.end_run(run_id)
        except Exception as exc:  # noqa: BLE001 - the frames are stored; only the stop time is not
            log.warning("run %s: could not record its stop time: %s", run_id, exc)

    @staticmethod
    def _check_line(d: LineData, spec: FrameSpec) -> None:
        if np.asarray(d.deflection).shape != (spec.pixels,):
            raise BackendError(
                f"backend returned a row of shape {np.shape(d.deflection)}, expected "
                f"({spec.pixels},)"
            )
        if not (np.isfinite(d.line_period_s) and d.line_period_s > 0):
            raise BackendError(f"backend returned line_period_s = {d.line_period_s}")
        for name, row in (d.channels or {}).items():
            if np.shape(row) != (spec.pixels,):
                raise BackendError(
                    f"backend returned a {name} row of shape {np.shape(row)}, expected "
                    f"({spec.pixels},)"
                )

    def _commit_line(self, fr: FrameBuffer, cmd: LineCommand, d: LineData) -> None:
        """Put the row in the frame and broadcast the line as a
        :class:`~server.schemas.stream.LineMessage` (the metrics and saturation as the
        backend gave them: the hub's encoder writes NumPy values and NaN → null)."""
        i = cmd.line
        row = np.asarray(d.deflection, dtype=np.float32)
        fr.image[i] = row
        for name, values in (d.channels or {}).items():
            img = fr.channels.get(name)
            if img is None:
                img = fr.channels[name] = np.full(fr.image.shape, np.nan, dtype=np.float32)
            img[i] = np.asarray(values, dtype=np.float32)
        fr.lines_done = i + 1
        metrics, sat = d.metrics, d.saturation
        fr.last_metrics = metrics
        fr.line_e_max[i] = (metrics or {}).get("e_max_pct")
        fr.saturated_samples += int((sat or {}).get("samples", 0) or 0)
        self.lines_total += 1
        msg = line_payload(
            line_seq=self.hub.next_line_seq(),
            frame_id=fr.spec.frame_id,
            line=i,
            lines_total=fr.spec.pixels,
            mode=cmd.controller.mode,
            scan_rate_hz=cmd.scan.scan_rate_hz,
            scan_size_um=fr.spec.scan_size_um,
            d=d,
            points=self.stream_points,
        )
        with self._lock:
            self._last_line = {"metrics": metrics, "saturation": sat}
        self.hub.publish(msg)

    def _finish_frame(self, fr: FrameBuffer, snap) -> None:
        try:
            extra = clean_json(self.backend.frame_info() or {})
        except Exception:  # noqa: BLE001
            extra = {}
        scan = {**snap.scan.model_dump(), "sample_rate_hz": fr.spec.sample_rate_hz}
        info = {
            "backend": self.backend.name,
            "mixed_settings": fr.mixed,
            "started_at": fr.started_at,
            "finished_at": time.time(),
            "speed_factor": self.speed_factor,
            "model_source": snap.profile_source,
            "model": clean_json(snap.profile.to_dict()),
            "saturated_samples": fr.saturated_samples,
            "imaging": fr.imaging,
            "channels": ["height", *fr.channels],
            **({"frame": extra} if extra else {}),
        }
        # the store writes strict JSON; the frame's worst and median line beside the last's
        metrics = clean_json(
            {**frame_e_max(list(fr.line_e_max.values())), **(fr.last_metrics or {})}
        )
        run_id = self._store_frame(
            frame_id=fr.spec.frame_id,
            controller=snap.controller.model_dump(),
            scan=scan,
            metrics=metrics,
            image=fr.image,
            info=info,
            channels=fr.channels,
        )
        self.latest_frame = {
            "image": fr.image.copy(),
            "channels": {k: v.copy() for k, v in fr.channels.items()},
            "imaging": fr.imaging,
            "scan_size_um": fr.spec.scan_size_um,
            "pixels": fr.spec.pixels,
            "frame_id": fr.spec.frame_id,
            "run_id": run_id,
            "mode": snap.controller.mode,
            "scan_rate_hz": snap.scan.scan_rate_hz,
        }
        self.hub.publish(
            FrameMessage(
                frame_id=fr.spec.frame_id,
                run_id=run_id,
                metrics=metrics,
                info={
                    k: info[k]
                    for k in ("mixed_settings", "saturated_samples", "imaging", "channels")
                },
            )
        )

    def _store_frame(self, **frame) -> int | None:
        """Add the frame to the session's run; None (and ``storage: "full"``) when the
        store cannot keep it — the scan goes on, and the next frame tries again."""
        try:
            run_id = self.store.add_frame(self._run_id, started_at=self._session_t0, **frame)
        except StorageFull as exc:
            with self._lock:
                changed = self._storage["storage"] != "full"
                self._storage = {"storage": "full", "storage_reason": exc.reason}
            if changed:
                log.warning("frames are not stored: %s", exc.reason)
                self._publish_state()
            return None
        with self._lock:
            self._run_id = run_id
            changed = self._storage["storage"] != "ok"
            self._storage = {"storage": "ok", "storage_reason": None}
        if changed:
            log.info("frames are stored again (run %s)", run_id)
            self._publish_state()
        return run_id

    def live_image(self) -> dict | None:
        with self._lock:
            fr = self._frame
            if fr is None:
                return None
            return {
                "image": fr.image.copy(),
                "channels": {k: v.copy() for k, v in fr.channels.items()},
                "imaging": fr.imaging,
                "scan_size_um": fr.spec.scan_size_um,
                "pixels": fr.spec.pixels,
                "frame_id": fr.spec.frame_id,
                "run_id": None,
                "lines_done": fr.lines_done,
            }
