"""End-to-end: the dashboard in a real headless Chromium against the real server.

One API (``afmtune serve --no-ui``, temp data dir, speed ×4) and one dashboard
(``afmtune ui``) run as subprocesses on free ports for the whole module. The tests load
the page, change K_C and watch the margin readout change, set an unstable K_C and see the
server's 409 warning, start a scan and see image rows appear, check that two browsers and
a REST client stay in sync, and save screenshots to ``test-artifacts/``.

Without /usr/bin/chromium they skip with the install command — unless ``CI`` is set, where
a missing browser is a failure.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import httpx
import numpy as np
import pytest

from frontend.testing import (
    download,
    open_dashboard,
    open_tab,
    section_button,
    slider_root,
    text_box,
)
from tests.helpers import fit_example_frf_in_the_page, screenshot

pytestmark = pytest.mark.browser

GM_RE = re.compile(r"Gain margin\s+(-?[\d.]+) dB")


def _readout(page) -> dict:
    return page.evaluate(
        "() => { const e = document.getElementById('afm-readout');"
        " return {kc: e.dataset.kc, gm: e.dataset.gm, text: e.innerText}; }"
    )


def _gain_margin(page) -> float:
    m = GM_RE.search(_readout(page)["text"])
    assert m, _readout(page)["text"]
    return float(m.group(1))


def _set_kc(page, value: str) -> None:
    box = text_box(page, "K_C (V/V)")  # a text box: "1e-2" is a number, "-1" is invalid
    box.fill(value)
    box.press("Tab")
    page.wait_for_function(
        "(v) => document.getElementById('afm-readout').dataset.kc === v", arg=value
    )


def _controller(stack) -> dict:
    return httpx.get(stack.api("/controller"), timeout=10).json()


def test_default_view_shows_kc_and_gain_margin(page):
    body = page.inner_text("body")
    assert "K_C (log₁₀)" in body and "K_C (V/V)" in body
    assert "Gain margin" in body
    assert "stream live" in body.replace("\n", " ")
    for tab in ("Model", "Feedback", "Feedforward", "Scan", "Image", "Paper & export"):
        assert section_button(page, tab).count() == 1
    gm = _gain_margin(page)
    assert 0 < gm < 20  # the paper's loop: 8.62 dB (the model gives ≈ 9.6 dB)
    screenshot(page, "01-default-view")


def test_changing_kc_changes_the_margin_readout(page, stack):
    open_tab(page, "Feedback")
    _set_kc(page, "1")
    gm1 = _gain_margin(page)
    _set_kc(page, "0.5")
    gm05 = _gain_margin(page)
    # halving K_C raises the gain margin by 20·log10(2) = 6.02 dB
    assert gm05 - gm1 == pytest.approx(6.02, abs=0.05)
    assert _controller(stack)["kc"] == pytest.approx(0.5)
    assert "stable, applied" in _readout(page)["text"]
    # the Fig. 4 plots follow: the open-loop chart holds the K_C = 0.5 curve
    page.get_by_text("Fig. 4 — open and closed loop").scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot(page, "02-kc-0.5-fig4-bode")


def test_unstable_gain_shows_the_server_warning(page, stack):
    _set_kc(page, "0.5")
    _set_kc(page, "5")
    warning = page.locator("#afm-warning")
    warning.wait_for(state="visible")
    text = warning.inner_text()
    assert "UNSTABLE — NOT APPLIED" in text
    assert "409" in text and "unstable at K_C = 5" in text
    # the readout keeps the active loop; the refused proposal is a marked second column
    ro = _readout(page)["text"]
    assert "Proposal — refused, NOT applied" in ro
    gm_line = next(line for line in ro.splitlines() if line.startswith("Gain margin"))
    assert float(re.findall(r"(-?[\d.]+) dB", gm_line)[-1]) < 0
    # a refused request never changes the active controller
    assert _controller(stack)["kc"] == pytest.approx(0.5)
    page.wait_for_timeout(300)
    screenshot(page, "03-unstable-warning")
    # back to a stable gain clears the warning
    _set_kc(page, "1")
    warning.wait_for(state="hidden")
    assert _controller(stack)["kc"] == pytest.approx(1.0)


def test_a_slider_drag_ends_on_the_value_where_the_hand_stopped(page, stack):
    """Drags are coalesced (latest wins): the scanner ends up with the final K_C."""
    slider = slider_root(page, "K_C (log₁₀)")
    slider.scroll_into_view_if_needed()
    track = slider.bounding_box()

    # the K_C (log₁₀) slider spans log₁₀ of the server's K_C bounds (GET /limits)
    kc = httpx.get(stack.api("/limits"), timeout=10).json()["controller"]["kc"]
    lo, hi = math.log10(kc["min"]), math.log10(kc["max"])
    thumb = slider.locator("[role=slider]").first
    assert float(thumb.get_attribute("aria-valuemin")) == pytest.approx(lo)
    assert float(thumb.get_attribute("aria-valuemax")) == pytest.approx(hi)

    def x_of(v: float) -> float:
        return track["x"] + (v - lo) / (hi - lo) * track["width"]

    y = track["y"] + track["height"] / 2
    page.mouse.move(x_of(0.0), y)
    page.mouse.down()
    for i in range(1, 41):  # a drag from log₁₀ K_C = 0 down to −0.5 in 40 moves
        page.mouse.move(x_of(-0.5 * i / 40), y)
        page.wait_for_timeout(10)
    page.mouse.up()
    tol = 0.015 + 1.5 * (hi - lo) / track["width"]  # the hand is placed to ±1 pixel
    try:
        page.wait_for_function(
            "(tol) => { const e = document.getElementById('afm-readout');"
            " return e && Math.abs(Math.log10(+e.dataset.kc) + 0.5) < tol; }",
            arg=tol,
        )
    except Exception:
        got = page.evaluate("document.getElementById('afm-readout').dataset.kc")
        raise AssertionError(
            f"K_C after the drag: {got} (wanted 10^-0.5 ± {tol:.3f} dec)"
        ) from None
    # the last coalesced value may still be on its way: wait until the readout settles
    final = None
    for _ in range(20):  # bounded: ≤ 20 × 0.3 s
        now = page.evaluate("document.getElementById('afm-readout').dataset.kc")
        if now == final:
            break
        final = now
        page.wait_for_timeout(300)
    final = float(final)
    assert _controller(stack)["kc"] == pytest.approx(final, rel=1e-6)
    stats = page.evaluate(
        "() => { const d = document.getElementById('afm-readout').dataset;"
        " return {submitted: +d.submitted, sent: +d.sent}; }"
    )
    assert 0 < stats["sent"] <= stats["submitted"]
    _set_kc(page, "1")


def _lines_shown(page) -> int:
    m = re.search(r"Frame \d+: (\d+) of (\d+) lines", page.inner_text("body"))
    return int(m.group(1)) if m else 0


def test_scan_builds_the_image_row_by_row(page, stack):
    open_tab(page, "Scan")
    page.get_by_role("button", name="Start scan").click()
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-scan-state'); return e && e.dataset.state === 'running'; }"
    )
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-metrics'); return e && e.dataset.line !== ''; }"
    )
    assert "e_max (Eq. 14)" in page.inner_text("body")
    page.get_by_text("Tracking error e_x", exact=False).first.scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot(page, "04-scan-traces-metrics")
    open_tab(page, "Image")
    page.wait_for_function(
        "() => /Frame \\d+: [1-9]\\d* of \\d+ lines/.test(document.body.innerText)"
    )
    first = _lines_shown(page)
    page.wait_for_timeout(1500)
    second = _lines_shown(page)
    assert second != first  # rows keep arriving (or a new frame began)
    # the live image in the page has colour-mapped (not blank) rows
    img = page.get_by_text("Live image", exact=True).locator("xpath=following-sibling::div//img")
    png = img.screenshot()
    from PIL import Image

    arr = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    warm = (arr[..., 0] > 120) & (arr[..., 0] > arr[..., 2] + 40)  # afmhot pixels
    assert warm.mean() > 0.02, "no colour-mapped rows in the live image"
    # screenshot mid-frame (the second frame, drawn over the first below the scan line)
    page.wait_for_function(
        "() => { const m = /Frame (\\d+): (\\d+) of (\\d+) lines/.exec(document.body.innerText);"
        " return m && +m[1] >= 2 && +m[2] > 0.3 * m[3] && +m[2] < 0.8 * m[3]; }",
        timeout=60_000,
        polling=100,
    )
    screenshot(page, "05-image-building")
    status = httpx.get(stack.api("/scan"), timeout=10).json()
    assert status["state"] == "running" and status["line"] >= 0


def _wait_run(stack, mode: str, rate: float, after_id: int, timeout: float = 60.0) -> dict:
    import time

    deadline = time.time() + timeout
    while time.time() < deadline:
        runs = httpx.get(stack.api("/runs"), timeout=10).json()["runs"]
        for r in runs:
            if (
                r["id"] > after_id
                and r["controller"]["mode"] == mode
                and r["scan"]["scan_rate_hz"] == rate
                and not r["info"].get("mixed_settings")
            ):
                return r
        time.sleep(0.3)
    raise AssertionError(f"no clean {mode} run at {rate} Hz")


def _restart_scan(stack, mode: str, timeout: float = 30.0) -> None:
    """Start a new scan session once the controller's mode is ``mode`` (the dashboard's
    pick has reached the API)."""
    import time

    deadline = time.time() + timeout
    while httpx.get(stack.api("/controller"), timeout=10).json()["mode"] != mode:
        assert time.time() < deadline, f"the mode did not become {mode}"
        time.sleep(0.1)
    r = httpx.post(stack.api("/scan/start"), timeout=20)
    assert r.status_code == 200, r.text


def _pick(page, label: str, option_prefix: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option").filter(has_text=option_prefix).first.click()


def test_compare_dc_gain_against_inversion_at_90_hz(page, stack):
    runs = httpx.get(stack.api("/runs"), timeout=10).json()["runs"]
    last = max((r["id"] for r in runs), default=0)
    open_tab(page, "Scan")
    slider_id = page.locator("label", has_text="Scan rate (Hz)").get_attribute("for")
    rate_box = page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input[type=text]")
    rate_box.fill("90")
    rate_box.press("Tab")
    # a run is one scan session: one session per mode, each started after the mode is set
    httpx.post(stack.api("/scan/stop"), timeout=20)
    _pick(page, "Mode", "DC-gain")
    _restart_scan(stack, "dc")
    dc = _wait_run(stack, "dc", 90.0, last)
    httpx.post(stack.api("/scan/stop"), timeout=20)
    _pick(page, "Mode", "Feedback + inversion")
    _restart_scan(stack, "inv")
    inv = _wait_run(stack, "inv", 90.0, dc["id"])
    open_tab(page, "Image")
    page.get_by_role("button", name="Refresh runs").click()
    page.wait_for_timeout(500)
    _pick(page, "Run A", f"#{dc['id']} ")
    _pick(page, "Run B", f"#{inv['id']} ")
    page.get_by_role("button", name="Compare", exact=True).click()
    table = page.locator("#afm-compare")
    try:  # two images loaded, rendered and compared: seconds under a loaded CI machine
        table.wait_for(state="visible", timeout=90_000)
    except Exception as exc:  # say what the page showed instead (a notification, a pick)
        raise AssertionError(
            f"no comparison table; Run A/B picked {dc['id']}/{inv['id']}; the page said: "
            f"{page.inner_text('body')[-1500:]!r}"
        ) from exc
    text = table.inner_text()
    assert f"A (#{dc['id']})" in text and f"B (#{inv['id']})" in text
    assert "e_max (Eq. 14)" in text and "Correlation with A" in text
    # the paper's point (Table 1): at 90 Hz the DC-gain error is many times the inversion's
    assert dc["metrics"]["e_max_pct"] > 3 * inv["metrics"]["e_max_pct"]
    page.get_by_text("Compare two runs").scroll_into_view_if_needed()
    page.get_by_text("Distortion figures").scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot(page, "08-compare-dc-vs-inversion-90hz")


def test_two_browsers_and_rest_stay_in_sync(browser, page, stack):
    other = open_dashboard(browser, stack.ui_url)
    try:
        # a change in one browser reaches the other
        _set_kc(page, "0.8")
        other.wait_for_function("() => document.getElementById('afm-readout').dataset.kc === '0.8'")
        assert text_box(other, "K_C (V/V)").input_value() == "0.8"
        # a change through REST reaches both
        ctrl = _controller(stack)
        ctrl["kc"] = 0.6
        r = httpx.put(stack.api("/controller"), json=ctrl, timeout=10)
        assert r.status_code == 200, r.text
        for pg in (page, other):
            pg.wait_for_function(
                "() => document.getElementById('afm-readout').dataset.kc === '0.6'"
            )
            assert text_box(pg, "K_C (V/V)").input_value() == "0.6"
        screenshot(other, "09-second-browser-synced")
    finally:
        other.close()


def test_model_fit_from_an_uploaded_csv(page, stack):
    fit_example_frf_in_the_page(page)
    body = page.inner_text("body")
    assert "Fig. 2 — L(E_mag) (dB)" in body and "G_mea (measured)" in body
    assert "fit:cubespec" in body
    page.get_by_text("Fig. 2 — ∠G").scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot(page, "06-model-fit-fig2")


def test_feedforward_tab_shows_one_period(page, stack):
    open_tab(page, "Feedforward")
    page.get_by_text("Reference over one period").wait_for()
    page.get_by_text("Peak u_ff", exact=False).wait_for()
    page.get_by_text("Feedforward input over one period").scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    screenshot(page, "07-feedforward")


def test_paper_tab_and_exports(page, stack):
    open_tab(page, "Paper & export")
    page.get_by_role("button", name="Reproduce from the model").click()
    page.locator("#afm-report").wait_for(state="visible", timeout=120_000)
    text = page.locator("#afm-report").inner_text()
    assert "Table 1" in text and "§3.1" in text and "-17.05" in text
    dl = download(page, page.get_by_role("button", name="Controller SOS (JSON)").click)
    path = dl.path()
    import json

    doc = json.loads(Path(path).read_text())
    assert doc["format"] == "afmtune-sos/1" and len(doc["sos"]) >= 3
    screenshot(page, "10-paper-and-export")
    httpx.post(stack.api("/scan/stop"), timeout=20)
