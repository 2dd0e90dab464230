"""A run records its frame's worst-line and median e_max (issue 19 item 4), and exports tell
the truth (item 5): files are named after the run and frame, a PNG's caption range and its
metadata are in the same unit, and one export (.zip) holds the PNG, .gsf, .npy and metadata
of one frame snapshot, each file carrying that run and frame id.

The per-line e_max sequence is designed by the test (a backend that reports it, like the
run #390 of the issue: worst line 7.22 %, last line 0.70 %), so the worst line and the
median are known by hand; a second frame on the plain linear backend is checked against
the e_max of the lines its stream carried (that backend's lines are alike: a consistency
check of stream and store, the designed frame is the one that tells worst from last).
"""

from __future__ import annotations

import dataclasses
import io
import json
import statistics
import time
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from afmcore.twin.imaging import ImagingParams
from server.gsf import read_gsf
from server.scanner.linear import LinearBackend
from server.testing import make_app
from tests.helpers import frame_lines

API = "/api/v1"
PIXELS = 16
SCAN = {"scan_rate_hz": 150.0, "scan_size_um": 2.4, "pixels": PIXELS, "seed": 3}
# the e_max (%) of the 16 lines of the designed frame: worst 7.22 (line 5), last 0.70
DESIGNED = [1.0, 2.5, 0.9, 3.1, 1.7, 7.22, 2.0, 0.8, 1.1, 1.3, 2.2, 0.6, 1.9, 0.75, 1.4, 0.70]
# the median of 16 values is the mean of the 8th and 9th smallest: sorted,
# 0.6 0.7 0.75 0.8 0.9 1.0 1.1 1.3 | 1.4 1.7 1.9 2.0 2.2 2.5 3.1 7.22 → (1.3 + 1.4) / 2
DESIGNED_MEDIAN = 1.35


class DesignedLinear(LinearBackend):
    """The linear backend with a known deflection sensitivity (as the twin has) whose line
    e_max follows :data:`DESIGNED` while ``designed`` is on, its frame figure the running
    maximum as a frame accumulator keeps it."""

    def __init__(self) -> None:
        super().__init__()
        self.device.profile = SimpleNamespace(imaging=ImagingParams())
        self.designed = True
        self._worst = 0.0

    def run_line(self, cmd):
        d = super().run_line(cmd)
        if not self.designed:
            return d
        e = DESIGNED[cmd.line % len(DESIGNED)]
        self._worst = e if cmd.line == 0 else max(self._worst, e)
        metrics = {**d.metrics, "e_max_pct": e, "frame_e_max_pct": self._worst}
        return dataclasses.replace(d, metrics=metrics)


def _wait_runs(c, n: int) -> None:
    t0 = time.monotonic()
    while c.get(API + "/runs").json()["total"] < n:  # bounded: ≤ 30 s
        assert time.monotonic() - t0 < 30, f"{n} runs not stored"
        time.sleep(0.02)


@pytest.fixture(scope="module")
def backend():
    return DesignedLinear()


@pytest.fixture(scope="module")
def client(tmp_path_factory, backend):
    with TestClient(make_app(tmp_path_factory.mktemp("exp"), backend=backend)) as c:
        assert c.put(API + "/scan", json=SCAN).status_code == 200
        assert c.post(API + "/scan/start", json={"frames": 1}).status_code == 200
        _wait_runs(c, 1)
        yield c


def _zip(resp) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(resp.content)) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def test_a_run_label_has_the_worst_and_median_line_not_the_last(client):
    run = client.get(API + "/runs", params={"limit": 1}).json()["runs"][0]
    s = run["summary"]
    assert s["e_max_worst_pct"] == pytest.approx(7.22)
    assert s["e_max_median_pct"] == pytest.approx(DESIGNED_MEDIAN)
    assert s["e_max_last_line_pct"] == pytest.approx(0.70)
    assert s["mode"] == run["controller"]["mode"] and s["scan_rate_hz"] == 150.0
    assert run["metrics"]["frame_e_max_lines"] == PIXELS
    # the export's metadata says the frame's e_max, not the last line's
    meta = client.get(API + "/image/meta").json()["frame"]
    assert meta["e_max_pct"] == pytest.approx(7.22)
    assert meta["e_max_median_pct"] == pytest.approx(DESIGNED_MEDIAN)
    assert meta["e_max_last_line_pct"] == pytest.approx(0.70)


