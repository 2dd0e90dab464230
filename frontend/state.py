"""Shared state of the dashboard process: the controller as shown vs as active on the
server, and the live frame built from the stream.

One dashboard process serves every browser through viser's *shared* GUI handles, so there
is one copy of this state; other dashboard processes and REST scripts are kept in sync
through the ``/stream`` WebSocket.
"""

from __future__ import annotations

import copy
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from frontend.client import ApiClient, ApiError
from frontend.coalesce import Coalescer, merge_patch

__all__ = ["ControllerEvent", "ControllerSync", "LiveFrame"]

log = logging.getLogger(__name__)

#: a local edit keeps remote echoes from moving the controls back for this long (s)
ECHO_HOLD_S = 0.6


@dataclass
class ControllerEvent:
    """What the GUI should show after a controller request or a remote change."""

    controller: dict  # as shown (what the user set, or the server's after a remote change)
    active: dict | None  # as active on the server
    analysis: dict | None  # analysis of ``controller``
    refusal: ApiError | None = None  # 409/422 when ``controller`` was not applied
    error: str | None = None  # transport or server failure
    source: str = "local"  # "local" (this dashboard), "remote" (stream/REST), "initial"
    client_id: int | None = None  # the browser whose edit caused it
    t_submit: float | None = None  # monotonic time of the edit (for latency stats)
    seq: int = 0


class ControllerSync:
    """Coalesced ``PUT /controller`` of what the GUI shows; remote changes from the stream.

    ``propose(patch)`` merges ``patch`` into the shown controller and queues the *whole*
    controller for the server (latest wins, one request in flight). Listeners get a
    :class:`ControllerEvent` after every answer, on a worker thread.
    """

    def __init__(self, api: ApiClient, executor=None) -> None:
        self.api = api
        self._lock = threading.RLock()
        self.shown: dict | None = None
        self.active: dict | None = None
        self.analysis: dict | None = None
        self.refusal: ApiError | None = None
        self._listeners: list[Callable[[ControllerEvent], None]] = []
        self._seq = 0
        self._put = Coalescer(
            self._send, executor=executor, on_error=self._send_failed, name="controller-put"
        )
        self._remote = Coalescer(self._refresh_remote, executor=executor, name="controller-remote")
        self.latencies_ms: deque[float] = deque(maxlen=500)

    # --- listeners ----------------------------------------------------------------------

    def subscribe(self, fn: Callable[[ControllerEvent], None]) -> None:
        self._listeners.append(fn)

    def _emit(self, ev: ControllerEvent) -> None:
        with self._lock:
            self._seq += 1
            ev.seq = self._seq
        for fn in list(self._listeners):
            try:
                fn(ev)
            except Exception:
                log.exception("controller listener failed")

    # --- local edits --------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        return self._put.busy

    @property
    def put_stats(self):
        """Counts of the PUT coalescer: values submitted, requests sent, superseded."""
        return self._put.stats

    def snapshot(self) -> dict | None:
        with self._lock:
            return copy.deepcopy(self.shown)

    def propose(self, patch: dict, client_id: int | None = None) -> None:
        """Merge ``patch`` into the shown controller and send it (coalesced)."""
        with self._lock:
            if self.shown is None:
                return
            self.shown = merge_patch(self.shown, patch)
            value = (copy.deepcopy(self.shown), client_id, time.monotonic())
        self._put.submit(value)

    def _send(self, value) -> None:
        ctrl, client_id, t0 = value
        try:
            active = self.api.put_controller(ctrl)
        except ApiError as exc:
            analysis = exc.analysis
            if analysis is None and exc.status == 409:
                try:
                    analysis = self.api.analyze(ctrl)
                except Exception:
                    analysis = None
            body = exc.body if isinstance(exc.body, dict) else {}
            with self._lock:
                if isinstance(body.get("active_controller"), dict):
                    self.active = body["active_controller"]
                self.refusal = exc
                if analysis is not None:
                    self.analysis = analysis
                active_now = copy.deepcopy(self.active)
            self._emit(
                ControllerEvent(ctrl, active_now, analysis, exc, None, "local", client_id, t0)
            )
            return
        analysis = self.api.get_analysis()
        with self._lock:
            self.active = active
            self.refusal = None
            self.analysis = analysis
        self._emit(ControllerEvent(ctrl, active, analysis, None, None, "local", client_id, t0))

    def _send_failed(self, value, exc: BaseException) -> None:
        ctrl, client_id, t0 = value
        self._emit(
            ControllerEvent(
                ctrl,
                copy.deepcopy(self.active),
                None,
                None,
                f"{type(exc).__name__}: {exc}",
                "local",
                client_id,
                t0,
            )
        )

    # --- remote changes -----------------------------------------------------------------

    def load(self) -> ControllerEvent:
        """Fetch the active controller and its analysis (start-up, reconnect)."""
        ctrl = self.api.get_controller()
        analysis = self.api.get_analysis()
        with self._lock:
            self.shown = copy.deepcopy(ctrl)
            self.active = ctrl
            self.analysis = analysis
            self.refusal = None
        ev = ControllerEvent(ctrl, ctrl, analysis, None, None, "initial")
        self._emit(ev)
        return ev

    def remote_changed(self, controller: dict) -> None:
        """A ``controller`` stream message: adopt it unless a local edit is under way."""
        self._remote.submit(controller)

    def _refresh_remote(self, controller: dict) -> None:
        if self._put.busy or self._put.seconds_since_submit() < ECHO_HOLD_S:
            with self._lock:  # our own echo, or superseded by the edit in flight
                self.active = controller
            return
        with self._lock:
            same = self.shown is not None and _same(self.shown, controller)
            self.active = controller
        if same and self.refusal is None and self.analysis is not None:
            return
        analysis = self.api.get_analysis()
        with self._lock:
            if self._put.busy:
                return
            self.shown = copy.deepcopy(controller)
            self.analysis = analysis
            self.refusal = None
        self._emit(ControllerEvent(controller, controller, analysis, None, None, "remote"))

    def wait_idle(self, timeout: float = 10.0) -> bool:
        return self._put.wait_idle(timeout) and self._remote.wait_idle(timeout)


