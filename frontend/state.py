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
from server.schemas.stream import LineMessage

__all__ = ["ControllerEvent", "ControllerSync", "IlcHistory", "LiveFrame"]

log = logging.getLogger(__name__)

#: a local edit keeps remote changes from moving the controls back for this long (s)
ECHO_HOLD_S = 0.6


@dataclass
class ControllerEvent:
    """What the GUI should show after a controller request or a remote change.

    The readouts render ``analysis``: always the server's analysis of the *active* state
    (model × controller × scan) at ``version``. A refused proposal comes separately, as
    ``proposal`` (its analysis from the 409 body), to be shown as a marked preview.
    """

    controller: dict  # as shown in the controls (the proposal after a refusal)
    active: dict | None  # as active on the server
    analysis: dict | None  # the server's analysis of the active state
    refusal: ApiError | None = None  # 409/422 when ``controller`` was not applied
    error: str | None = None  # transport or server failure
    source: str = "local"  # "local", "remote" (stream/REST/model), "initial", "revert"
    client_id: int | None = None  # the browser whose edit caused it
    t_submit: float | None = None  # monotonic time of the edit (for latency stats)
    seq: int = 0
    proposal: dict | None = None  # analysis of the refused ``controller`` (preview)
    version: int | None = None  # the server state version ``analysis`` describes

    @property
    def pending(self) -> bool:
        """True when the controls hold something other than the active controller."""
        return self.refusal is not None or self.error is not None


