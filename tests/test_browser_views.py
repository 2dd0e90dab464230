"""End-to-end (issue 12 items 6-9): the 3-D view and the image from the start, runs paging,
naming, pinning and export, /docs offline, the first-run guide and the example FRF; the
Model panel's fit progress, Cancel and notes (issue 18 item 7, once
test_browser_one_fit.py) and "Rehearse on a twin of this model" (issue 18 item 1, once
test_browser_twin.py), which share this module's stack instead of starting two more.

One API + dashboard (fresh data dir) and one Chromium for the module (frontend.testing);
screenshots go to ``test-artifacts/views-*.png``, ``one_fit_*.png`` and ``twin-*.png``.
Skips without Chromium unless CI is set.
"""

from __future__ import annotations

import io
import time

import httpx
import numpy as np
import pytest
from playwright.sync_api import expect

from frontend.testing import ARTIFACTS_DIR, download, open_tab, text_box
from tests.helpers import put_scan, screenshot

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
    # the mesh reaches the scene and SwiftShader draws it: look until it shows (was a fixed
    # 2.5 s wait, then one look), at most 20 s
    canvas = page.locator("canvas").first
    deadline = time.monotonic() + 20.0
    while (warm := _warm_fraction(canvas.screenshot())) <= 0.01 and time.monotonic() < deadline:
        page.wait_for_timeout(250)
    assert warm > 0.01, f"3-D view shows no colour-mapped surface ({warm:.4f})"
    img = page.get_by_text("Live image", exact=True).locator("xpath=following-sibling::div//img")
    assert _warm_fraction(img.screenshot()) > 0.02
    _shot(page, "01-sample-preview-3d")


# --- the Model panel's fit: progress, Cancel, notes (was test_browser_one_fit.py) ---------

ONE_FIT_PAGE_HEIGHT_PX = 1600  # the progress box and the notes on one screen


def _data(page, elem_id: str) -> dict | None:
    return page.evaluate(
        "(id) => { const e = document.getElementById(id); if (!e) return null;"
        " return {...e.dataset, text: e.innerText}; }",
        elem_id,
    )


def _wait(page, js: str, timeout_ms: float = 240_000) -> None:
    page.wait_for_function(js, timeout=timeout_ms)  # liveness bound: a loaded 2-core box


@pytest.mark.slow
def test_fit_progress_cancel_and_notes_in_the_browser(page, stack):
    """Before the example-FRF test below: its notes and status must come from this test's
    fit, not from an earlier one (the Model panel's state is the server's)."""
    page.set_viewport_size({"width": 1400, "height": ONE_FIT_PAGE_HEIGHT_PX})
    try:
        _fit_progress_cancel_and_notes(page, stack)
    finally:
        page.set_viewport_size({"width": 1400, "height": 900})  # the module's page


def _fit_progress_cancel_and_notes(page, stack) -> None:
    before = httpx.get(stack.api("/model"), timeout=10).json()
    open_tab(page, "Model")
    page.get_by_label("Choose the order", exact=True).check()  # shared state: as at start
    page.get_by_role("button", name="Try the example FRF", exact=True).click()
    _wait(
        page,
        "() => { const e = document.getElementById('afm-fit-progress');"
        " return e && e.dataset.stage === 'select' && Number(e.dataset.done) > 0; }",
    )
    running = _data(page, "afm-fit-progress")
    assert running["state"] == "running" and running["total"] == "188"
    assert "Fitting: select" in running["text"]
    screenshot(page, "one_fit_progress")
    page.get_by_role("button", name="Cancel fit", exact=True).click()
    _wait(page, "() => document.getElementById('afm-fit-progress').dataset.state === 'cancelled'")
    assert httpx.get(stack.api("/model"), timeout=10).json()["profile"] == before["profile"]
    assert "cancelled; the active model is unchanged" in page.inner_text("body")

    # a given order: untick "Choose the order", 9 poles / 9 zeros
    page.get_by_label("Choose the order", exact=True).uncheck()
    for label, value in (("Poles (count)", "9"), ("Zeros (count)", "9")):
        box = text_box(page, label)
        box.fill(value)
        box.press("Tab")
    page.get_by_role("button", name="Try the example FRF", exact=True).click()
    # a new job has started (the box left 'cancelled'), then it ends: done, or say why not
    _wait(
        page,
        "() => document.getElementById('afm-fit-progress').dataset.state !== 'cancelled'"
        " || document.body.innerText.includes('Fit failed')",
    )
    _wait(
        page,
        "() => ['done', 'failed', 'cancelled']"
        ".includes(document.getElementById('afm-fit-progress').dataset.state)",
    )
    ended = _data(page, "afm-fit-progress")
    assert ended["state"] == "done", (ended, page.inner_text("body")[:3000])
    _wait(
        page,
        "() => { const e = document.getElementById('afm-fit-notes');"
        " return e && e.dataset.used === '800'; }",
        30_000,
    )
    notes = _data(page, "afm-fit-notes")
    assert notes["given"] == "3200" and notes["polarity"] == "-1"
    assert "fitted on 800 of 3200 points given" in notes["text"]
    assert "polarity: negative" in notes["text"]
    page.locator("#afm-fit-notes").scroll_into_view_if_needed()
    screenshot(page, "one_fit_notes")
    # the panel's state is the server's, shared with the tests that follow: as at start
    page.get_by_label("Choose the order", exact=True).check()