def test_worst_and_median_match_the_lines_the_stream_carried(client, backend):
    backend.designed = False
    try:
        with client.websocket_connect(API + "/stream") as ws:
            assert client.post(API + "/scan/start", json={"frames": 1}).status_code == 200
            lines, frame = frame_lines(ws)
            while lines and lines[0]["line"] != 0:  # joined mid-frame: the next one
                lines, frame = frame_lines(ws)
    finally:
        backend.designed = True
    e = [m["metrics"]["e_max_pct"] for m in lines]
    assert len(e) == PIXELS
    run = client.get(API + f"/runs/{frame['run_id']}").json()
    assert run["summary"]["e_max_worst_pct"] == pytest.approx(max(e), rel=1e-9)
    assert run["summary"]["e_max_median_pct"] == pytest.approx(statistics.median(e), rel=1e-9)
    assert run["summary"]["e_max_last_line_pct"] == pytest.approx(e[-1], rel=1e-9)


def test_files_are_named_after_run_and_frame(client):
    run = client.get(API + "/runs", params={"limit": 1}).json()["runs"][0]
    stem = f"run-{run['id']}-frame-{run['frame_id']}"
    for path in ("/image", f"/runs/{run['id']}/image"):
        for fmt in ("png", "gsf", "npy"):
            r = client.get(API + path, params={"format": fmt})
            assert r.status_code == 200
            assert r.headers["content-disposition"] == f'attachment; filename="{stem}.{fmt}"'
            assert r.headers["x-afm-run-id"] == str(run["id"])
            assert r.headers["x-afm-frame-id"] == str(run["frame_id"])
    r = client.get(API + f"/runs/{run['id']}/export")
    assert r.headers["content-disposition"] == f'attachment; filename="{stem}.zip"'
    assert sorted(_zip(r)) == sorted(f"{stem}.{x}" for x in ("png", "gsf", "npy", "json"))


def test_png_caption_and_metadata_share_the_unit(client):
    png = client.get(API + "/image", params={"format": "png"}).content
    text = Image.open(io.BytesIO(png)).text
    v_per_nm, setpoint = float(text["deflection_v_per_nm"]), float(text["setpoint_nm"])
    assert text["z_units"] == "nm" and text["z_quantity"] == "height"
    # z_min/z_max are the caption's range in nm: h = V / (V/nm) − setpoint (nm)
    assert float(text["z_min"]) == pytest.approx(float(text["z_min_v"]) / v_per_nm - setpoint)
    assert float(text["z_max"]) == pytest.approx(float(text["z_max_v"]) / v_per_nm - setpoint)
    # the raw files stay in V and say so
    _, gsf = read_gsf(client.get(API + "/image", params={"format": "gsf"}).content)
    assert gsf["ZUnits"] == "V" and gsf["z_units"] == "V"


def _same_frame(files: dict[str, bytes], stem: str) -> dict:
    png = Image.open(io.BytesIO(files[f"{stem}.png"])).text
    data, gsf = read_gsf(files[f"{stem}.gsf"])
    meta = json.loads(files[f"{stem}.json"])
    npy = np.load(io.BytesIO(files[f"{stem}.npy"]))
    assert png["frame_id"] == gsf["frame_id"] == str(meta["frame_id"])
    assert png.get("run_id") == gsf.get("run_id")
    assert np.array_equal(np.nan_to_num(npy), data)  # the same pixels
    return meta


