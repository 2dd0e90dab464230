"""End-to-end (issue 19, items 1–2): the Scan section's views follow the server's state,
and a refused scan field shows the active value again with the refusal beside it.

Real headless Chromium against the real server at real-time pace. Each test reads what
the browser's charts hold — the uPlot instances viser registers under
``window.__viserTestpoints.uplots`` (their data and scales, i.e. what the dashboard sent)
— and the slider's ARIA state, not only the text; each saves a screenshot under
``test-artifacts/``.
"""

from __future__ import annotations

import httpx
import pytest

from afmcore.scan_rules import line_rate_hz
from frontend.testing import open_dashboard, open_tab, pick_option, slider_root, uplot_chart
from tests.helpers import put_scan, screenshot

pytestmark = pytest.mark.browser

STACK_SPEED_FACTOR = 1.0  # real time (tests/conftest.py builds the stack)
PAGE_HEIGHT_PX = 1600
SAMPLE_RATE_HZ = 100_000.0  # the server's default AFM_SAMPLE_RATE_HZ


def wait_chart(page, prefix: str, title_has: str, timeout_ms: int = 20_000) -> dict:
    """The chart ``prefix`` once its title contains ``title_has`` (the line it draws)."""
    page.wait_for_function(
        "([p, s]) => { const reg = (window.__viserTestpoints || {}).uplots || {};"
        " return Object.values(reg).some((r) => { const t = r.chart.root.querySelector('.u-title');"
        " return t && t.textContent.startsWith(p) && t.textContent.includes(s); }); }",
        arg=[prefix, title_has],
        timeout=timeout_ms,
    )
    page.wait_for_timeout(300)  # a few lines more: the chart holds a settled line
    return uplot_chart(page, prefix)


def check_trace_axes(c: dict, rate_hz: float, size_um: float, *, position: bool) -> None:
    """The chart's time axis is the whole line (0 … 1/rate), its data fill it, and (the
    position plot) its y axis spans the scan and holds the data. The line period is the
    one the scanner runs: a whole number of samples at 100 kHz (afmcore.scan_rules)."""
    period_ms = 1e3 / line_rate_hz(SAMPLE_RATE_HZ, rate_hz)
    assert c["x"][0] == pytest.approx(0.0, abs=1e-9)
    assert c["x"][1] == pytest.approx(period_ms, rel=1e-6)
    lo, hi = c["xs"]
    assert lo == pytest.approx(0.0, abs=1e-9)
    assert period_ms * 0.97 < hi <= period_ms  # samples over the whole line period
    for ext in c["ext"]:
        assert ext[0] >= c["y"][0] and ext[1] <= c["y"][1]  # every curve inside the y axis
    if position:
        assert c["y"] == pytest.approx([-0.6 * size_um, 0.6 * size_um], rel=1e-6)
        x_opt = c["ext"][1]  # x_opt spans most of the scan: the line is on the plot
        assert x_opt[1] - x_opt[0] > 0.5 * size_um
    else:
        assert c["y"][1] > c["y"][0]


def _stop(stack) -> None:
    r = httpx.post(stack.api("/scan/stop"), timeout=20)
    assert r.status_code in (200, 409)


def test_mode_and_rate_change_mid_scan_redraw_the_traces(stack, browser, page):
    put_scan(stack, 100.0, pixels=64, seed=1)
    r = httpx.patch(stack.api("/controller"), json={"mode": "inv"}, params={"bode": "false"})
    assert r.status_code == 200, r.text
    try:
        open_tab(page, "Scan")
        assert httpx.post(stack.api("/scan/start"), timeout=20).status_code == 200
        pos = wait_chart(page, "Position x vs x_opt", "inv, 100 Hz")
        check_trace_axes(pos, 100.0, 2.4, position=True)
        check_trace_axes(
            wait_chart(page, "Tracking error", "inv, 100 Hz"), 100.0, 2.4, position=False
        )

        # a mode change in this browser, mid-scan
        pick_option(page, "Mode", "Feedback (notch + PID)")
        pos = wait_chart(page, "Position x vs x_opt", "fb, 100 Hz")
        check_trace_axes(pos, 100.0, 2.4, position=True)
        screenshot(page, "live-01-mode-fb-100hz")

        # a rate change (from another client: REST), mid-scan: 10 ms → 3.33 ms lines
        r = httpx.patch(stack.api("/scan"), json={"scan_rate_hz": 300.0}, timeout=20)
        assert r.status_code == 200, r.text
        pos = wait_chart(page, "Position x vs x_opt", "fb, 300 Hz")
        check_trace_axes(pos, 300.0, 2.4, position=True)
        err = wait_chart(page, "Tracking error", "fb, 300 Hz")
        check_trace_axes(err, 300.0, 2.4, position=False)
        # a browser opened now shows the same (the section and the views are shared)
        other = open_dashboard(browser, stack.ui_url)
        try:
            check_trace_axes(
                wait_chart(other, "Position x vs x_opt", "fb, 300 Hz"), 300.0, 2.4, position=True
            )
        finally:
            other.close()
        # and the size: the position axis follows it (a new frame)
        r = httpx.patch(stack.api("/scan"), json={"scan_size_um": 5.0}, timeout=20)
        assert r.status_code == 200, r.text
        page.wait_for_function(
            "(p) => { const reg = (window.__viserTestpoints || {}).uplots || {};"
            " return Object.values(reg).some((r) => { const t = r.chart.root.querySelector('.u-title');"
            " return t && t.textContent.startsWith(p) && r.chart.scales.y.max > 2.9"
            " && Math.max(...r.chart.data[2]) > 2.0; }); }",
            arg="Position x vs x_opt",
        )
        page.wait_for_timeout(300)
        check_trace_axes(uplot_chart(page, "Position x vs x_opt"), 300.0, 5.0, position=True)
        page.evaluate("() => document.getElementById('afm-metrics').scrollIntoView()")
        page.wait_for_timeout(800)
        screenshot(page, "live-02-fb-300hz-5um")
    finally:
        _stop(stack)
        put_scan(stack, 100.0, pixels=64, seed=1)


