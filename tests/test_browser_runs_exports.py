"""In Chromium (issue 19 items 4-5): run #1 of 230 stored runs is found in one step from
the Image section's "Find run" box, and an export made while the scanner runs holds a PNG
and a .gsf that carry the same run and frame id (both files' metadata read back here).

The store is seeded through server/store.py before the API starts (230 runs, run #1 with a
designed e_max record: worst line 7.22 %, median 1.35 %, last line 0.70 %, as run #390 of
the issue), so the expected label is known without the dashboard. Screenshots:
``test-artifacts/runs-exports-*.png``.
"""

from __future__ import annotations

import io
import json
import re
import time
import zipfile

import httpx
import numpy as np
import pytest
from PIL import Image

from frontend.testing import (
    ARTIFACTS_DIR,
    chromium,
    download,
    open_dashboard,
    open_tab,
    require_browser,
    start_stack,
    text_box,
)
from server.gsf import read_gsf
from tests.helpers import put_scan, screenshot

pytestmark = pytest.mark.browser

N_RUNS = 230
DB_NAME = "afmtune.sqlite3"  # server.settings.ServerSettings.db_path
RUN1 = {"e_max_pct": 0.70, "frame_e_max_pct": 7.22, "frame_e_max_median_pct": 1.35}


def _seed(data_dir) -> None:
    from server.store import Store

    store = Store(data_dir / DB_NAME)
    y, x = np.mgrid[0:32, 0:32]
    for i in range(1, N_RUNS + 1):
        img = (np.sin(x / (2 + i % 5)) * np.cos(y / 3.0) * 0.02).astype(np.float32)
        metrics = RUN1 if i == 1 else {"e_max_pct": 1.0, "frame_e_max_pct": 2.0}
        store.add_run(
            frame_id=i,
            controller={"mode": "inv" if i == 1 else "dc", "kc": 0.5},
            scan={"scan_rate_hz": 150.0 if i == 1 else 30.0, "scan_size_um": 2.4, "pixels": 32},
            metrics=metrics,
            image=img,
            info={"backend": "seeded"},
        )
    store.close()


@pytest.fixture(scope="module")
def stack():
    require_browser()
    ARTIFACTS_DIR.mkdir(exist_ok=True)
    s = start_stack(speed_factor=8.0, log_dir=ARTIFACTS_DIR / "logs", prepare=_seed)
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def page(stack):
    with chromium() as browser:
        pg = open_dashboard(browser, stack.ui_url)
        yield pg
        pg.close()


def test_run_1_of_230_is_found_in_one_step(page, stack):
    assert httpx.get(stack.api("/runs"), timeout=10).json()["total"] == N_RUNS
    open_tab(page, "Image")
    run_a = page.get_by_label("Run A", exact=True)
    page.get_by_text(f"of {N_RUNS}", exact=False).first.wait_for()  # "50 runs listed of 230"
    assert not run_a.input_value().startswith("#1 ")  # not listed before the search
    # the last stored frame, shown before any scan, in the unit its metadata gives (V: the
    # "seeded" scanner recorded it, not the twin whose V/nm the dashboard knows)
    assert httpx.get(stack.api("/image/meta"), timeout=10).json()["frame"]["height_known"] is False
    page.get_by_text(f"Showing the last stored frame (run #{N_RUNS})", exact=False).wait_for()
    page.wait_for_timeout(500)  # the still's image reaches the page
    screenshot(page, "runs-exports-00-still-in-volts", full_page=False)
    box = text_box(page, "Find run")
    box.fill("#1")
    page.wait_for_timeout(300)  # viser sends the text to the dashboard
    page.get_by_role("button", name="Find", exact=True).click()  # the one step
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-run-find'); "
        "return !!e && e.dataset.ids === '1'; }"
    )
    assert page.locator("#afm-run-find").get_attribute("data-matched") == "1"
    page.wait_for_function(
        "() => !!document.querySelector('#afm-compare[data-found=\"1\"]')"
    )  # its image is shown
    # its preview in the unit the server's metadata of that run gives: another scanner
    # ("seeded") recorded it, so its deflection in V, not the twin's nm
    png = httpx.get(stack.api("/runs/1/image?format=png"), timeout=10).content
    assert Image.open(io.BytesIO(png)).text["z_units"] == "V"
    z_label = page.locator("#afm-compare").get_attribute("data-z-label")
    assert z_label == "deflection (V)"
    label = run_a.input_value()
    # from the seeded record, not from the dashboard: id, mode, rate, worst and median line
    assert label == "#1 · inv · 150 Hz · 2.4 µm · e_max worst 7.22 % · median 1.35 %"
    assert "0.70" not in label
    assert "1 run matches “#1”" in page.locator("#afm-run-find").inner_text()
    # the search box, Run A and the found run's image in one view
    page.get_by_role("button", name="Export run A (.zip)").scroll_into_view_if_needed()
    screenshot(page, "runs-exports-01-run-1-found", full_page=False)