def test_try_the_example_frf_refusal_names_the_next_step(page, stack):
    open_tab(page, "Model")
    # a given order (9/9, as the Auto-tune panel's example): with "Choose the order" ticked
    # each click runs order selection (~12 s a fit), which nothing here asserts on (that
    # path in the browser: test_fit_progress_cancel_and_notes_in_the_browser; its choice:
    # tests/test_one_fit.py)
    # while the order is chosen the counts are not used, so they cannot be edited; unticked,
    # they can (a user once typed 4/2 with the box ticked and got order selection)
    for label in ("Poles (count)", "Zeros (count)"):
        expect(text_box(page, label)).to_be_disabled()
    page.get_by_label("Choose the order", exact=True).uncheck()
    for label, value in (("Poles (count)", "9"), ("Zeros (count)", "9")):
        box = text_box(page, label)
        expect(box).to_be_enabled()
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


# --- "Rehearse on a twin of this model" (was test_browser_twin.py) ------------------------

TRUTH_JS = (
    "([given, truth]) => { const e = document.getElementById('afm-twin-truth');"
    " return !!e && e.dataset.given === given && e.dataset.truth === truth; }"
)


def _show_readout(page) -> None:
    page.evaluate("() => document.getElementById('afm-twin-truth').scrollIntoView()")
    page.wait_for_timeout(800)


def test_rehearse_on_a_twin_of_the_active_model_and_back(stack, page):
    default = httpx.get(stack.api("/twin"), timeout=10).json()
    assert default["in_process"] and default["plant"] is None
    paper = httpx.get(stack.api("/model"), timeout=10).json()["profile"]
    lab = {**paper, "name": "lab-scanner"}
    lab["g_sensor"] = {**paper["g_sensor"], "gain": 0.9 * paper["g_sensor"]["gain"]}
    r = httpx.put(stack.api("/model"), json=lab, timeout=20)
    assert r.status_code == 200, r.text
    try:
        open_tab(page, "Scan")
        page.wait_for_function(TRUTH_JS, arg=["0", "nominal with the linear mismatch"])
        _show_readout(page)
        before = page.locator("#afm-twin-truth").inner_text()
        assert "default: nominal with the linear mismatch" in before
        assert "5.178 µm/V" in before
        screenshot(page, "twin-01-default")

        page.get_by_role("button", name="Rehearse on a twin of this model").click()
        page.wait_for_function(TRUTH_JS, arg=["1", "lab-scanner"], timeout=30_000)
        twin = httpx.get(stack.api("/twin"), timeout=10).json()
        assert twin["plant"]["name"] == "lab-scanner"
        assert twin["plant"]["g_sensor"] == lab["g_sensor"]
        dc = twin["truth"]["dc_gain_um_per_v"]
        assert dc == pytest.approx(0.9 * default["truth"]["dc_gain_um_per_v"], rel=1e-9)
        _show_readout(page)
        text = page.locator("#afm-twin-truth").inner_text()
        assert "lab-scanner" in text and f"{dc:.4g} µm/V" in text and "default" not in text
        assert "The next scan calibrates the DC gain on this plant." in text
        screenshot(page, "twin-02-rehearse")

        page.get_by_role("button", name="Back to the default twin").click()
        page.wait_for_function(TRUTH_JS, arg=["0", "nominal with the linear mismatch"])
        assert httpx.get(stack.api("/twin"), timeout=10).json()["plant"] is None
    finally:
        httpx.delete(stack.api("/twin/plant"), timeout=20)
        httpx.post(stack.api("/model/reset"), timeout=20)