def test_one_export_is_one_frame_snapshot_while_scanning(client):
    assert client.post(API + "/scan/start").status_code == 200  # continuous
    try:
        seen, live_seen = set(), 0
        t0 = time.monotonic()
        while len(seen) < 3:  # exports of 3 different frames while new ones arrive
            assert time.monotonic() - t0 < 60, "frames did not advance"
            r = client.get(API + "/image/export")
            stem = r.headers["content-disposition"].split('"')[1][: -len(".zip")]
            meta = _same_frame(_zip(r), stem)
            assert stem == f"run-{meta['run_id']}-frame-{meta['frame_id']}"
            # the scan session's run goes on adding frames: the exported one by its id
            stored = client.get(API + f"/runs/{meta['run_id']}/frames/{meta['frame_id']}")
            assert stored.json()["frame_id"] == meta["frame_id"]  # the run's own frame
            img = np.load(io.BytesIO(_zip(r)[f"{stem}.npy"]))
            ref = client.get(
                API + f"/runs/{meta['run_id']}/image",
                params={"format": "npy", "frame": meta["frame_id"]},
            )
            assert np.array_equal(img, np.load(io.BytesIO(ref.content)), equal_nan=True)
            seen.add(meta["frame_id"])
            live = client.get(API + "/image/export", params={"source": "live"})
            if live.status_code == 200:
                live_seen += 1
                lstem = live.headers["content-disposition"].split('"')[1][: -len(".zip")]
                lmeta = _same_frame(_zip(live), lstem)
                assert lmeta["run_id"] is None and lmeta["source"] == "live"
                assert lstem == (
                    f"frame-{lmeta['frame_id']}-live-{lmeta['lines_done']}of{PIXELS}"
                    if lmeta["lines_done"]
                    else f"frame-{lmeta['frame_id']}-live"
                )
            time.sleep(0.05)
        assert live_seen >= 1  # the frame in progress was exported too
    finally:
        client.post(API + "/scan/stop")


def test_dashboard_label_search_and_file_names(client):
    """The dashboard's helpers over this API: the label of the designed run says its worst
    line 7.22 % and median 1.35 % (not the last line's 0.70 %), a search finds it in one
    call, and files keep the server's run/frame names."""
    from frontend.client import ApiClient
    from frontend.client_extra import export_frame, find_runs, image_file
    from frontend.panels.image import find_note_html, run_label

    api = ApiClient("http://testserver", http=client)
    first = client.get(API + "/runs", params={"limit": 1000}).json()["runs"][-1]
    assert first["summary"]["e_max_worst_pct"] == pytest.approx(7.22)
    page = find_runs(api, f"#{first['id']}")
    assert [r["id"] for r in page["runs"]] == [first["id"]]
    label = run_label(page["runs"][0])
    assert f"#{first['id']} · " in label and f"· {first['controller']['mode']} ·" in label
    assert "150 Hz" in label and "worst 7.22 %" in label and "median 1.35 %" in label
    assert "0.70" not in label
    note = find_note_html("#1", page)
    assert f"data-ids='{first['id']}'" in note and "data-matched='1'" in note
    stem = f"run-{first['id']}-frame-{first['frame_id']}"
    assert image_file(api, "gsf", run_id=first["id"])[0] == f"{stem}.gsf"
    name, blob = export_frame(api, run_id=first["id"])
    assert name == f"{stem}.zip" and zipfile.is_zipfile(io.BytesIO(blob))


def test_frame_e_max_skips_missing_and_non_finite_lines():
    from server.scanner.service import frame_e_max

    # NumPy scalars count; None, NaN and a bool do not: worst 2.0, median of 1.5, 2.0, 0.5
    got = frame_e_max([np.float32(1.5), 2.0, None, float("nan"), True, np.float64(0.5)])
    assert got == {"frame_e_max_median_pct": 1.5, "frame_e_max_lines": 3, "frame_e_max_pct": 2.0}
    assert frame_e_max([]) == frame_e_max([None, float("inf")]) == {}


