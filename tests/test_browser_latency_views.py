"""Issue 12, performance and leftovers, in Chromium: a hidden section gets no updates while a
scan streams and shows current data when opened; the Tuning panel's labels are not covered
(a toast beside it); a run older than the newest 50 can be picked for comparison. Issue 19
item 9: Fig. 4 follows a K_C change before the gate answers.

The dashboard runs in this process (so that the messages it sends can be counted), the API
as a subprocess whose data directory holds 60 stored runs before it starts.
"""

from __future__ import annotations

import re
import time

import httpx
import numpy as np
import pytest

from frontend.testing import (
    ARTIFACTS_DIR,
    READOUT_READY_JS,
    UPLOT_CHART_JS,
    MessageLog,
    chromium,
    free_port,
    open_dashboard,
    open_tab,
    pick_option,
    require_browser,
    section_button,
    slider_root,
    start_stack,
    text_box,
    uplot_chart,
)

N_SEEDED = 60  # more than the comparison's first page (50)


def _seed_runs(data_dir) -> None:
    from server.store import Store

    store = Store(data_dir / "afmtune.sqlite3")
    rng = np.random.default_rng(1)
    try:
        for i in range(N_SEEDED):
            store.add_run(
                frame_id=i + 1,
                controller={"mode": "inv"},
                scan={"scan_rate_hz": 30.0 + i, "scan_size_um": 2.4, "pixels": 16},
                metrics={"e_max_pct": 1.0 + 0.01 * i},
                image=rng.normal(size=(16, 16)),
            )
    finally:
        store.close()


@pytest.fixture(scope="module")
def stack():
    require_browser()
    ARTIFACTS_DIR.mkdir(exist_ok=True)
    s = start_stack(speed_factor=4.0, ui=False, prepare=_seed_runs)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def dash(stack):
    from frontend.app import Dashboard

    d = Dashboard(stack.api_url, port=free_port()).start()
    yield d
    d.stop()


@pytest.fixture(scope="module")
def page(dash):
    with chromium() as browser:
        pg = open_dashboard(browser, dash.url, READOUT_READY_JS)
        yield pg
        pg.close()


def _shot(page, name: str) -> None:
    page.screenshot(path=str(ARTIFACTS_DIR / f"latency-{name}.png"))


def _metrics_line(page) -> int:
    return int(page.locator("#afm-metrics").get_attribute("data-line") or -1)


def test_hidden_section_gets_no_updates_and_is_current_when_shown(page, dash, stack):
    scan = dash.panels[3]
    assert scan.title == "Scan"
    open_tab(page, "Scan")
    httpx.post(stack.api("/scan/start"), timeout=10).raise_for_status()
    try:
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-metrics');"
            " return e && e.dataset.line !== ''; }",
            timeout=20_000,
        )
        seen = _metrics_line(page)
        log = MessageLog(dash.server)
        try:
            open_tab(page, "Feedback")
            page.wait_for_timeout(300)  # the switch itself
            log.entries.clear()
            log.on = True
            v0 = dash.live.version
            page.wait_for_timeout(2500)
            log.on = False
            assert dash.live.version > v0, "the scan did not stream meanwhile"
            # nothing of the hidden Scan section left the dashboard, nor is it on the page
            live = (scan.pos_plot, scan.err_plot, scan.metrics, scan.progress, scan.ilc_state)
            assert log.updates_of(*live) == []
            image = dash.panels[4]
            assert log.updates_of(image.live_img, image.caption) == []
            assert page.locator("#afm-metrics").count() == 0
        finally:
            log.close()
        open_tab(page, "Scan")
        # shown again: current data (a later line than before it was hidden), at once
        page.wait_for_function(
            f"() => {{ const e = document.getElementById('afm-metrics');"
            f" return e && Number(e.dataset.line) !== {seen}; }}",
            timeout=5_000,
        )
        titles = page.locator(".u-title").all_inner_texts()
        assert any(t.startswith("Position x vs x_opt") for t in titles)
        _shot(page, "scan-shown-again")
    finally:
        httpx.post(stack.api("/scan/stop"), timeout=10)