def test_ilc_plot_holds_the_learning_and_marks_a_reseed(stack, page):
    put_scan(stack, 150.0, pixels=64, seed=1)
    r = httpx.patch(stack.api("/controller"), json={"mode": "ilc"}, params={"bode": "false"})
    assert r.status_code == 200, r.text
    try:
        open_tab(page, "Scan")
        assert httpx.post(stack.api("/scan/start"), timeout=20).status_code == 200
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-ilc-state');"
            " return !!e && Number(e.dataset.lines) >= 34; }",
            timeout=30_000,
        )
        page.wait_for_timeout(400)
        c = uplot_chart(page, "Learning (ILC)")
        assert c["series"][1].startswith("e_max")
        xs = sorted(set(c["data"][0]))
        assert len(xs) >= 30  # every line of the learning, not the latest point
        assert xs[0] == 1.0  # from the seed's first line
        hist = httpx.get(stack.api("/controller/ilc"), timeout=10).json()
        seeds = hist["status"]["seeds"]
        served = {h["line"]: h["e_max_pct"] for h in hist["history"]}
        drawn = dict(zip(c["data"][0], c["data"][1], strict=True))
        common = [n for n in served if n in drawn]
        assert len(common) >= 30
        assert all(drawn[n] == pytest.approx(served[n], rel=1e-9) for n in common)
        assert max(c["data"][3]) == 0.0  # no re-seed yet

        # a rate change re-seeds the learner: the plot keeps the first learning and marks it
        r = httpx.patch(stack.api("/scan"), json={"scan_rate_hz": 100.0}, timeout=20)
        assert r.status_code == 200, r.text
        page.wait_for_function(
            "(s) => { const e = document.getElementById('afm-ilc-state');"
            " return !!e && Number(e.dataset.seeds) > s && Number(e.dataset.lines) >= 5; }",
            arg=seeds,
            timeout=30_000,
        )
        page.wait_for_timeout(400)
        c = uplot_chart(page, "Learning (ILC)")
        marker = c["data"][3]
        spikes = [x for x, m in zip(c["data"][0], marker, strict=True) if m > 0]
        assert len(spikes) == 1  # one re-seed, marked once
        at = spikes[0]
        before = [x for x in set(c["data"][0]) if x < at]
        after = [x for x in set(c["data"][0]) if x > at]
        assert len(before) >= 30 and len(after) >= 4  # both learnings on the plot
        page.evaluate("() => document.getElementById('afm-ilc-state').scrollIntoView()")
        page.wait_for_timeout(1200)
        screenshot(page, "live-03-ilc-reseed")
    finally:
        _stop(stack)
        httpx.patch(stack.api("/controller"), json={"mode": "inv"}, params={"bode": "false"})


def _slider(page, label: str) -> dict:
    thumb = slider_root(page, label).locator("[role=slider]").first
    return {k: float(thumb.get_attribute(f"aria-value{k}")) for k in ("now", "min", "max")}