class ControllerSync:
    """Coalesced ``PUT /controller`` of what the GUI shows; the server's state from the stream.

    A local edit is one request: the PUT's answer carries the analysis of the state it
    committed (``analysis``, with its ``state_version``), which is rendered.

    ``propose(patch)`` merges ``patch`` into the shown controller and queues the *whole*
    controller for the server (latest wins, one request in flight). Listeners get a
    :class:`ControllerEvent` after every answer, on a worker thread.

    Server truth: every change message of the stream (model, controller, scan settings)
    carries the state's ``state_version``; when it is newer than the version rendered,
    ``GET /analysis`` (which carries the controller, its analysis and the version) is
    fetched and rendered — after a model change too, where the controller is unchanged
    but every margin moved.
    """

    def __init__(self, api: ApiClient, executor=None) -> None:
        self.api = api
        self._lock = threading.RLock()
        self.shown: dict | None = None
        self.active: dict | None = None
        self.analysis: dict | None = None  # of the active state
        self.proposal: dict | None = None  # of a refused proposal
        self.refusal: ApiError | None = None
        self.version = -1  # the state version rendered
        self.announced = -1  # the newest state version the stream announced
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
            if ev.version is None:
                ev.version = self.version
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

    def revert(self, client_id: int | None = None) -> ControllerEvent | None:
        """Drop the refused proposal: the controls go back to the active controller."""
        with self._lock:
            if self.active is None:
                return None
            self.shown = copy.deepcopy(self.active)
            self.refusal = None
            self.proposal = None
            ev = ControllerEvent(
                copy.deepcopy(self.active), copy.deepcopy(self.active), self.analysis,
                None, None, "revert", client_id,
            )  # fmt: skip
        self._emit(ev)
        return ev

    def drop_fields(self, *fields: str, client_id: int | None = None) -> None:
        """Give the top-level ``fields`` of the shown controller their active values again
        (a control that shows the active value after a refusal, e.g. the Scan section's
        mode): a later edit elsewhere does not send the refused value again. When the shown
        controller is then the active one, the refusal is over (a "revert" event)."""
        with self._lock:
            if self.active is None or self.shown is None:
                return
            for f in fields:
                if f in self.active:
                    self.shown[f] = copy.deepcopy(self.active[f])
            same = _same(self.shown, self.active)
        if same:
            self.revert(client_id)

    def _adopt(self, analysis: dict | None) -> None:
        """Under ``_lock``: take the server's analysis (and its version) as the active state."""
        if not isinstance(analysis, dict):
            return
        v = analysis.get("state_version")
        if isinstance(v, int):
            if v < self.version:
                return  # an older state than the one rendered
            self.version = v
        self.analysis = analysis
        if isinstance(analysis.get("controller"), dict):
            self.active = analysis["controller"]

    def _send(self, value) -> None:
        ctrl, client_id, t0 = value
        try:
            applied = self.api.put_controller(ctrl)
        except ApiError as exc:
            proposal = exc.analysis
            if proposal is None and exc.status == 409:
                try:
                    proposal = self.api.analyze(ctrl)
                except Exception:
                    proposal = None
            body = exc.body if isinstance(exc.body, dict) else {}
            with self._lock:
                if isinstance(body.get("active_controller"), dict):
                    self.active = body["active_controller"]
                self.refusal = exc
                self.proposal = proposal
                active_now = copy.deepcopy(self.active)
                analysis = self.analysis
            self._emit(
                ControllerEvent(
                    ctrl,
                    active_now,
                    analysis,
                    exc,
                    None,
                    "local",
                    client_id,
                    t0,
                    proposal=proposal,
                )  # fmt: skip
            )
            self._catch_up()
            return
        # the answer carries the gate's analysis of the committed state: no GET /analysis
        with self._lock:
            self._adopt(applied["analysis"])
            self.refusal = None
            self.proposal = None
            active, analysis = self.active, self.analysis
        self._emit(ControllerEvent(ctrl, active, analysis, None, None, "local", client_id, t0))
        self._catch_up()

    def _send_failed(self, value, exc: BaseException) -> None:
        ctrl, client_id, t0 = value
        self._emit(
            ControllerEvent(
                ctrl,
                copy.deepcopy(self.active),
                self.analysis,
                None,
                f"{type(exc).__name__}: {exc}",
                "local",
                client_id,
                t0,
            )
        )

    def _catch_up(self) -> None:
        """After a local request: render a change announced meanwhile (another client's)."""
        if not self._put.busy and self.announced > self.version:
            self._remote.submit(None)

    # --- remote changes -----------------------------------------------------------------

    def load(self) -> ControllerEvent:
        """Fetch the active controller and its analysis (start-up, reconnect)."""
        analysis = self.api.get_analysis()  # carries the controller it analysed
        ctrl = analysis["controller"]
        with self._lock:
            self.version = -1
            self._adopt(analysis)
            self.active = ctrl
            self.shown = copy.deepcopy(ctrl)
            self.refusal = None
            self.proposal = None
            self.announced = max(self.announced, self.version)
        ev = ControllerEvent(ctrl, ctrl, analysis, None, None, "initial")
        self._emit(ev)
        return ev

    def remote_changed(self, controller: dict | None = None, version: int | None = None) -> None:
        """A change message of the stream (controller, model or scan settings): render the
        server's state if it is newer than what is shown."""
        with self._lock:
            if isinstance(version, int):
                if version <= self.version:
                    return  # already rendered (e.g. the echo of our own PUT)
                self.announced = max(self.announced, version)
        self._remote.submit(version)

    def _refresh_remote(self, version: int | None) -> None:
        """``GET /analysis`` and render it, for a change announced at ``version`` (None:
        a change without one, or :meth:`_catch_up`'s)."""
        if self._put.busy:
            return  # the request in flight renders the newer state when it returns
        with self._lock:
            if isinstance(version, int) and version <= self.version:
                # rendered meanwhile: our own PUT's answer carried this state (its echo
                # came before the answer was adopted), so there is nothing newer to fetch
                return
        analysis = self.api.get_analysis()  # carries the controller it analysed
        ctrl = analysis["controller"]
        with self._lock:
            if self._put.busy:
                return
            v = analysis.get("state_version")
            if isinstance(v, int) and v < self.version:
                return  # older than what is shown
            self._adopt(analysis)
            self.active = ctrl
            self.shown = copy.deepcopy(ctrl)
            self.refusal = None
            self.proposal = None
            analysis = self.analysis
        self._emit(ControllerEvent(ctrl, ctrl, analysis, None, None, "remote"))

    def wait_idle(self, timeout: float = 10.0) -> bool:
        return self._put.wait_idle(timeout) and self._remote.wait_idle(timeout)