def test_tuning_labels_are_not_covered_by_a_toast(page, dash):
    open_tab(page, "Feedback")
    dash.notify("A toast", "beside the tuning panel", seconds=None, key="latency-test")
    page.get_by_text("beside the tuning panel").wait_for()
    try:
        covered = page.evaluate(
            """(names) => names.map((n) => {
              const lab = [...document.querySelectorAll('label')]
                .find((l) => l.textContent.trim() === n);
              if (!lab) return n + ': missing';
              const r = lab.getBoundingClientRect();
              if (lab.scrollWidth > lab.clientWidth + 1) return n + ': clipped';
              for (const x of [r.left + 1, r.left + r.width / 2]) {
                const hit = document.elementFromPoint(x, r.top + r.height / 2);
                if (!hit || !(lab.contains(hit) || hit.contains(lab)))
                  return n + ': covered by ' + (hit ? hit.className : 'nothing');
              }
              return null;
            }).filter((x) => x !== null)""",
            ["K_C (log₁₀)", "K_C (V/V)"],
        )
        _shot(page, "tuning-with-toast")
        assert covered == []
    finally:
        dash.clear_notification("latency-test")


def test_a_run_older_than_the_newest_50_can_be_compared(page, dash):
    open_tab(page, "Image")
    older = page.get_by_role("button", name="List 50 older runs", exact=True)
    older.wait_for()
    deadline = time.monotonic() + 10
    while older.is_disabled() and time.monotonic() < deadline:
        page.wait_for_timeout(200)
    older.click()
    # all stored runs listed (the 60 seeded and the frames the first test scanned)
    page.get_by_text(re.compile(r"^(\d+) runs listed of \1\.$")).wait_for()
    pick_option(page, "Run A", "#1 ·")  # the oldest stored run (id 1)
    pick_option(page, "Run B", f"#{N_SEEDED} ·")
    page.get_by_role("button", name="Compare", exact=True).click()
    table = page.locator("#afm-compare")
    table.wait_for()
    text = table.inner_text()
    assert "A (#1)" in text and f"B (#{N_SEEDED})" in text
    assert "30 Hz" in text  # run #1's scan rate, from the server's record
    _shot(page, "compare-oldest-run")
    assert section_button(page, "Image").count() == 1


HOLD_S = 4.0  # the K_C preview test: the write's extra delay (a slow CI host needs room)
TITLE = "Open loop |L"


def _readout_kc(page) -> float:
    return float(page.evaluate("() => document.getElementById('afm-readout').dataset.kc"))


