"""End-to-end: mode ILC in the dashboard (issue 11 item 4), real headless Chromium against
the real server at speed factor 1 (real-time pace).

Pick "Feedback + learning (ILC)" in the Scan tab, start a scan at 150 Hz, watch the
learning's state reach "converged" with e_max per line falling (the Learning (ILC) plot;
the same points are checked through GET /controller/ilc), click "Reset learning" and see
the learner re-seeded; a screenshot goes to ``test-artifacts/``.
"""

from __future__ import annotations

import httpx
import pytest

from frontend.testing import open_tab
from tests.helpers import put_scan, screenshot

pytestmark = pytest.mark.browser

STACK_SPEED_FACTOR = 1.0  # real-time pace (tests/conftest.py builds the stack)
PAGE_HEIGHT_PX = 1400  # the page fixture (tests/conftest.py)
STATE_JS = (
    "(s) => { const e = document.getElementById('afm-ilc-state');"
    " return !!e && e.dataset.state === s; }"
)


def _pick(page, label: str, option_prefix: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option").filter(has_text=option_prefix).first.click()


def test_pick_ilc_converge_and_reset(stack, page):
    put_scan(stack, 150.0, pixels=64, seed=1)
    try:
        open_tab(page, "Scan")
        _pick(page, "Mode", "Feedback + learning (ILC)")
        for _ in range(50):  # the proposal goes out through the coalescer
            if httpx.get(stack.api("/controller"), timeout=10).json()["mode"] == "ilc":
                break
            page.wait_for_timeout(100)
        assert httpx.get(stack.api("/controller"), timeout=10).json()["mode"] == "ilc"
        assert "not learning" in page.locator("#afm-ilc-state").inner_text()

        page.get_by_role("button", name="Start scan").click()
        page.wait_for_function(STATE_JS, arg="converged", timeout=30_000)
        page.wait_for_timeout(500)  # some lines on the plot after it converged
        st = httpx.get(stack.api("/controller/ilc"), timeout=10).json()
        hist = [h["e_max_pct"] for h in st["history"]]
        assert st["status"]["state"] == "converged"
        assert hist[0] > 1.5 >= max(hist[-20:])  # INV's seed line, then below the goal
        text = page.locator("#afm-ilc-state").inner_text()
        assert "converged" in text and "Band learned" in text and "Hz" in text
        page.evaluate("() => document.getElementById('afm-ilc-state').scrollIntoView()")
        page.wait_for_timeout(2000)  # (software WebGL/uPlot redraws are slow here)
        screenshot(page, "ilc-01-converged")

        seeds = st["status"]["seeds"]
        page.get_by_role("button", name="Reset learning").click()
        page.get_by_text("Learning reset").first.wait_for(timeout=10_000)
        after = httpx.get(stack.api("/controller/ilc"), timeout=10).json()
        # reset re-seeds from u_opt in place (same key: the seed count stays)
        assert after["status"]["seeds"] == seeds
        assert after["history"][0]["line"] == 1 or after["note"] == "reset"
        page.wait_for_function(STATE_JS, arg="converged", timeout=30_000)
        page.wait_for_timeout(500)
        page.evaluate("() => document.getElementById('afm-ilc-state').scrollIntoView()")
        page.wait_for_timeout(2000)
        screenshot(page, "ilc-02-after-reset")
    finally:
        httpx.post(stack.api("/scan/stop"), timeout=20)
