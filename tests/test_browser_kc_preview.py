"""Issue 19 item 9, in Chromium: a K_C change redraws Fig. 4's open-loop magnitude at once
(``frontend.plots.kc_preview``), before the safety gate answers; the margins, their marks
and the readout wait for the gate's answer, which then replaces the preview.

The dashboard runs in this process with its ``PUT /controller`` held back 1.5 s, so the
page can be read while the write is on its way. The expected curve is the server's own
analysis of the loop at the new K_C (``POST /analysis``), not the preview's arithmetic.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from frontend.testing import (
    ARTIFACTS_DIR,
    READOUT_READY_JS,
    chromium,
    free_port,
    open_dashboard,
    require_browser,
    slider_root,
    start_stack,
    text_box,
)

pytestmark = pytest.mark.browser

HOLD_S = 1.5  # the write's extra delay
TITLE = "Open loop |L"

CHART_JS = r"""
(prefix) => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  for (const k of Object.keys(reg)) {
    const c = reg[k].chart;
    const t = c && c.root && c.root.querySelector('.u-title');
    if (t && t.textContent.startsWith(prefix))
      return {labels: c.series.map((s) => s.label), data: c.data.map((d) => Array.from(d))};
  }
  return null;
}
"""


@pytest.fixture(scope="module")
def stack():
    require_browser()
    ARTIFACTS_DIR.mkdir(exist_ok=True)
    s = start_stack(speed_factor=1.0, ui=False)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def dash(stack):
    from frontend.app import Dashboard

    d = Dashboard(stack.api_url, port=free_port()).start()
    put = d.api.put_controller

    def slow_put(ctrl, *a, **k):
        time.sleep(HOLD_S)
        return put(ctrl, *a, **k)

    d.api.put_controller = slow_put
    yield d
    d.stop()


def _readout_kc(page) -> float:
    return float(page.evaluate("() => document.getElementById('afm-readout').dataset.kc"))


def test_the_curve_follows_kc_at_once_and_the_gate_answers_after(stack, dash):
    httpx.patch(stack.api("/scan"), json={"scan_rate_hz": 150.0}, timeout=30).raise_for_status()
    httpx.post(stack.api("/scan/start"), timeout=30).raise_for_status()
    active = httpx.get(stack.api("/analysis"), timeout=30).json()
    kc0 = active["controller"]["kc"]
    with chromium() as browser:
        page = open_dashboard(browser, dash.url, READOUT_READY_JS)
        page.wait_for_timeout(1500)
        before = page.evaluate(CHART_JS, TITLE)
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
        waited = time.monotonic() - t0
        shown = page.evaluate(CHART_JS, TITLE)
        kc1 = float(text_box(page, "K_C (V/V)").input_value())
        page.screenshot(path=str(ARTIFACTS_DIR / "kc-preview-1-before-the-gate.png"))
        # the write is still held: the readout is the gate's last answer, the old K_C
        assert waited < HOLD_S and _readout_kc(page) == pytest.approx(kc0, rel=1e-3)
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
        after = page.evaluate(CHART_JS, TITLE)
        page.screenshot(path=str(ARTIFACTS_DIR / "kc-preview-2-gate-answered.png"))
        assert len(after["data"][0]) == len(f) + 3  # the marker's three points
        assert min(after["data"][-1]) < 0  # the spike down to |L| at the phase crossover
        gm = ref["gain_margin_db"]
        assert min(after["data"][-1]) == pytest.approx(-gm, abs=1e-6)
        page.close()
