"""A PUT /controller without ``z``, and a stored design without ``z``, keep the active z
loop (issue 21): before, both reset it to the default. A body WITH ``z`` still sets it,
and GET → PUT still round-trips. (The z gate on the kept z loop, in constant force:
tests/test_server_zaxis_coupling.py.)"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.schemas.zaxis import ZIn
from server.testing import make_app

API = "/api/v1"
KI = 4000.0  # not the default 3600: a reset would show


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with TestClient(make_app(tmp_path_factory.mktemp("keepz"))) as c:
        yield c


@pytest.fixture()
def tuned_z(client):
    """The active z loop set to K_I = 4000 (and restored to the default after)."""
    assert ZIn().ki != KI
    r = client.patch(API + "/controller?bode=false", json={"z": {"ki": KI}})
    assert r.status_code == 200, r.text
    z = client.get(API + "/controller").json()["z"]
    yield z
    client.patch(API + "/controller?bode=false", json={"z": ZIn().model_dump()})


def _without_z(body: dict) -> dict:
    return {k: v for k, v in body.items() if k != "z"}


def test_put_without_z_keeps_the_active_z_loop(client, tuned_z):
    body = _without_z(client.get(API + "/controller").json())
    body["kc"] = body["kc"] * 0.99  # a real change of x
    r = client.put(API + "/controller?bode=false", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["z"] == tuned_z and r.json()["kc"] == body["kc"]
    assert client.get(API + "/controller").json()["z"] == tuned_z


def test_get_put_round_trips_with_z(client, tuned_z):
    before = client.get(API + "/controller").json()
    r = client.put(API + "/controller?bode=false", json=before)
    assert r.status_code == 200
    assert client.get(API + "/controller").json() == before


def test_put_with_z_still_sets_it(client, tuned_z):
    body = client.get(API + "/controller").json()
    body["z"] = {**body["z"], "ki": 3000.0, "feedforward": "coupling"}
    r = client.put(API + "/controller?bode=false", json=body)
    assert r.status_code == 200, r.text
    z = client.get(API + "/controller").json()["z"]
    assert z["ki"] == 3000.0 and z["feedforward"] == "coupling"


def test_the_schema_says_so(client):
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    text = schema["ControllerConfig"]["properties"]["z"]["description"]
    assert "keeps the active z loop" in text and "round-trips" in text


def test_a_design_saved_from_the_active_controller_keeps_its_z(client, tuned_z):
    d = client.post(API + "/designs", json={"name": "with z"}).json()
    assert d["controller"]["z"] == tuned_z
    client.patch(API + "/controller?bode=false", json={"z": {"ki": 3000.0}})
    r = client.post(API + f"/designs/{d['id']}/apply")
    assert r.status_code == 200, r.text
    assert client.get(API + "/controller").json()["z"] == tuned_z  # the design's z


def test_a_design_without_z_keeps_the_active_z_loop(client, tuned_z):
    given = _without_z(client.get(API + "/controller").json())
    d = client.post(API + "/designs", json={"name": "x only", "controller": given}).json()
    assert "z" not in d["controller"]  # stored as given
    r = client.post(API + f"/designs/{d['id']}/apply")
    assert r.status_code == 200, r.text
    assert r.json()["z"] == tuned_z
    assert client.get(API + "/controller").json()["z"] == tuned_z


def test_a_design_stored_before_z_existed_keeps_the_active_z_loop(client, tuned_z):
    store = client.app.state.store
    old = _without_z(client.get(API + "/controller").json())  # as saved before issue 21
    d = store.create_design("before z", old, "")
    client.patch(API + "/controller?bode=false", json={"kc": old["kc"] * 0.98})
    r = client.post(API + f"/designs/{d['id']}/apply")
    assert r.status_code == 200, r.text
    now = client.get(API + "/controller").json()
    assert now["z"] == tuned_z and now["kc"] == old["kc"]


def test_a_design_updated_without_z_is_stored_without_it(client, tuned_z):
    d = client.post(API + "/designs", json={"name": "to update"}).json()
    assert "z" in d["controller"]
    given = _without_z(client.get(API + "/controller").json())
    r = client.put(API + f"/designs/{d['id']}", json={"controller": given})
    assert r.status_code == 200 and "z" not in r.json()["controller"]