def _stem(name: str) -> tuple[str, str]:
    m = re.fullmatch(r"(run-(\d+)-frame-(\d+))\.zip", name)
    assert m, name
    return m.group(2), m.group(3)


def test_an_export_while_scanning_is_one_frame(page, stack):
    put_scan(stack, 150.0, pixels=32, seed=1)
    assert httpx.post(stack.api("/scan/start"), timeout=20).status_code == 200  # continuous
    try:
        deadline = time.monotonic() + 30
        while httpx.get(stack.api("/runs"), timeout=10).json()["total"] < N_RUNS + 1:
            assert time.monotonic() < deadline, "no new frames in 30 s"
            time.sleep(0.2)
        dl = download(
            page,
            page.get_by_role("button", name="Export the latest frame (.zip)").click,
            stack=stack,
        )
        name = dl.suggested_filename
        run_id, frame_id = _stem(name)
        with zipfile.ZipFile(dl.path()) as zf:
            files = {n: zf.read(n) for n in zf.namelist()}
        stem = name[: -len(".zip")]
        assert sorted(files) == sorted(f"{stem}.{x}" for x in ("gsf", "json", "npy", "png"))
        png = Image.open(io.BytesIO(files[f"{stem}.png"]))
        data, gsf = read_gsf(files[f"{stem}.gsf"])
        meta = json.loads(files[f"{stem}.json"])
        # the same frame in both files' metadata, and the one the file is named after
        assert png.text["frame_id"] == gsf["frame_id"] == frame_id == str(meta["frame_id"])
        assert png.text["run_id"] == gsf["run_id"] == run_id == str(meta["run_id"])
        assert png.text["z_units"] == "nm" and gsf["ZUnits"] == "V"  # each its own data
        # …and it is that stored frame of the scan session's run (the session goes on
        # adding frames, so the frame is asked for by its id)
        run = httpx.get(stack.api(f"/runs/{run_id}"), timeout=10).json()
        assert int(run_id) > N_RUNS and run["frames"] >= 1
        rec = httpx.get(stack.api(f"/runs/{run_id}/frames/{frame_id}"), timeout=10).json()
        assert str(rec["frame_id"]) == frame_id and rec["run_id"] == int(run_id)
        stored = httpx.get(
            stack.api(f"/runs/{run_id}/image?format=npy&frame={frame_id}"), timeout=10
        ).content
        assert np.array_equal(np.nan_to_num(np.load(io.BytesIO(stored))), data)
        png.convert("RGB").save(ARTIFACTS_DIR / "runs-exports-03-exported-png.png")
        page.get_by_text(f"Exported {name}", exact=False).wait_for()
        screenshot(page, "runs-exports-02-exported-while-scanning", full_page=False)
        # Paper & export: the single files are named after their run and frame too
        open_tab(page, "Paper & export")
        dl2 = download(
            page, page.get_by_role("button", name="Image (PNG)", exact=True).click, stack=stack
        )
        m = re.fullmatch(r"run-(\d+)-frame-(\d+)\.png", dl2.suggested_filename)
        assert m, dl2.suggested_filename
        pic = Image.open(dl2.path())
        assert (pic.text["run_id"], pic.text["frame_id"]) == m.groups()
        dl3 = download(
            page,
            page.get_by_role("button", name="Image: PNG + .gsf + metadata (.zip)").click,
            stack=stack,
        )
        run3, frame3 = _stem(dl3.suggested_filename)
        with zipfile.ZipFile(dl3.path()) as zf:
            stem3 = dl3.suggested_filename[: -len(".zip")]
            png3 = Image.open(io.BytesIO(zf.read(f"{stem3}.png")))
            gsf3 = read_gsf(zf.read(f"{stem3}.gsf"))[1]
        assert png3.text["frame_id"] == gsf3["frame_id"] == frame3
        assert png3.text["run_id"] == gsf3["run_id"] == run3
    finally:
        httpx.post(stack.api("/scan/stop"), timeout=20)
