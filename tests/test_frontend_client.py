"""The dashboard's API client: error decoding, auth, paths — against a mock transport and
against the real server app (REST through Starlette's TestClient, the stream through a
real uvicorn on a free port)."""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest

from frontend.client import ApiClient, ApiError, StreamClient, error_message
from frontend.state import ControllerSync, LiveFrame
from server.schemas.stream import ControllerMessage, LineMessage

# --- error messages -------------------------------------------------------------------


def test_error_message_shapes():
    assert error_message("scan is already running") == "scan is already running"
    pyd = [
        {"loc": ["body", "pid", "kp"], "msg": "Input should be less than or equal to 10000"},
        {"loc": ["query", "n_points"], "msg": "bad"},
    ]
    assert (
        error_message(pyd) == "pid.kp: Input should be less than or equal to 10000; n_points: bad"
    )
    refusal = {"message": "refused", "reasons": [{"code": "unstable", "message": "unstable at 5"}]}
    assert error_message(refusal) == "refused; unstable at 5"
    assert error_message(None) == ""


def _mock(handler) -> ApiClient:
    return ApiClient(
        "http://api.test:8000/", token="t" * 20, transport=httpx.MockTransport(handler)
    )


def test_paths_auth_and_409_with_analysis():
    seen = []

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append((req.method, req.url.path, req.headers.get("authorization")))
        if req.url.path == "/api/v1/controller" and req.method == "PUT":
            body = {
                "detail": "refused: closed loop is unstable at K_C = 5",
                "reasons": [{"code": "unstable", "field": "kc", "message": "unstable"}],
                "analysis": {"stable": False, "gain_margin_db": -4.4},
                "active_controller": {"kc": 1.0},
            }
            return httpx.Response(409, json=body)
        if req.url.path == "/api/v1/runs":
            return httpx.Response(200, json={"runs": [{"id": 2}, {"id": 1}], "total": 2})
        return httpx.Response(200, json={"ok": True})

    api = _mock(handler)
    assert api.base_url == "http://api.test:8000"
    assert api.health() == {"ok": True}
    with pytest.raises(ApiError) as ei:
        api.put_controller({"kc": 5.0})
    err = ei.value
    assert err.status == 409
    assert "unstable at K_C = 5" in err.message
    assert err.analysis == {"stable": False, "gain_margin_db": -4.4}
    assert [r["id"] for r in api.list_runs()] == [2, 1]
    assert all(p.startswith("/api/v1/") for _, p, _ in seen)
    assert all(a == "Bearer " + "t" * 20 for _, _, a in seen)
    assert api.stream_url() == "ws://api.test:8000/api/v1/stream"


def test_base_url_may_include_the_prefix():
    api = ApiClient("https://host:9/api/v1")
    assert api.base_url == "https://host:9"
    assert api.stream_url() == "wss://host:9/api/v1/stream"


# --- against the real server app ------------------------------------------------------


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from server.app import create_app
    from server.settings import ServerSettings

    settings = ServerSettings(data_dir=tmp_path_factory.mktemp("api"), speed_factor=8.0)
    return create_app(settings)


@pytest.fixture(scope="module")
def api(app):
    from fastapi.testclient import TestClient

    with TestClient(app) as tc:
        yield ApiClient("http://testserver", http=tc)


def test_controller_round_trip_and_refusal(api):
    ctrl = api.get_controller()
    assert set(ctrl) >= {"kc", "mode", "notch_enabled", "notch", "pid", "inversion"}
    ctrl["kc"] = 0.5
    assert api.put_controller(ctrl)["kc"] == 0.5
    a = api.get_analysis()
    assert a["stable"] is True and a["gain_margin_db"] > 6
    assert len(a["bode"]["freq_hz"]) == len(a["bode"]["open_loop_mag_db"])
    bad = dict(ctrl, kc=50.0)
    with pytest.raises(ApiError) as ei:
        api.put_controller(bad)
    assert ei.value.status == 409
    assert ei.value.analysis is not None and ei.value.analysis["stable"] is False
    assert api.get_controller()["kc"] == 0.5  # refused → unchanged
    proposal = api.analyze(bad)  # analysing an unsafe controller is allowed
    assert proposal["stable"] is False