def _same(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


@dataclass
class LiveFrame:
    """The frame being scanned, assembled from ``line`` stream messages."""

    frame_id: int | None = None
    pixels: int = 0
    size_um: float = 1.0
    image: np.ndarray = field(default_factory=lambda: np.full((1, 1), np.nan))
    previous: np.ndarray | None = None  # the last frame of the same geometry
    lines_done: int = 0
    last_line: dict | None = None
    last_metrics: dict | None = None
    n_lines: int = 0
    line_times: deque = field(default_factory=lambda: deque(maxlen=50))
    history: deque = field(default_factory=lambda: deque(maxlen=64))
    version: int = 0  # bumps with every line
    frame_version: int = 0  # bumps with every new frame
    completed: deque = field(default_factory=lambda: deque(maxlen=8))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add_line(self, msg: dict) -> None:
        row = np.asarray(msg.get("deflection", []), dtype=np.float32)
        fid = msg.get("frame_id")
        n = int(msg.get("lines_total") or row.size or 1)
        i = int(msg.get("line", 0))
        with self.lock:
            if fid != self.frame_id or self.image.shape != (n, row.size):
                shape = (n, max(1, row.size))
                same = self.image.shape == shape and self.lines_done > 0
                self.previous = self.image if same else None
                self.frame_id = fid
                self.pixels = n
                self.image = np.full(shape, np.nan, dtype=np.float32)
                self.frame_version += 1
            self.size_um = float(msg.get("scan_size_um") or self.size_um)
            if 0 <= i < n and row.size == self.image.shape[1]:
                self.image[i] = row
            self.lines_done = i + 1
            self.last_line = msg
            self.last_metrics = msg.get("metrics") or self.last_metrics
            self.n_lines += 1
            self.line_times.append(time.monotonic())
            self.history.append(msg)
            self.version += 1

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            return {
                "frame_id": self.frame_id,
                "pixels": self.pixels,
                "size_um": self.size_um,
                "image": self.image.copy(),
                "previous": None if self.previous is None else self.previous.copy(),
                "lines_done": self.lines_done,
                "last_line": self.last_line,
                "version": self.version,
            }

    def line_rate(self) -> float | None:
        with self.lock:
            if len(self.line_times) < 2:
                return None
            dt = self.line_times[-1] - self.line_times[0]
            return (len(self.line_times) - 1) / dt if dt > 0 else None
