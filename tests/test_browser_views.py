"""End-to-end (issue 12 items 6-9): the 3-D view and the image from the start, runs paging,
naming, pinning and export, /docs offline, the first-run guide and the example FRF.

One API + dashboard (fresh data dir) and one Chromium for the module (frontend.testing);
screenshots go to ``test-artifacts/views-*.png``. Skips without Chromium unless CI is set.
"""

from __future__ import annotations

import io
import time

import httpx
import numpy as np
import pytest

from frontend.testing import ARTIFACTS_DIR, download, open_tab, text_box
from tests.helpers import put_scan

pytestmark = pytest.mark.browser

ARTIFACTS = ARTIFACTS_DIR
STACK_SPEED_FACTOR = 8.0  # the stack fixture (tests/conftest.py)


def _shot(page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS / f"views-{name}.png"), full_page=True)


def _warm_fraction(png: bytes) -> float:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return float(((a[..., 0] > 120) & (a[..., 0] > a[..., 2] + 40)).mean())  # afmhot pixels


def _pick(page, label: str, option_text: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option").filter(has_text=option_text).first.click()


def test_first_run_guide_points_at_the_model(page):
    guide = page.locator("#afm-guide")
    guide.wait_for(state="visible")
    text = guide.inner_text()
    for step in ("1 Model", "2 Feedback", "3 Feedforward", "4 Scan"):
        assert step in text
    # a fresh server: the paper's model is active, nothing scanned yet → start at step 1
    assert guide.get_attribute("data-next") == "model"
    assert page.locator("#afm-guide [data-step=scan]").get_attribute("data-done") == "0"


def test_3d_view_and_image_show_the_sample_before_any_scan(page, stack):
    assert httpx.get(stack.api("/runs"), timeout=10).json()["total"] == 0
    meta = httpx.get(stack.api("/image/meta"), timeout=10).json()
    assert meta["imaging"]["height_known"] and meta["imaging"]["deflection_v_per_nm"] == 0.02
    open_tab(page, "Image")
    page.get_by_text("Showing a preview of the sample", exact=False).wait_for(timeout=60_000)
    page.wait_for_timeout(2500)  # the mesh reaches the scene, SwiftShader draws it
    canvas = page.locator("canvas").first
    warm = _warm_fraction(canvas.screenshot())
    assert warm > 0.01, f"3-D view shows no colour-mapped surface ({warm:.4f})"
    img = page.get_by_text("Live image", exact=True).locator("xpath=following-sibling::div//img")
    assert _warm_fraction(img.screenshot()) > 0.02
    _shot(page, "01-sample-preview-3d")


def test_try_the_example_frf_refusal_names_the_next_step(page, stack):
    open_tab(page, "Model")
    # a given order (9/9, as the Auto-tune panel's example): with "Choose the order" ticked
    # each click runs order selection (~12 s a fit), which nothing here asserts on (that
    # path in the browser: test_browser_one_fit; its choice: tests/test_one_fit.py)
    page.get_by_label("Choose the order", exact=True).uncheck()
    for label, value in (("Poles (count)", "9"), ("Zeros (count)", "9")):
        box = text_box(page, label)
        box.fill(value)
        box.press("Tab")
    page.get_by_label("Make active", exact=True).check()
    page.get_by_role("button", name="Try the example FRF").click()
    status = page.get_by_text("Fit failed (409)", exact=False)
    status.wait_for(timeout=90_000)
    text = status.locator("xpath=..").inner_text()  # the bold title and the message
    assert "Next step:" in text, text  # the server's hint for the active controller on it
    assert httpx.get(stack.api("/model"), timeout=10).json()["source"] == "paper"
    _shot(page, "02-example-frf-refused-with-hint")
    page.get_by_label("Make active", exact=True).uncheck()
    page.get_by_role("button", name="Try the example FRF").click()
    page.get_by_text("Fit done", exact=False).wait_for(timeout=90_000)
    body = page.inner_text("body")
    assert "fit:cubespec" in body and "G_mea (measured)" in body
    _shot(page, "03-example-frf-fitted")


def test_runs_paging_name_pin_and_export(page, stack):
    put_scan(stack, 100.0, pixels=32, seed=0)
    deadline = time.monotonic() + 60
    for n in range(1, 13):  # 12 scan sessions of one frame: 12 runs
        r = httpx.post(stack.api("/scan/start"), json={"frames": 1}, timeout=20)
        assert r.status_code == 200, r.text
        while httpx.get(stack.api("/runs"), timeout=10).json()["total"] < n or (
            httpx.get(stack.api("/scan"), timeout=10).json()["state"] != "idle"
        ):  # bounded: 60 s in all
            assert time.monotonic() < deadline, f"{n} sessions not stored in 60 s"
            time.sleep(0.1)
    ids = [x["id"] for x in httpx.get(stack.api("/runs?limit=20"), timeout=10).json()["runs"]]
    open_tab(page, "Runs")
    page.get_by_role("button", name="Reload runs").click()
    table = page.locator("#afm-runs")
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-runs'); return e && +e.dataset.total >= 12; }"
    )
    assert table.get_attribute("data-ids") == ",".join(str(i) for i in ids[:10])
    assert "runs 1–10 of 12" in table.inner_text()
    page.get_by_role("button", name="Older runs").click()
    page.wait_for_function("() => document.getElementById('afm-runs').dataset.first === '11'")
    assert table.get_attribute("data-ids") == ",".join(str(i) for i in ids[10:12])
    target = ids[11]  # the oldest run, only reachable on page 2
    _pick(page, "Run", f"#{target} ")
    # viser's text input has no id for its <label>: the input in the label's row
    name_box = page.locator(
        "xpath=//label[normalize-space()='Name']/ancestor::*[.//input][1]//input"
    ).first
    name_box.fill("first light")
    page.get_by_label("Pinned", exact=True).check()
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Save name and pin").click()
    page.get_by_text(f"Run #{target} saved", exact=False).wait_for()
    run = httpx.get(stack.api(f"/runs/{target}"), timeout=10).json()
    assert run["name"] == "first light" and run["pinned"] is True
    assert "first light" in table.inner_text()
    _shot(page, "04-runs-page-2-named-pinned")
    dl = download(page, page.get_by_role("button", name="Run image (PNG)").click, stack=stack)
    from PIL import Image

    pic = Image.open(dl.path())
    assert pic.text["run_id"] == str(target) and pic.text["mode"] == run["controller"]["mode"]
    assert float(pic.text["scan_rate_hz"]) == 100.0 and "controller" in pic.text
    assert pic.size[0] == 256  # 32 px × 8
    pic.convert("RGB").save(ARTIFACTS / "views-05-exported-run.png")
    page.get_by_role("button", name="Newer runs").click()
    page.wait_for_function("() => document.getElementById('afm-runs').dataset.first === '1'")


