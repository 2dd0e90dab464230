"""Mode "ilc" on the live scanner (issue 11 items 1–3), through the API on the twin.

The server runs at speed factor 1 (real-time pace); times are *scanner* time (the line
messages' ``t0_s``), which at that pace is also the wall time once lines flow (the first
line's set-up — DC-gain calibration, the frame's sample — is excluded by the service's
pacing, as for every mode). Expected values: the 1.5 % e_max goal at 150 Hz is the issue's
(the paper's INV reaches ~1.8 % there on the twin: the seed line measures it); the bounds
come from :data:`afmcore.ilc.SETTINGS_BOUNDS`, which :class:`afmcore.ilc.IlcSettings`
enforces itself (checked here independently of the schema).
"""

from __future__ import annotations

import json
import math
import time

import pytest
from fastapi.testclient import TestClient

from afmcore.errors import ParameterError
from afmcore.ilc import GAIN_MAX, SETTINGS_BOUNDS, IlcSettings
from server.testing import make_app, recv

API = "/api/v1"
SCAN = {"scan_rate_hz": 150.0, "scan_size_um": 2.4, "pixels": 64, "seed": 1}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from server.scanner.sim import TwinBackend

    app = make_app(tmp_path_factory.mktemp("ilc"), backend=TwinBackend(), speed_factor=1.0)
    with TestClient(app) as c:
        assert c.put(API + "/scan", json=SCAN).status_code == 200
        yield c
        c.post(API + "/scan/stop")