def test_a_pick_follows_the_run_when_its_label_changes():
    """A scanning session's label changes with each frame (its worst and median e_max); the
    Run A/B picks follow the run's id, and a pick sent with the old label text still names
    the run (CI stop 17: Compare found no run after a frame relabelled the session)."""
    import contextlib

    from frontend.panels.image import ImagePanel, label_run_id, run_label

    def run(i, worst):
        return {
            "id": i,
            "summary": {
                "mode": "inv",
                "scan_rate_hz": 90.0,
                "scan_size_um": 2.4,
                "e_max_worst_pct": worst,
                "e_max_median_pct": worst / 2,
            },
        }

    p = object.__new__(ImagePanel)
    p._found, p._older, p._total, p._next_before = [], [], None, None
    p.run_a = SimpleNamespace(options=(), value="—")
    p.run_b = SimpleNamespace(options=(), value="—")
    p.older_btn, p.runs_note = SimpleNamespace(disabled=True), SimpleNamespace(content="")
    p.server = SimpleNamespace(atomic=contextlib.nullcontext)
    p._set_runs([run(7, 1.2), run(6, 9.0), run(5, 3.0)])
    p.run_a.value, p.run_b.value = run_label(run(5, 3.0)), run_label(run(7, 1.2))
    stale_b = p.run_b.value
    p._set_runs([run(8, 1.0), run(7, 1.4), run(6, 9.0), run(5, 3.0)])  # run 7 relabelled
    assert p.run_b.value == run_label(run(7, 1.4)) and p.run_b.value != stale_b
    assert p.run_a.value == run_label(run(5, 3.0))
    assert p._run_for(stale_b)["id"] == 7  # the browser's stale text still names run 7
    assert label_run_id("#12 · inv · 90 Hz") == 12
    assert label_run_id("—") is None and label_run_id("#x ·") is None
    assert p._run_for("—") is None


def test_an_export_names_its_own_frame_when_the_run_stored_a_newer_one(client):
    """The race a CI clone hit: GET /image/export read the scanner's latest frame (F), the
    scan then stored F + 1 in the same run, and the metadata (file name, PNG and .gsf
    text) came from the run's record, so it named F + 1 over F's pixels. Replayed here
    without timing: the scanner's latest frame is set back to an older frame of its run."""
    assert client.post(API + "/scan/start", json={"frames": 2}).status_code == 200
    scanner = client.app.state.scanner
    t0 = time.monotonic()
    while scanner.state != "idle" or scanner.latest_frame is None:  # ≤ 30 s
        assert time.monotonic() - t0 < 30, "two frames not scanned"
        time.sleep(0.02)
    newest = scanner.latest_frame
    run_id = newest["run_id"]
    frames = client.get(API + f"/runs/{run_id}/frames").json()["frames"]
    older = min(f["frame_id"] for f in frames)
    assert older < newest["frame_id"]  # the session's run holds both frames
    img = client.get(
        API + f"/runs/{run_id}/image", params={"format": "npy", "frame": older}
    ).content
    record = client.get(API + f"/runs/{run_id}/frames/{older}").json()
    scanner.latest_frame = {**newest, "image": np.load(io.BytesIO(img)), "frame_id": older}
    try:
        r = client.get(API + "/image/export")
    finally:
        scanner.latest_frame = newest
    stem = r.headers["content-disposition"].split('"')[1][: -len(".zip")]
    assert stem == f"run-{run_id}-frame-{older}"  # was run-R-frame-(F + 1)
    meta = _same_frame(_zip(r), stem)
    assert meta["frame_id"] == older
    # F's record describes it (here both frames have the designed figures)
    assert meta["e_max_pct"] == record["metrics"]["frame_e_max_pct"]
    assert meta["e_max_last_line_pct"] == record["metrics"]["e_max_pct"]
    assert meta["controller"] == record["controller"]
