"""The AFMTune dashboard: a viser app that talks to the server only through its API.

:func:`run_dashboard` starts it; :class:`Dashboard` holds the viser server, the API client,
the shared state and the panels (Model, Feedback, Feedforward, Scan, Image, Z axis, Runs,
Paper & export, Auto-tune) as sections of the main panel (docked left; the "Section" buttons show
one, and only the shown one gets live updates); the K_C control, the loop readout ("Gain
margin", stable and accepted K_C ranges, the active model) and the loop plots sit in a
second panel, "Tuning" (docked right), so they are always in view together.

Server truth: the readouts render the server's analysis of the active state, refetched
whenever the stream announces a newer ``state_version`` (model, controller or scan
change); a refused proposal is shown beside it as a marked preview (ControllerSync).

Threads: viser runs its own event loop; GUI callbacks only queue work. API calls run on a
worker pool (:attr:`Dashboard.pool`) behind coalescers (latest value wins), the stream
runs on its own thread, and a render ticker pushes live data (traces, image, 3-D
surface) at bounded rates, to the shown section only (the 3-D surface, always in view,
every 4 s, held while K_C moves). Nothing CPU-heavy runs on viser's loop.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict, deque
from collections.abc import Iterable
from typing import Any

import viser

from frontend import viser_ext
from frontend.acting import ACTING, ContextPool, Session
from frontend.client import ApiClient, ApiError, StreamClient
from frontend.fmt import esc
from frontend.limits import Limits
from frontend.login import (
    LoginGate,
    LoginRefused,
    LoginThrottled,
    Sessions,
    allowed_hosts,
    authorize,
    user_html,
)
from frontend.panels.autotune import AutotunePanel
from frontend.panels.control import ControlPanel
from frontend.panels.feedback import FeedbackPanel
from frontend.panels.feedforward import FeedforwardPanel
from frontend.panels.guide import GuidePanel
from frontend.panels.image import ImagePanel
from frontend.panels.model import ModelPanel
from frontend.panels.paper import PaperPanel
from frontend.panels.runs import RunsPanel
from frontend.panels.scan import ScanPanel
from frontend.panels.zaxis import ZAxisPanel
from frontend.state import ControllerEvent, ControllerSync, LiveFrame
from server.login_limit import DEFAULT_MAX_FAILURES, DEFAULT_WINDOW_S, LoginLimiter
from server.schemas.stream import (
    AutotuneMessage,
    ControllerMessage,
    ControlMessage,
    FrameMessage,
    LineMessage,
    ModelMessage,
    ScanMessage,
    ScanSettingsMessage,
    SnapshotMessage,
    StreamMessage,
    TwinMessage,
)
from server.ws_cap import DEFAULT_MAX_WEBSOCKETS_PER_ADDRESS, WebSocketCap

__all__ = ["Dashboard", "run_dashboard"]

log = logging.getLogger("frontend")

TICK_S = 0.05
PANEL_WIDTH = 540  # the main panel (sections), docked left
TUNING_WIDTH = 520  # the tuning panel (K_C, readouts, loop plots), docked right
# viser's toasts (e.g. "Software WebGL rendering detected", refusals) stack 20 em (≈ 330 px)
# wide at 1 em right of the left panel: with a smaller gap between the two docked panels
# they cover the tuning panel's left edge (its labels read "_C (log₁₀)"). At a 1400 px
# window the two widths above leave 340 px (tests/test_browser_latency_views.py).
#: while a controller edit is on its way to the browser, the live views (traces, image,
#: 3-D surface) wait — at most this long — so that the Bode update is not queued behind them
PRIORITY_MAX_S = 0.4
#: after the edit's GUI update is flushed: time for the browser to draw it undisturbed
PRIORITY_GRACE_S = 0.12
#: while the user tunes (an edit within this many seconds), live views tick at most …
TUNING_WINDOW_S = 1.5
TUNING_TICK_S = 0.25  # … every this many seconds (they stay live, at ≈ 4 Hz)
#: worker threads of the dashboard's pool (HTTP requests, renders off viser's event loop)
UI_WORKERS = 8


class Dashboard:
    """One dashboard process: a viser server shared by every browser that connects."""

    def __init__(
        self,
        api_url: str,
        port: int = 8080,
        host: str = "127.0.0.1",
        token: str | None = None,
        *,
        verbose: bool = False,
        extra_hosts: Iterable[str] = (),
        extra_origins: Iterable[str] = (),
        cookie_secure: str = "auto",
        trusted_proxies: Iterable[str] = (),
        login_max_failures: int = DEFAULT_MAX_FAILURES,
        login_window_s: float = DEFAULT_WINDOW_S,
        max_websockets_per_address: int = DEFAULT_MAX_WEBSOCKETS_PER_ADDRESS,
    ) -> None:
        """``extra_hosts`` / ``extra_origins``: Host names and Origins accepted besides
        loopback, the bind address and the page's own origin (AFM_ALLOWED_HOSTS,
        AFM_ALLOWED_ORIGINS); ``cookie_secure``, ``trusted_proxies``,
        ``login_max_failures``, ``login_window_s``: AFM_COOKIE_SECURE,
        AFM_TRUSTED_PROXIES, AFM_LOGIN_MAX_FAILURES, AFM_LOGIN_WINDOW_S
        (:mod:`frontend.login`); ``max_websockets_per_address``:
        AFM_MAX_WEBSOCKETS_PER_ADDRESS, the browsers' WebSockets one client address may
        hold open on this port (:func:`frontend.viser_ext.capped_gate`)."""
        self.api_url = api_url
        self.api = ApiClient(api_url, token=token)
        # the login: None = not known yet (the API has not answered), treated as required
        self._login_required: bool | None = None
        self.sessions = Sessions()
        self.api.authorize = self._authorize
        # the acting user follows the work into the pool (frontend.acting)
        self.pool = ContextPool(max_workers=UI_WORKERS, thread_name_prefix="afmtune-ui")
        self.controller = ControllerSync(self.api, executor=self.pool)
        self.live = LiveFrame()
        self.limits = Limits()  # filled from GET /limits once the API answers
        self.model: dict | None = None
        self.scan_status: dict = {}
        self.scan_settings: dict = {}
        self.timings: dict[str, deque] = defaultdict(lambda: deque(maxlen=200))
        self._stop = threading.Event()
        self._connected = False
        self._conn_info = "connecting…"
        self._stream: StreamClient | None = None
        self._last_load = 0.0
        self._prio_owner: object | None = None
        self._prio_until = 0.0
        self._tuning_until = 0.0
        self._last_tick: dict[int, float] = {}
        self._toasts: dict[tuple[int, str], Any] = {}
        self._toast_lock = threading.Lock()

        self.gate = LoginGate(
            self.sessions,
            self._verify_login,
            lambda: self._login_required,
            hosts=allowed_hosts(extra_hosts, host),
            origins=extra_origins,
            on_logout=self._close_session_clients,
            limiter=LoginLimiter(login_max_failures, login_window_s),
            cookie_secure=cookie_secure,
            trusted_proxies=trusted_proxies,
        )
        self.ws_cap = WebSocketCap(max_websockets_per_address)
        with viser_ext.gated_server(
            self.gate.check, ws_cap=self.ws_cap, client_address=self.gate.client_address
        ):
            self.server = viser.ViserServer(host=host, port=port, label="AFMTune", verbose=verbose)
        viser_ext.run_callbacks_as(self.server, ACTING, self.session_of)
        self.host, self.port = host, self.server.get_port()
        self._build()
        self.controller.subscribe(self._on_controller)
        self.server.on_client_connect(self._on_client_connect)
        self._ticker = threading.Thread(target=self._tick_loop, name="afmtune-ticker", daemon=True)

    # --- GUI ----------------------------------------------------------------------------

    def _build(self) -> None:
        gui = self.server.gui
        gui.configure_theme(
            control_width="large",
            show_logo=False,
            show_share_button=False,
            brand_color=(25, 95, 170),
        )
        try:
            gui.main_panel.dock_left()
            gui.main_panel.set_width(PANEL_WIDTH)
        except Exception:  # older viser: the default floating panel is fine
            pass
        gui.add_markdown(
            "**AFMTune** — piezo-scanner tuning (notch + PID feedback, optimal-inverse "
            "feedforward). Hover a control for its meaning and units."
        )
        self.conn = gui.add_html(self._conn_html())
        self.guide = GuidePanel(self)  # 1 Model → 2 Feedback → 3 Feedforward → 4 Scan
        self.guide.build()
        self.feedback = FeedbackPanel(self)
        # every gate refusal may ask it for a safe design (autotune.suggest_safe_design)
        self.autotune = AutotunePanel(self)
        # K_C, the readouts and the loop plots in a panel of their own, so that they stay in
        # view together whatever section the main panel shows and however far it is scrolled
        self.tuning = gui.add_panel()
        with self.tuning.add_tab("Tuning"):
            self.feedback.build_summary()
        try:
            self.tuning.dock_right()
            self.tuning.set_width(TUNING_WIDTH)
        except Exception:
            pass
        # who is in control, with Request/Release (issue 20): under the guide, above the
        # sections, in every browser
        self.control = ControlPanel(self)
        self.control.build()
        self.panels = [
            ModelPanel(self),
            self.feedback,
            FeedforwardPanel(self),
            ScanPanel(self),
            ImagePanel(self),
            ZAxisPanel(self),  # issue 21: the z loop and constant-force imaging
            RunsPanel(self),
            PaperPanel(self),
            self.autotune,
        ]
        # The sections: a button group the server sees (viser's tab group keeps the chosen
        # tab in the browser), each section a folder that only the chosen one shows. A
        # hidden folder is not in the page, and its live views get no updates at all
        # (Panel.shown); the section shown next is brought up to date on its first tick.
        titles = tuple(p.title for p in self.panels)
        self.section = gui.add_button_group(
            "Section", titles, hint="The part of the dashboard shown below."
        )
        self._folders: dict[str, Any] = {}
        for p in self.panels:
            with gui.add_folder(p.title, visible=p.title == titles[0]) as folder:
                p.build()
            self._folders[p.title] = folder
        self.section.on_click(lambda e: self.show_section(self.section.value))
        self.control.build_audit()  # the audit log, a folder below the sections
        self.panels.append(self.guide)  # events only: it sits above the sections
        self.panels.append(self.control)  # events only: the control line and the audit log

    @property
    def shown_section(self) -> str:
        """The title of the section the dashboard shows (the same in every browser)."""
        return self.section.value

    def show_section(self, title: str) -> None:
        """Show the section ``title`` and hide the others (one atomic GUI update)."""
        if title not in self._folders:
            raise ValueError(f"section: unknown {title!r} (one of {', '.join(self._folders)})")
        with self.server.atomic():
            if self.section.value != title:
                self.section.value = title
            for name, folder in self._folders.items():
                folder.visible = name == title

    def _conn_html(self) -> str:
        color = "#2b8a3e" if self._connected else "#b00020"
        state = self.scan_status.get("state", "—")
        return (
            f"<div id='afm-conn' data-connected='{int(self._connected)}' "
            f"style='font-size:0.8em;color:#555'>API <b>{esc(self.api.base_url)}</b> · stream "
            f"<b style='color:{color}'>{esc(self._conn_info)}</b> · scanner <b>{esc(state)}</b></div>"
        )

    def _refresh_conn(self) -> None:
        html = self._conn_html()
        if html != self.conn.content:  # every scan status passes here: send changes only
            self.conn.content = html

    # --- helpers for panels ---------------------------------------------------------------

    def notify(
        self,
        title: str,
        body: str,
        *,
        color: str | None = None,
        client_id: int | None = None,
        client=None,
        seconds: float | None = 6.0,
        key: str | None = None,
    ) -> None:
        """A toast for one browser (``client`` / ``client_id``) or for all of them.

        With ``key``, a browser has at most one live toast of that key: a new one replaces
        the previous (refusals during a drag do not pile up)."""
        clients = self.server.get_clients()
        if client is not None:
            targets = [client]
        elif client_id is not None and client_id in clients:
            targets = [clients[client_id]]
        else:
            targets = list(clients.values())
        for c in targets:
            try:
                if key is not None:
                    with self._toast_lock:
                        old = self._toasts.pop((c.client_id, key), None)
                    if old is not None:
                        try:
                            old.remove()
                        except Exception:
                            pass
                h = c.add_notification(
                    title, body, color=color, auto_close_seconds=seconds, with_close_button=True
                )
                if key is not None:
                    with self._toast_lock:
                        self._toasts[(c.client_id, key)] = h
            except Exception:
                log.debug("notification failed", exc_info=True)

    def clear_notification(self, key: str) -> None:
        """Remove the live toast of ``key`` in every browser (e.g. once the cause is gone)."""
        with self._toast_lock:
            items = [(k, h) for k, h in self._toasts.items() if k[1] == key]
            for k, _h in items:
                self._toasts.pop(k, None)
        for _k, h in items:
            try:
                h.remove()
            except Exception:
                pass

    # --- render priority -------------------------------------------------------------------

    def hold_live(self, owner: object) -> None:
        """``owner`` (a panel) has an interactive update on its way: the other panels' live
        pushes wait until :meth:`release_live` (or :data:`PRIORITY_MAX_S`)."""
        now = time.monotonic()
        self._prio_owner = owner
        self._prio_until = now + PRIORITY_MAX_S
        self._tuning_until = now + TUNING_WINDOW_S

    def release_live(self, owner: object) -> None:
        """The interactive update is flushed; let the browser draw it, then resume."""
        if self._prio_owner is owner:
            self._prio_until = min(self._prio_until, time.monotonic() + PRIORITY_GRACE_S)

    @property
    def user_tuning(self) -> bool:
        """True while the user tunes (a controller edit within :data:`TUNING_WINDOW_S`)."""
        return time.monotonic() < self._tuning_until

    def log_timing(self, name: str, seconds: float) -> None:
        self.timings[name].append(seconds * 1e3)

    def set_scan_status(self, status: dict, force_controls: bool = False) -> None:
        if not isinstance(status, dict):
            return
        self.scan_status = {**self.scan_status, **status}
        settings = {
            k: status[k] for k in ("scan_rate_hz", "scan_size_um", "pixels", "seed") if k in status
        }
        changed = settings and settings != {k: self.scan_settings.get(k) for k in settings}
        self.scan_settings = {**self.scan_settings, **settings}
        payload = {**self.scan_status, "_force_controls": force_controls}
        self._emit("scan", payload)
        if changed:
            self._emit("scan_settings", self.scan_settings)
        self._refresh_conn()

    def refresh_model(self) -> None:
        try:
            self.model = self.api.get_model()
        except Exception as exc:
            log.warning("GET /model failed: %s", exc)
            return
        self._emit("model", self.model)

    def _emit(self, kind: str, payload: Any) -> None:
        for p in self.panels:
            try:
                p.on_event(kind, payload)
            except Exception:
                log.exception("%s.on_event(%s) failed", type(p).__name__, kind)

    def _on_controller(self, ev: ControllerEvent) -> None:
        if ev.t_submit is not None:
            self.log_timing("controller-roundtrip", time.monotonic() - ev.t_submit)
        for p in self.panels:
            try:
                p.on_controller(ev)
            except Exception:
                log.exception("%s.on_controller failed", type(p).__name__)

    # --- the login (frontend.login) ------------------------------------------------------

    @property
    def login_required(self) -> bool:
        """True when the API asks for tokens (or has not told yet): then every browser
        logs in and acts with its user's token."""
        return self._login_required is not False

    def session_of(self, client_id: int) -> Session | None:
        """The logged-in user of browser ``client_id`` (from its session cookie), None
        without a login (or when none is needed)."""
        if not self.login_required:
            return None
        headers = viser_ext.connection_headers(self.server, client_id)
        return None if headers is None else self.sessions.from_headers(headers)

    def _authorize(self, method: str, path: str) -> dict | None:
        """Headers of one API request (:func:`frontend.login.authorize`): the acting
        browser user's token; a change without one is refused once the API is known to
        need tokens (before that no browser gets past the gate: it fails closed). A
        dashboard without a token of its own reads with the newest logged-in user's."""
        required = self._login_required is True
        headers = authorize(method, path, required)
        if headers is None and required and self.api.token is None:
            token = self.sessions.newest_token()
            if token is not None:
                headers = {"Authorization": f"Bearer {token}"}
        return headers

    def _stream_token(self) -> str | None:
        if self.api.token is not None or self._login_required is not True:
            return self.api.token
        return self.sessions.newest_token()

    def _close_session_clients(self, sid: str) -> None:
        """Close every browser connection of session ``sid`` (it logs out): another tab of
        that browser does not go on watching."""
        for cid in viser_ext.live_client_ids(self.server):
            s = self.session_of(cid)
            if s is not None and s.sid == sid:
                viser_ext.close_client(self.server, cid)

    def probe_login(self) -> None:
        """Ask the API whether it requires tokens (``GET /users/me``; 401: it does)."""
        try:
            me = self.api.call("GET", "/users/me")
            required = bool(me.get("tokens_required", True))
        except ApiError as exc:
            if exc.status == 401:
                required = True
            elif exc.status == 404:  # an API without users: a token means it needs one
                required = self.api.token is not None
            else:
                return
        except Exception:
            return  # not reachable: keep what we knew (unknown = required)
        self._login_required = required

    def _verify_login(self, name: str, token: str) -> str:
        """The role of ``name`` with ``token``, as the API tells; LoginRefused otherwise."""
        try:
            me = self.api.call("GET", "/users/me", headers={"Authorization": f"Bearer {token}"})
        except ApiError as exc:
            if exc.status in (401, 403):
                raise LoginRefused("unknown user name or wrong token") from None
            if exc.status == 429:  # the API's own failed-login limit: passed on as it is
                raise LoginThrottled(exc.message, exc.retry_after_s or 60) from None
            raise LoginRefused(
                f"the API refused the check ({exc.status}): {exc.message}", counts=False
            ) from None
        except Exception as exc:
            raise LoginRefused(
                f"the API did not answer ({type(exc).__name__})", counts=False
            ) from None
        if not isinstance(me, dict) or me.get("name") != name:
            raise LoginRefused("unknown user name or wrong token")
        return str(me.get("role"))

    def _on_client_connect(self, client) -> None:
        session = self.session_of(client.client_id)
        if session is not None:  # who is logged in, in this browser only
            try:
                client.gui.add_html(user_html(session), order=-1.0)
            except Exception:
                log.debug("user line failed", exc_info=True)
        for p in self.panels:
            try:
                p.on_client_connect(client)
            except Exception:
                log.debug("on_client_connect failed", exc_info=True)

    # --- start-up and the stream ------------------------------------------------------------

    def _load_all(self) -> None:
        """Fetch everything the panels show (start-up and after a stream reconnect)."""
        self._last_load = time.monotonic()
        try:
            self.limits = Limits(self.api.get_limits())
            self._emit("limits", self.limits)
        except Exception as exc:
            log.warning("GET /limits failed: %s", exc)
        try:
            self.controller.load()
        except Exception as exc:
            log.warning("loading the controller failed: %s", exc)
        try:
            self.set_scan_status(self.api.get_scan(), force_controls=True)
        except Exception as exc:
            log.warning("GET /scan failed: %s", exc)
        self.refresh_model()
        try:
            self._emit("runs", self.api.list_runs(limit=50))
        except Exception:
            pass
        self._emit("initial", None)

    def _wait_for_api(self, timeout: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout
        while not self._stop.is_set():
            try:
                self.api.health()
                return True
            except ApiError:
                return True  # it answers
            except Exception as exc:
                self._conn_info = f"waiting for API ({type(exc).__name__})"
                self._refresh_conn()
            if time.monotonic() > deadline:
                return False
            self._stop.wait(0.5)
        return False

    def _on_stream_status(self, ok: bool, info: str) -> None:
        if ok:  # the API may have restarted with (or without) tokens
            self.pool.submit(self.probe_login)
        self._connected = ok
        self._conn_info = "live" if ok else f"reconnecting ({info[:60]})"
        self._refresh_conn()

    def _on_stream(self, msg: StreamMessage) -> None:
        """One typed stream message (:mod:`server.schemas.stream`), on the stream thread."""
        if isinstance(msg, LineMessage):
            self.live.add_line(msg)
        elif isinstance(msg, SnapshotMessage):
            # first message of every (re)connection, and after the server dropped messages
            # for us: resynchronise everything (skipped right after the boot load, unless
            # the state changed between that load and this connection)
            v = msg.state_version
            newer = isinstance(v, int) and v > self.controller.version
            # the scan's state as of this connection, even when the reload is skipped: a
            # scan started between the boot load and the connection sends no other message
            # (starting a scan changes no state version), so the status would say "idle"
            self.set_scan_status(msg.scan.model_dump())
            if newer or time.monotonic() - self._last_load > 1.0:
                self.pool.submit(self._load_all)
        elif isinstance(msg, ControllerMessage):
            self.controller.remote_changed(msg.controller, msg.state_version)
        elif isinstance(msg, ScanMessage):
            self.set_scan_status(msg.scan.model_dump())
        elif isinstance(msg, ScanSettingsMessage):
            self.set_scan_status(msg.scan.model_dump())
            # the drive limits (and so the verdict) depend on the scan: re-render
            self.controller.remote_changed(None, msg.state_version)
        elif isinstance(msg, ModelMessage):
            # a new model moves every margin of the unchanged controller: re-render both
            self.pool.submit(self.refresh_model)
            self.controller.remote_changed(None, msg.state_version)
        elif isinstance(msg, FrameMessage):
            with self.live.lock:
                self.live.completed.append(msg)
            self._emit("frame", msg)
        elif isinstance(msg, AutotuneMessage):
            self._emit("autotune", msg)
        elif isinstance(msg, TwinMessage):  # the in-process twin's true plant changed
            self._emit("twin", msg.twin)
        elif isinstance(msg, ControlMessage):  # who is in control changed
            self._emit("control", msg.control)

    def _tick_loop(self) -> None:
        """Live pushes at bounded rates. While an interactive update has priority, only its
        owner ticks; while the user tunes, the others tick at ≤ 1/TUNING_TICK_S Hz."""
        while not self._stop.wait(TICK_S):
            now = time.monotonic()
            prio = self._prio_owner if now < self._prio_until else None
            tuning = now < self._tuning_until
            for p in self.panels:
                if prio is not None and p is not prio:
                    continue
                if not (p.shown or p.tick_when_hidden):
                    continue  # a hidden section: no updates (brought up to date when shown)
                if tuning and p is not self._prio_owner:
                    if now - self._last_tick.get(id(p), 0.0) < TUNING_TICK_S:
                        continue
                self._last_tick[id(p)] = now
                try:
                    p.tick(now)
                except Exception:
                    log.exception("%s.tick failed", type(p).__name__)

    def start(self) -> Dashboard:
        def boot() -> None:
            if not self._wait_for_api():
                self._conn_info = "API unreachable"
                self._refresh_conn()
            self.probe_login()
            self._load_all()
            self._stream = self.api.stream(
                self._on_stream, on_status=self._on_stream_status, token_fn=self._stream_token
            )
            self._stream.start()

        threading.Thread(target=boot, name="afmtune-boot", daemon=True).start()
        self._ticker.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._stream is not None:
            self._stream.stop()
        try:
            self.server.stop()
        except Exception:
            pass
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.api.close()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called (worker loops end)."""
        return self._stop.is_set()

    @property
    def stream(self) -> StreamClient | None:
        """The ``/stream`` follower (None until the boot thread has started it)."""
        return self._stream

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{host}:{self.port}"


def run_dashboard(
    api_url: str,
    port: int = 8080,
    host: str = "127.0.0.1",
    token: str | None = None,
    block: bool = True,
    verbose: bool = False,
    extra_hosts: Iterable[str] = (),
    extra_origins: Iterable[str] = (),
    **login_options,
) -> Dashboard:
    """Start the dashboard against the API at ``api_url``; serve it on ``host:port``.

    With ``block`` (the default) it runs until interrupted and then stops; otherwise it
    returns the running :class:`Dashboard` (call ``.stop()`` when done).
    ``login_options``: :class:`Dashboard`'s ``cookie_secure``, ``trusted_proxies``,
    ``login_max_failures``, ``login_window_s`` and ``max_websockets_per_address``.
    """
    dash = Dashboard(
        api_url,
        port=port,
        host=host,
        token=token,
        verbose=verbose,
        extra_hosts=extra_hosts,
        extra_origins=extra_origins,
        **login_options,
    ).start()
    if not block:
        return dash
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        dash.stop()
    return dash