def test_the_bode_curve_follows_kc_at_once_and_the_gate_answers_after(
    page, dash, stack, monkeypatch
):
    """Issue 19 item 9: a K_C change redraws Fig. 4's open-loop magnitude at once
    (``frontend.plots.kc_preview``), before the safety gate answers; the margins, their
    marks and the readout wait for the answer, which then replaces the preview. The
    dashboard's ``PUT /controller`` is held back ``HOLD_S`` so that the page can be read
    while the write is on its way; the expected curve is the server's own analysis of the
    loop at the new K_C (``POST /analysis``), not the preview's arithmetic."""
    put = dash.api.put_controller

    def slow_put(ctrl, *a, **k):
        time.sleep(HOLD_S)
        return put(ctrl, *a, **k)

    monkeypatch.setattr(dash.api, "put_controller", slow_put)
    httpx.patch(stack.api("/scan"), json={"scan_rate_hz": 150.0}, timeout=30).raise_for_status()
    httpx.post(stack.api("/scan/start"), timeout=30).raise_for_status()
    active = httpx.get(stack.api("/analysis"), timeout=30).json()
    kc0 = active["controller"]["kc"]
    try:
        page.wait_for_function(
            f"() => Math.abs(Number(document.getElementById('afm-readout').dataset.kc) - {kc0})"
            f" < {1e-3 * kc0}",
            timeout=15_000,
        )
        before = uplot_chart(page, TITLE)
        assert before is not None and _readout_kc(page) == pytest.approx(kc0, rel=1e-3)
        root = slider_root(page, "K_C (log₁₀)")
        box = root.bounding_box()
        thumb = root.locator("[role=slider]").first
        lo = float(thumb.get_attribute("aria-valuemin"))
        hi = float(thumb.get_attribute("aria-valuemax"))
        target = np.log10(kc0) - 0.2  # a lower K_C: the loop stays safe
        t0 = time.monotonic()
        page.mouse.click(box["x"] + (target - lo) / (hi - lo) * box["width"], box["y"] + 8)
        page.wait_for_function(
            "([p, n]) => { const reg = (window.__viserTestpoints || {}).uplots || {};"
            " return Object.values(reg).some((r) => { const t = r.chart.root.querySelector('.u-title');"
            " return t && t.textContent.startsWith(p) && r.chart.data[0].length !== n; }); }",
            arg=[TITLE, len(before["data"][0])],
            timeout=HOLD_S * 1000 * 0.8,
        )  # the marks left the chart: its x grid lost the marker's points
        # the chart and the readout in one read, so that both are of the same moment
        shown, readout_kc = page.evaluate(
            f"(p) => [({UPLOT_CHART_JS})(p),"
            " Number(document.getElementById('afm-readout').dataset.kc)]",
            TITLE,
        )
        waited = time.monotonic() - t0
        # the write was still held when they were read: the readout is the gate's last
        # answer, the old K_C, while the chart already shows the new one
        assert waited < HOLD_S and readout_kc == pytest.approx(kc0, rel=1e-3)
        kc1 = float(text_box(page, "K_C (V/V)").input_value())
        if time.monotonic() - t0 < HOLD_S:  # the picture, while it still shows the preview
            page.screenshot(path=str(ARTIFACTS_DIR / "kc-preview-1-before-the-gate.png"))
        assert abs(np.log10(kc1) - target) < 0.05  # where the track was clicked (±0.05 decade)
        # the curve is the server's analysis of the loop at the new K_C
        ref = httpx.post(
            stack.api("/analysis"), json={**active["controller"], "kc": kc1}, timeout=30
        ).json()
        f = np.asarray(ref["bode"]["freq_hz"])
        np.testing.assert_allclose(shown["data"][0], f, rtol=1e-12)
        np.testing.assert_allclose(
            shown["data"][1], ref["bode"]["open_loop_mag_db"], rtol=0, atol=1e-6
        )
        # and not the old one: |L| moved by 20·log10(kc1/kc0) everywhere
        shift = np.asarray(shown["data"][1]) - np.asarray(active["bode"]["open_loop_mag_db"])
        assert np.allclose(shift, 20 * np.log10(kc1 / kc0), atol=1e-6)
        # no margin marks while the gate has not answered: the 0 dB line is flat
        assert np.allclose(shown["data"][-1], 0.0)
        # the gate answers: the readout takes the new K_C, the chart its gain-margin mark
        page.wait_for_function(
            f"() => Math.abs(Number(document.getElementById('afm-readout').dataset.kc) - {kc1})"
            f" < {1e-3 * kc1}",
            timeout=15_000,
        )
        page.wait_for_timeout(300)
        after = uplot_chart(page, TITLE)
        page.screenshot(path=str(ARTIFACTS_DIR / "kc-preview-2-gate-answered.png"))
        assert len(after["data"][0]) == len(f) + 3  # the marker's three points
        assert min(after["data"][-1]) < 0  # the spike down to |L| at the phase crossover
        gm = ref["gain_margin_db"]
        assert min(after["data"][-1]) == pytest.approx(-gm, abs=1e-6)
    finally:
        httpx.post(stack.api("/scan/stop"), timeout=10)