def test_3d_view_after_a_scan_shows_the_frame_in_nm(page, stack):
    open_tab(page, "Image")
    page.wait_for_function("() => /Frame \\d+: \\d+ of \\d+ lines/.test(document.body.innerText)")
    page.wait_for_timeout(5000)  # the surface refreshes every 4 s
    assert _warm_fraction(page.locator("canvas").first.screenshot()) > 0.01
    _shot(page, "06-frame-3d-nm")
    assert page.get_by_label("z-scale", exact=True).input_value().startswith("height (nm)")


def test_docs_render_with_other_hosts_blocked(browser, stack):
    ctx = browser.new_context()
    blocked: list[str] = []

    def route(r):
        host = r.request.url.split("/")[2].split(":")[0]
        if host in ("127.0.0.1", "localhost"):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    pg = ctx.new_page()
    try:
        pg.goto(f"{stack.api_url}/docs")
        pg.locator(".opblock").first.wait_for(timeout=30_000)
        assert pg.locator(".opblock").count() > 20
        assert "AFMTune API" in pg.inner_text("body")
        pg.screenshot(path=str(ARTIFACTS / "views-07-docs-offline.png"))
        assert blocked == [], blocked  # Swagger UI asks no other host for anything
        pg.goto(f"{stack.api_url}/redoc")
        pg.locator("h1", has_text="AFMTune API").first.wait_for(timeout=30_000)
        pg.get_by_text("The latest completed frame", exact=False).first.wait_for(
            state="attached"
        )  # the operation list (the side menu's entry)
        pg.screenshot(path=str(ARTIFACTS / "views-08-redoc-offline.png"))
        # ReDoc's bundle always links its attribution logo from its CDN; blocked, the
        # image hides itself (onError) and the page is complete
        assert set(blocked) <= {"https://cdn.redoc.ly/redoc/logo-mini.svg"}, blocked
    finally:
        ctx.close()