def test_validation_error_names_the_field(api):
    ctrl = api.get_controller()
    ctrl["pid"]["kp"] = -1.0
    with pytest.raises(ApiError) as ei:
        api.put_controller(ctrl)
    assert ei.value.status == 422
    assert "kp" in ei.value.message


def test_controller_sync_applies_and_reports_refusals(api):
    sync = ControllerSync(api)
    events = []
    sync.subscribe(events.append)
    sync.load()
    assert events[-1].source == "initial"
    sync.propose({"kc": 0.7})
    assert sync.wait_idle(10)
    ev = events[-1]
    assert ev.refusal is None and ev.analysis["kc"] == pytest.approx(0.7)
    assert api.get_controller()["kc"] == pytest.approx(0.7)
    sync.propose({"kc": 40.0})
    assert sync.wait_idle(10)
    ev = events[-1]
    assert ev.refusal is not None and ev.refusal.status == 409
    # the refused proposal's analysis is a preview; the readouts keep the active state's
    assert ev.proposal["stable"] is False and ev.proposal["kc"] == 40.0
    assert ev.analysis["kc"] == pytest.approx(0.7) and ev.analysis["stable"] is True
    assert ev.active["kc"] == pytest.approx(0.7)
    assert sync.shown["kc"] == 40.0  # what the user set stays visible with the warning


def test_fit_upload_returns_measured_frf_and_errors(api):
    from importlib.resources import files

    csv = (files("afmcore") / "data" / "cubespec-fsm-g11-frf.csv").read_bytes()
    out = api.fit_model(csv, "fsm.csv", n_poles=4, n_zeros=2, fmin_hz=5.0, fmax_hz=1000.0)
    assert out["activated"] is False
    assert len(out["frf"]["freq_hz"]) == len(out["frf"]["mag_db"])
    assert len(out["errors"]["e_mag_db"]) == len(out["errors"]["freq_hz"])
    from frontend.plots import fig2_from_fit, fig2_specs

    specs = fig2_specs(fig2_from_fit(out))
    assert set(specs) == {"mag", "phase", "e_mag", "e_pha"}


# --- the stream through a real server -------------------------------------------------


@pytest.fixture(scope="module")
def live_server(tmp_path_factory):
    import uvicorn

    from frontend.testing import free_port, wait_http
    from server.app import create_app
    from server.settings import ServerSettings

    port = free_port()
    settings = ServerSettings(data_dir=tmp_path_factory.mktemp("live"), port=port, speed_factor=8.0)
    config = uvicorn.Config(
        create_app(settings), host="127.0.0.1", port=port, log_level="warning", ws="websockets"
    )
    server = uvicorn.Server(config)
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}"
    wait_http(url + "/api/v1/health", timeout=30)
    yield url
    server.should_exit = True
    t.join(10)


def test_stream_delivers_snapshot_changes_and_lines(live_server):
    api = ApiClient(live_server)
    msgs: list = []
    got = threading.Event()

    def on_msg(m):
        msgs.append(m)
        if m.type == "line":
            got.set()

    stream = api.stream(on_msg).start()
    try:
        assert stream.connected.wait(10)
        deadline = time.time() + 10
        while not any(m.type == "snapshot" for m in msgs) and time.time() < deadline:
            time.sleep(0.05)
        ctrl = api.get_controller()
        ctrl["kc"] = 0.9
        api.put_controller(ctrl)
        api.start_scan()
        assert got.wait(20), [m.type for m in msgs]
        api.stop_scan()
        types = [m.type for m in msgs]
        assert types[0] == "snapshot"
        ctrl_msgs = [m for m in msgs if isinstance(m, ControllerMessage)]
        assert ctrl_msgs and ctrl_msgs[0].controller["kc"] == 0.9
        live = LiveFrame()
        for m in msgs:
            if isinstance(m, LineMessage):
                live.add_line(m)
        snap = live.snapshot()
        assert snap["lines_done"] >= 1
        assert snap["image"].shape == (snap["pixels"], len(msgs[types.index("line")].deflection))
    finally:
        stream.stop()
        api.close()