def test_refused_rate_reverts_and_keeps_the_message(stack, page):
    put_scan(stack, 30.0, pixels=256, seed=1)
    # the inversion cutoff below 150 Hz: a 150 Hz line would keep no reference (refused)
    r = httpx.patch(
        stack.api("/controller"),
        json={"mode": "inv", "inversion": {"cutoff_hz": 60.0, "transition_hz": 10.0}},
        params={"bode": "false"},
    )
    assert r.status_code == 200, r.text
    try:
        open_tab(page, "Scan")
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-scan-geometry');"
            " return !!e && e.dataset.pixels === '256'; }"
        )
        s = _slider(page, "Scan rate (Hz)")
        # the slider ends where 256 pixels end: 2 samples per pixel at 100 kHz → ≤ 195 Hz
        assert s["max"] == 195.0 and s["now"] == 30.0
        root = slider_root(page, "Scan rate (Hz)").bounding_box()
        x = root["x"] + (150.0 - s["min"]) / (s["max"] - s["min"]) * root["width"]
        page.mouse.click(x, root["y"] + root["height"] / 2)
        note = page.locator("#afm-scan-refusal[data-field='scan_rate_hz']")
        note.wait_for()
        text = note.inner_text()
        assert "refused (409)" in text and "the active value (30)" in text
        assert "Next step" in text and "cutoff" in text
        assert _slider(page, "Scan rate (Hz)")["now"] == 30.0  # the active value again
        assert httpx.get(stack.api("/scan"), timeout=10).json()["scan_rate_hz"] == 30.0
        page.wait_for_timeout(6000)  # longer than any toast lives: the refusal stays
        assert note.is_visible() and "cutoff" in note.inner_text()
        assert _slider(page, "Scan rate (Hz)")["now"] == 30.0
        note.scroll_into_view_if_needed()
        screenshot(page, "live-04-refused-rate")

        # the cause removed, a rate the pixels allow: accepted, and the refusal is gone
        r = httpx.patch(
            stack.api("/controller"),
            json={"inversion": {"cutoff_hz": 650.0, "transition_hz": 0.0}},
            params={"bode": "false"},
        )
        assert r.status_code == 200, r.text
        page.mouse.click(x, root["y"] + root["height"] / 2)
        page.wait_for_function(
            "() => document.getElementById('afm-scan-refusal').dataset.field === ''"
        )
        rate = httpx.get(stack.api("/scan"), timeout=10).json()["scan_rate_hz"]
        assert 140.0 < rate < 160.0

        # more pixels than that rate allows: refused, and the change that makes it valid offered
        pick_option(page, "Pixels (per side)", "512")
        note = page.locator("#afm-scan-refusal[data-field='pixels']")
        note.wait_for()
        assert note.get_attribute("data-active") == "256"
        assert page.get_by_label("Pixels (per side)", exact=True).input_value() == "256"
        assert httpx.get(stack.api("/scan"), timeout=10).json()["pixels"] == 256
        offer = page.get_by_role("button", name="Apply: use 97.5 Hz with 512 pixels")
        note.scroll_into_view_if_needed()
        screenshot(page, "live-05-refused-pixels-offer")
        offer.click()
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-scan-geometry');"
            " return !!e && e.dataset.pixels === '512'; }"
        )
        scan = httpx.get(stack.api("/scan"), timeout=10).json()
        assert scan["pixels"] == 512 and scan["scan_rate_hz"] == 97.5
        page.wait_for_function(
            "() => { const r = document.querySelectorAll('[role=slider]');"
            " return Array.from(r).some((t) => t.getAttribute('aria-valuemax') === '97.5'"
            " && t.getAttribute('aria-valuenow') === '97.5'); }"
        )
        assert page.locator("#afm-scan-refusal").get_attribute("data-field") == ""

        # a rate typed beyond the slider's end (its number box takes any number): refused by
        # the scan rule, the field back at the active rate, and fewer pixels offered
        box = page.locator(
            "xpath=//label[normalize-space()='Scan rate (Hz)']"
            "/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input[not(@type='hidden')]"
        ).first
        box.fill("300")
        box.press("Enter")
        note = page.locator("#afm-scan-refusal[data-field='scan_rate_hz']")
        note.wait_for()
        assert "512 pixels need at least 1024" in note.inner_text()
        assert httpx.get(stack.api("/scan"), timeout=10).json()["scan_rate_hz"] == 97.5
        page.wait_for_function(
            "() => Array.from(document.querySelectorAll('[role=slider]'))"
            ".some((t) => t.getAttribute('aria-valuenow') === '97.5')"
        )
        assert box.input_value() == "97.5"  # the active value again
        note.scroll_into_view_if_needed()
        screenshot(page, "live-06-typed-rate-offer")
        page.get_by_role("button", name="Apply: use 128 pixels at 300 Hz").click()
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-scan-geometry');"
            " return !!e && e.dataset.pixels === '128' && e.dataset.maxRate === '390.5'; }"
        )
        scan = httpx.get(stack.api("/scan"), timeout=10).json()
        assert scan["pixels"] == 128 and scan["scan_rate_hz"] == 300.0
        assert _slider(page, "Scan rate (Hz)") == {"now": 300.0, "min": 0.5, "max": 390.5}
        assert page.get_by_label("Pixels (per side)", exact=True).input_value() == "128"
    finally:
        httpx.patch(
            stack.api("/controller"),
            json={"inversion": {"cutoff_hz": 650.0, "transition_hz": 0.0}},
            params={"bode": "false"},
        )
        put_scan(stack, 100.0, pixels=64, seed=1)