def _same(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


#: points the learning plot keeps (all seeds; the oldest go first)
ILC_KEEP = 20_000


class IlcHistory:
    """e_max per line of the learning feedforward (mode ilc), every line the stream
    brings (fed on the stream thread, so a hidden section or a slow tick loses nothing),
    as segments: one per seed. A new segment starts when the learner's ``seeds`` count
    changes or its line count falls (a reset); it is drawn after the previous one on a
    common axis (x = the segment's start + the learner's line number), with the re-seed
    marked at its start. :meth:`backfill` takes ``GET /controller/ilc`` (the history since
    the last seed) when the dashboard starts following mid-learning."""

    def __init__(self, keep: int = ILC_KEEP) -> None:
        self.lock = threading.Lock()
        self.points: deque = deque(maxlen=int(keep))  # (x, e_max %)
        self.reseeds: list[tuple[float, str]] = []  # (x, why) of every segment start but the first
        self.version = 0
        self._start = 0.0  # x of the current segment's line 0
        self._last_lines: int | None = None
        self._seeds: int | None = None
        self._last_seq = -1
        self.status = None  # the newest IlcLineStatus

    def _new_segment(self, why: str) -> None:
        if self.points:
            self._start = self.points[-1][0]
            self.reseeds.append((self._start + 1, why))
            lo = self.points[0][0]
            self.reseeds = [r for r in self.reseeds if r[0] >= lo]

    def add(self, line_seq: int, ilc) -> None:
        """One line message's ``ilc`` status (None outside mode ilc: nothing changes)."""
        if ilc is None:
            return
        if line_seq <= self._last_seq:
            if self._last_seq - line_seq < 1000:
                return  # a line already taken
            self.reset_view()  # the counter started again: a new server
        with self.lock:
            self._last_seq = line_seq
            self.status = ilc
            n = int(ilc.lines)
            if self._seeds is not None and (
                ilc.seeds != self._seeds or (self._last_lines is not None and n <= self._last_lines)
            ):
                why = ilc.seed_reason if ilc.seeds != self._seeds else (ilc.note or "reset")
                self._new_segment(why or "re-seeded")
            self._seeds = ilc.seeds
            self._last_lines = n
            if ilc.e_max_pct is not None:
                self.points.append((self._start + n, float(ilc.e_max_pct)))
            self.version += 1

    def backfill(self, described: dict) -> None:
        """Fill an empty history from ``GET /controller/ilc`` (its ``history`` since the
        seed and its ``status``): the plot shows the whole current learning at once."""
        hist = described.get("history") if isinstance(described, dict) else None
        st = described.get("status") if isinstance(described, dict) else None
        if not hist or not isinstance(st, dict):
            return
        with self.lock:
            if self.points:
                return  # the stream got there first
            for h in hist:
                if isinstance(h, dict) and isinstance(h.get("e_max_pct"), int | float):
                    self.points.append((float(h["line"]), float(h["e_max_pct"])))
            self._seeds = st.get("seeds")
            self._last_lines = int(st.get("lines") or 0)
            self.version += 1

    def reset_view(self) -> None:
        """Forget everything (e.g. after the user reset the learning)."""
        with self.lock:
            self.points.clear()
            self.reseeds = []
            self._start = 0.0
            self._last_lines = None
            self._seeds = None
            self._last_seq = -1
            self.version += 1

    def snapshot(self) -> tuple[list, list, int]:
        """(points, re-seeds, version)."""
        with self.lock:
            return list(self.points), list(self.reseeds), self.version


@dataclass
class LiveFrame:
    """The frame being scanned, assembled from ``line`` stream messages."""

    frame_id: int | None = None
    pixels: int = 0
    size_um: float = 1.0
    image: np.ndarray = field(default_factory=lambda: np.full((1, 1), np.nan))
    previous: np.ndarray | None = None  # the last frame of the same geometry
    lines_done: int = 0
    last_line: LineMessage | None = None
    last_metrics: dict | None = None
    n_lines: int = 0
    line_times: deque = field(default_factory=lambda: deque(maxlen=50))
    history: deque = field(default_factory=lambda: deque(maxlen=64))
    version: int = 0  # bumps with every line
    frame_version: int = 0  # bumps with every new frame
    completed: deque = field(default_factory=lambda: deque(maxlen=8))
    lock: threading.Lock = field(default_factory=threading.Lock)
    ilc: IlcHistory = field(default_factory=IlcHistory)

    def add_line(self, msg: LineMessage) -> None:
        """Put the line's image row in the frame (a new frame when its id or geometry
        differs) and keep the message as the last line and in the history."""
        row = np.asarray(msg.deflection, dtype=np.float32)
        fid = msg.frame_id
        n = int(msg.lines_total or row.size or 1)
        i = int(msg.line)
        with self.lock:
            if fid != self.frame_id or self.image.shape != (n, row.size):
                shape = (n, max(1, row.size))
                same = self.image.shape == shape and self.lines_done > 0
                self.previous = self.image if same else None
                self.frame_id = fid
                self.pixels = n
                self.image = np.full(shape, np.nan, dtype=np.float32)
                self.frame_version += 1
            self.size_um = float(msg.scan_size_um or self.size_um)
            if 0 <= i < n and row.size == self.image.shape[1]:
                self.image[i] = row
            self.lines_done = i + 1
            self.last_line = msg
            self.last_metrics = msg.metrics or self.last_metrics
            self.n_lines += 1
            self.line_times.append(time.monotonic())
            self.history.append(msg)
            self.version += 1
        self.ilc.add(msg.line_seq, msg.ilc)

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
