"""The gate refuses a scan whose slow-axis drive leaves the amplifier range.

Found after the bridge daemon began enforcing its own limits: a 100 µm scan drove y to
±15.6 V on the sim stage (3.2 µm/V), which the daemon then refused mid-scan. The gate must
refuse it before a line runs. Expected bound by hand: S/2 / 3.2 µm/V ≤ 10 V ⇔ S ≤ 64 µm.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.testing import make_app

API = "/api/v1"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from server.scanner.sim import TwinBackend

    app = make_app(tmp_path_factory.mktemp("yrange"), backend=TwinBackend())
    with TestClient(app) as c:
        yield c


def test_y_drive_beyond_the_amplifier_is_refused_with_the_largest_size(client):
    # slow rate so that the x feedforward stays in range and only y is at stake
    before = client.get(API + "/scan").json()
    r = client.patch(API + "/scan", json={"scan_size_um": 70.0, "scan_rate_hz": 1.0})
    assert r.status_code == 409, r.text
    reasons = r.json()["reasons"]
    y = [x for x in reasons if x["code"] == "y_range"]
    assert y and y[0]["field"] == "scan_size_um"
    assert "10.9 V" in y[0]["message"]  # 35 µm / 3.2 µm/V = 10.94 V
    assert "64 µm" in y[0]["hint"]
    after = client.get(API + "/scan").json()
    assert (after["scan_size_um"], after["scan_rate_hz"]) == (
        before["scan_size_um"],
        before["scan_rate_hz"],
    )  # nothing changed


def test_y_drive_at_the_bound_passes_the_y_check(client):
    before = client.get(API + "/scan").json()
    r = client.patch(API + "/scan", json={"scan_size_um": 64.0, "scan_rate_hz": 1.0})
    if r.status_code == 409:  # other reasons (x feedforward) may refuse it, but not y
        assert all(x["code"] != "y_range" for x in r.json()["reasons"])
    else:
        assert r.status_code == 200
        keys = ("scan_size_um", "scan_rate_hz")
        client.patch(API + "/scan", json={k: before[k] for k in keys})