def test_stream_reconnects_after_a_refused_connection():
    # nothing listens on this port: the client keeps retrying without raising
    from frontend.testing import free_port

    s = StreamClient(
        f"ws://127.0.0.1:{free_port()}/api/v1/stream", lambda m: None, max_backoff_s=0.1
    ).start()
    time.sleep(0.6)
    s.stop()
    assert s.reconnects >= 2 and not s.connected.is_set()
    assert s.last_error


def test_decode_batches_and_json():
    from frontend.client import _decode

    assert _decode(json.dumps({"type": "line"})) == [{"type": "line"}]
    assert _decode(json.dumps([{"type": "a"}, 3, {"type": "b"}])) == [{"type": "a"}, {"type": "b"}]
    assert _decode(b'{"type": "x"}') == [{"type": "x"}]


def test_token_reaches_rest_and_the_stream(tmp_path):
    import uvicorn

    from frontend.testing import free_port, wait_http
    from server.app import create_app
    from server.settings import ServerSettings

    token = "dashboard-test-token-0123456789"
    port = free_port()
    settings = ServerSettings(data_dir=tmp_path, port=port, api_token=token)
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    )
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}"
    try:
        wait_http(url + "/api/v1/health", timeout=30)
        with pytest.raises(ApiError) as ei:
            ApiClient(url).get_controller()
        assert ei.value.status == 401
        api = ApiClient(url, token=token)
        assert api.get_controller()["kc"] > 0
        got = threading.Event()
        ok = api.stream(lambda m: got.set() if m.type == "snapshot" else None).start()
        denied = StreamClient(
            api.stream_url(), lambda m: None, token="wrong-token-0123456789"
        ).start()
        try:
            assert got.wait(10)
            time.sleep(0.5)
            assert denied.messages == 0  # refused before any data
        finally:
            ok.stop()
            denied.stop()
    finally:
        server.should_exit = True
        t.join(10)


def test_identify_from_the_live_scanner(api):
    out = api.identify(
        method="multisine", fmin_hz=20.0, fmax_hz=2000.0, amplitude_v=0.5, duration_s=0.3,
        n_poles=6, n_zeros=2, activate=False,
    )  # fmt: skip
    assert out["activated"] is False
    assert len(out["frf"]["freq_hz"]) > 10
    from frontend.plots import fig2_from_fit, fig2_specs

    assert "e_mag" in fig2_specs(fig2_from_fit(out))


class _HeldExecutor:
    """Runs what is submitted only when told (the order of a race, made deterministic)."""

    def __init__(self) -> None:
        self.held: list = []

    def submit(self, fn, *args, **kwargs):
        self.held.append(lambda: fn(*args, **kwargs))

    def run_all(self) -> None:
        while self.held:
            self.held.pop(0)()


class _AnalysisApi:
    """``get_analysis`` of a server at state version ``version``, counted."""

    def __init__(self, version: int) -> None:
        self.version = version
        self.calls = 0

    def get_analysis(self) -> dict:
        self.calls += 1
        return {"state_version": self.version, "kc": 0.5, "controller": {"kc": 0.5}}


def test_a_change_announced_and_rendered_before_its_refresh_runs_is_not_fetched_again():
    """The stream's echo of our own PUT can arrive before the PUT's answer is adopted: the
    refresh it queues then finds the announced state already rendered and fetches nothing
    (a CI run saw that extra GET /analysis after a K_C move); a newer announcement, or one
    without a version, is still fetched and rendered."""
    api, pool = _AnalysisApi(4), _HeldExecutor()
    sync = ControllerSync(api, executor=pool)
    events = []
    sync.subscribe(events.append)
    sync.load()
    assert (sync.version, api.calls) == (4, 1)
    sync.remote_changed(None, 5)  # the echo of version 5 …
    with sync._lock:  # … and then our PUT's answer, which carried version 5, is adopted
        sync._adopt({"state_version": 5, "kc": 0.6, "controller": {"kc": 0.6}})
    pool.run_all()
    assert api.calls == 1 and events[-1].source == "initial"  # nothing fetched again
    api.version = 6
    sync.remote_changed(None, 6)  # another client's change: fetched and rendered
    pool.run_all()
    assert api.calls == 2 and events[-1].source == "remote" and sync.version == 6
    sync.remote_changed(None, None)  # no version given: fetched
    pool.run_all()
    assert api.calls == 3