def _wait_idle(c, timeout=30.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if c.get(API + "/scan").json()["state"] in ("idle", "fault"):
            return
        time.sleep(0.02)
    raise AssertionError("scan did not stop")


def _scan_lines(c, n, on_line=None, limit=5000):
    """Start a scan, collect ``n`` line messages (``on_line(i, msg)`` may act), stop."""
    out = []
    with c.websocket_connect(API + "/stream") as ws:
        assert ws.receive_json()["type"] == "snapshot"
        assert c.post(API + "/scan/start", json={}).status_code == 200
        for _ in range(limit):
            m = recv(ws)
            if m["type"] == "line":
                out.append(m)
                if on_line is not None:
                    on_line(len(out) - 1, m)
                if len(out) >= n:
                    break
            elif m["type"] == "scan" and m["scan"]["state"] == "fault":
                raise AssertionError(f"scan fault: {m['scan']}")
    c.post(API + "/scan/stop")
    _wait_idle(c)
    assert c.get(API + "/scan").json()["state"] == "idle"
    return out


def _set(c, **patch):
    r = c.patch(API + "/controller", json=patch)
    assert r.status_code == 200, r.text
    return r.json()


# --- settings ------------------------------------------------------------------------------
def test_ilc_settings_in_controller_and_openapi(client):
    ilc = client.get(API + "/controller").json()["ilc"]
    assert ilc == IlcSettings().to_dict()
    comp = client.get("/openapi.json").json()["components"]["schemas"]["IlcIn"]["properties"]
    assert comp["gain"]["exclusiveMinimum"] == 0 and comp["gain"]["maximum"] == GAIN_MAX
    for name in ("band_hz", "diverge_lines", "limit_margin", "converge_pct"):
        lo, hi = SETTINGS_BOUNDS[name]
        assert (comp[name]["minimum"], comp[name]["maximum"]) == (lo, hi), name
        # the learner itself accepts the bounds and refuses beyond them (independent check)
        IlcSettings(**{name: lo})
        IlcSettings(**{name: hi})
        with pytest.raises(ParameterError):
            IlcSettings(**{name: hi + 1 if isinstance(hi, int) else hi * 1.001})


@pytest.mark.parametrize(
    "body, field",
    [
        ({"ilc": {"gain": 0.0}}, "gain"),
        ({"ilc": {"gain": GAIN_MAX * 1.0001}}, "gain"),
        ({"ilc": {"band_hz": 0.5}}, "band_hz"),
        ({"ilc": {"diverge_lines": 51}}, "diverge_lines"),
        ({"ilc": {"diverge_lines": 2.5}}, "diverge_lines"),
        ({"ilc": {"limit_margin": 1.01}}, "limit_margin"),
        ({"ilc": {"converge_pct": 0.0}}, "converge_pct"),
        ({"ilc": {"transient_model": "yes"}}, "transient_model"),
        ({"ilc": {"rho": 0.5}}, "rho"),
        ({"mode": "learn"}, "mode"),
    ],
)
def test_bad_ilc_settings_are_422_naming_the_field(client, body, field):
    before = client.get(API + "/controller").json()
    r = client.patch(API + "/controller", json=body)
    assert r.status_code == 422, r.text
    assert any(field in [str(x) for x in e["loc"]] for e in r.json()["detail"]), r.text
    assert client.get(API + "/controller").json() == before  # nothing changed


def test_nan_gain_is_422(client):
    r = client.patch(
        API + "/controller",
        content='{"ilc": {"gain": NaN}}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422


def test_gate_treats_ilc_like_inv(client):
    """Same stability and feedforward verdict (the seed is u_opt)."""
    ctl = client.get(API + "/controller").json()
    body = lambda mode: {**ctl, "mode": mode}  # noqa: E731
    a_inv = client.post(API + "/analysis", json=body("inv")).json()
    a_ilc = client.post(API + "/analysis", json=body("ilc")).json()
    assert a_ilc["safety"]["safe"] == a_inv["safety"]["safe"] is True
    assert a_ilc["safety"]["drive"]["peak_u_ff_v"] == pytest.approx(
        a_inv["safety"]["drive"]["peak_u_ff_v"], rel=1e-12
    )
    assert a_ilc["policy"]["applies"] is True
    # an unstable K_C is refused in ilc as in inv (the twin loop goes unstable near K_C ≈ 5)
    r = client.patch(API + "/controller", json={"mode": "ilc", "kc": 50.0})
    assert r.status_code == 409
    assert any(x["code"] == "unstable" for x in r.json()["reasons"])


# --- the live learner ---------------------------------------------------------------------
def test_converges_below_1p5_pct_within_6_s(client):
    _set(client, mode="ilc", kc=1.0, ilc={"gain": 0.5})
    client.post(API + "/controller/ilc/reset")
    lines = _scan_lines(client, 120)
    t_first = lines[0]["t0_s"]
    e = [m["metrics"]["e_max_pct"] for m in lines]
    assert all(m["ilc"] is not None and m["mode"] == "ilc" for m in lines)
    hit = next(i for i, v in enumerate(e) if v <= 1.5)
    t_hit = lines[hit]["t0_s"] + lines[hit]["line_period_s"] - t_first
    print(
        f"e_max: first line {e[0]:.3f} %, <= 1.5 % at line {hit + 1} ({t_hit:.3f} s), "
        f"last 20 max {max(e[-20:]):.3f} %"
    )
    assert t_hit <= 6.0
    assert max(e[-20:]) <= 1.5  # and it stays there
    assert lines[-1]["ilc"]["state"] == "converged"
    assert lines[-1]["ilc"]["band_hz"] > 0
    assert all(m["saturation"]["samples"] == 0 for m in lines)
    st = client.get(API + "/controller/ilc").json()
    assert st["active"] is True and st["status"]["state"] == "converged"
    assert st["band_freq_hz"] and max(st["band_freq_hz"]) == pytest.approx(st["status"]["band_hz"])
    hist = {h["line"]: h["e_max_pct"] for h in st["history"]}  # (the scan ran on a little)
    assert hist[lines[-1]["ilc"]["lines"]] == pytest.approx(e[-1])


def test_over_eager_gain_never_faults_or_saturates(client):
    _set(client, mode="ilc", ilc={"gain": GAIN_MAX})
    client.post(API + "/controller/ilc/reset")
    lines = _scan_lines(client, 150)
    assert all(m["saturation"]["samples"] == 0 for m in lines)
    assert all(math.isfinite(m["metrics"]["e_max_pct"]) for m in lines)
    # no worse than the INV seed line by more than the guard's blow-up factor (3×)
    assert max(m["metrics"]["e_max_pct"] for m in lines) <= 3 * lines[0]["metrics"]["e_max_pct"]
    # the guard may halve the gain or fall back to the best drive (at the noise floor the
    # error wanders above 1.25 × its best), but never because the scanner clipped
    assert not any("clipped" in m["ilc"]["reason"] for m in lines)
    _set(client, ilc={"gain": 0.5})


def test_reset_reseeds(client):
    _set(client, mode="ilc", ilc={"gain": 0.5})
    resets = {}

    def on_line(i, m):
        if i == 60:
            resets["status"] = client.post(API + "/controller/ilc/reset").json()["status"]

    lines = _scan_lines(client, 80, on_line)
    assert resets["status"]["reason"] == "reset: re-seeded from u_opt"
    after = next(i for i, m in enumerate(lines) if i > 60 and m["ilc"]["lines"] <= 2)
    # the line after the reset plays u_opt again: its error is INV's, above the learned one
    assert lines[after]["metrics"]["e_max_pct"] > lines[60]["metrics"]["e_max_pct"]
    assert lines[after]["ilc"]["state"] == "learning"


def test_controller_change_reseeds_with_the_reason(client):
    _set(client, mode="ilc", kc=1.0)
    changed = {}

    def on_line(i, m):
        if i == 20:
            changed["seeds"] = m["ilc"]["seeds"]
            _set(client, kc=0.8)

    lines = _scan_lines(client, 60, on_line)
    later = [m for m in lines[21:] if m["ilc"]["seeds"] > changed["seeds"]]
    assert later, "no re-seed after the controller change"
    assert later[0]["ilc"]["seed_reason"].startswith("the controller changed")
    _set(client, kc=1.0)


def test_snapshot_kept_with_a_design_and_restored(client):
    _set(client, mode="ilc", kc=1.0, ilc={"gain": 0.5})
    client.post(API + "/controller/ilc/reset")
    lines = _scan_lines(client, 60)
    assert lines[-1]["ilc"]["state"] == "converged"
    r = client.post(API + "/designs", json={"name": "ilc-150"})
    assert r.status_code == 201
    did = r.json()["id"]
    assert r.json()["ilc"] is None
    r = client.post(API + f"/designs/{did}/ilc")
    assert r.status_code == 200, r.text
    meta = r.json()["ilc"]
    # the line rate the loop runs: 100 kHz / round(100 kHz / 150 Hz) samples
    assert (
        meta["line_rate_hz"] == pytest.approx(1e5 / round(1e5 / 150))
        and meta["scan_size_um"] == 2.4
    )
    snap = client.get(API + f"/designs/{did}/ilc").json()
    assert len(snap["u_ff_v"]) == snap["key"]["samples_per_line"] == round(1e5 / 150)
    json.dumps(snap)
    # forget, then apply the design: the learned drive comes back
    client.post(API + "/controller/ilc/reset")
    assert client.post(API + f"/designs/{did}/apply").status_code == 200
    assert client.get(API + "/controller/ilc").json()["restore_pending"]
    lines = _scan_lines(client, 5)
    first = lines[0]
    assert first["ilc"]["note"].startswith(f"restored design {did}")
    assert first["ilc"]["state"] == "converged"
    assert first["metrics"]["e_max_pct"] <= 1.5  # the learned drive, not INV's ~1.8 %

    # another scan size: refused, naming the field; nothing changed
    assert client.patch(API + "/scan", json={"scan_size_um": 2.0}).status_code == 200
    _set(client, kc=0.9)
    before = client.get(API + "/controller").json()
    r = client.post(API + f"/designs/{did}/apply")
    assert r.status_code == 409, r.text
    assert "scan_size_um" in r.json()["detail"]
    assert r.json()["reasons"][0]["field"] == "scan_size_um"
    assert client.get(API + "/controller").json() == before
    assert client.patch(API + "/scan", json={"scan_size_um": 2.4}).status_code == 200
    # a drive learned with another controller (K_C 0.9) is not kept with this design
    _scan_lines(client, 3)
    r = client.post(API + f"/designs/{did}/ilc")
    assert r.status_code == 409 and "controller" in r.json()["detail"]
    _set(client, kc=1.0)
