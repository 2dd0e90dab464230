"""The Auto-tune panel in a real headless Chromium against the real server (issue 13).

Run a tune of the paper's model from the panel (small search, two line rates, so that it
takes seconds), watch the progress reach done, read the explanation, click Apply and see
the controller change on the server (GET /controller equals the proposal). A screenshot
goes to ``test-artifacts/``. Without /usr/bin/chromium it skips (fails when ``CI`` is set).

Then (issue 18, Build item 6; once test_browser_polarity.py, sharing this module's stack
and page instead of starting its own) the real-FRF path: upload the CubeSpec FRF
(afmcore/data, inverted: phase ≈ 180° at low frequency) → fit → the dashboard says the gain
is negative and offers to flip the sign → flip and fit again (stored, sensor_sign −1) →
auto-tune that stored model → Apply is refused: tuned for another plant (the fit) than the
active model (the paper's), both named → "Make that model active, then apply" → the fitted
model is active and the proposal is the controller. Screenshots go to
``test-artifacts/polarity-*.png``. The panel tune runs first: it tunes the paper's model,
which the polarity walk leaves inactive.
"""

from __future__ import annotations

import re
from importlib.resources import files

import httpx
import pytest

from frontend.panels.autotune import DEFAULT_RATES
from frontend.testing import open_tab, pick_option
from tests.helpers import screenshot, x_axis

pytestmark = [pytest.mark.browser, pytest.mark.slow]

PAGE_HEIGHT_PX = 1000  # the page fixture (tests/conftest.py)


def _data(page, elem_id: str) -> dict:
    return page.evaluate(
        "(id) => { const e = document.getElementById(id); if (!e) return null;"
        " return {...e.dataset, text: e.innerText}; }",
        elem_id,
    )


def test_tune_from_the_panel_and_apply(page, stack):
    before = httpx.get(stack.api("/controller"), timeout=10).json()
    open_tab(page, "Auto-tune")
    # viser's text input is not tied to its label (Mantine's own id): find it by its value
    rates_id = page.evaluate(
        "(v) => Array.from(document.querySelectorAll('input')).find(e => e.value === v).id",
        DEFAULT_RATES,
    )
    rates = page.locator(f"[id='{rates_id}']")
    rates.fill("90, 150")
    rates.press("Tab")
    page.get_by_label("Search", exact=True).click()
    page.get_by_role("option", name="small", exact=True).click()
    page.get_by_role("button", name="Run auto-tune", exact=True).click()
    # running, then done (liveness bound only: a loaded 2-core box)
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-autotune-status');"
        " return e && e.dataset.state !== 'idle'; }",
        timeout=30_000,
    )
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-autotune-result');"
        " return e && e.dataset.state === 'done'; }",
        timeout=240_000,
    )
    status = _data(page, "afm-autotune-status")
    assert status["state"] == "done" and "100 %" in status["text"]
    job = status["job"]
    cert = httpx.get(stack.api(f"/autotune/{job}"), timeout=10).json()["result"]
    text = _data(page, "afm-autotune-result")["text"]
    # the explanation in words, with the certificate's numbers
    assert "Spec met" in text
    assert f"{cert['certificate']['gain_margin_db']:.2f} dB" in text
    assert "Bandwidth" in text and "K_C limited by" in text
    assert re.search(r"feedback \+ inversion: \d+(\.\d+)? Hz", text), text
    assert "checked on the digital twin" in text
    assert "positive" in text  # polarity statement
    page.get_by_text("Fastest line rate", exact=True).scroll_into_view_if_needed()
    screenshot(page, "autotune-panel-result", full_page=False)
    # nothing applied yet
    assert httpx.get(stack.api("/controller"), timeout=10).json() == before

    page.get_by_role("button", name="Apply", exact=True).click()
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-autotune-verdict');"
        " return e && e.dataset.applied === '1'; }",
        timeout=30_000,
    )
    after = httpx.get(stack.api("/controller"), timeout=10).json()
    assert x_axis(after) == cert["controller"] and after != before
    assert after["z"] == before["z"]  # an x tune keeps the active z loop
    assert "Applied" in _data(page, "afm-autotune-verdict")["text"]
    page.locator("#afm-autotune-verdict").scroll_into_view_if_needed()
    screenshot(page, "autotune-panel-applied", full_page=False)
    # the panel's state is the server's, shared with the test that follows: as at start
    rates.fill(DEFAULT_RATES)
    rates.press("Tab")


def test_real_frf_flip_fit_tune_refused_then_activate_and_apply(page, stack):
    before_model = httpx.get(stack.api("/model"), timeout=10).json()
    before_ctrl = httpx.get(stack.api("/controller"), timeout=10).json()
    assert before_model["profile"]["name"] == "paper-metris-2000nc-x"

    # --- upload and fit: the fitted gain is negative, the dashboard offers the flip --------
    csv = files("afmcore") / "data" / "cubespec-fsm-g11-frf.csv"
    open_tab(page, "Model")
    page.locator("input[type=file]").first.set_input_files(str(csv))
    page.get_by_text("Uploaded cubespec", exact=False).wait_for()
    # the order 4/2, given: untick "Choose the order" (ticked, the fit ignores the counts and
    # runs order selection, ~12 s a fit, twice) and commit each count (Tab), as a user would
    page.get_by_label("Choose the order", exact=True).uncheck()
    for label, value in (("Poles (count)", "4"), ("Zeros (count)", "2")):
        box = page.get_by_label(label, exact=True)
        box.fill(value)
        box.press("Tab")
    page.get_by_role("button", name="Fit", exact=True).click()
    page.get_by_text("The fitted gain is negative", exact=False).wait_for(timeout=60_000)
    flip = page.get_by_role("button", name="Flip sign and fit again", exact=True)
    flip.scroll_into_view_if_needed()
    screenshot(page, "polarity-1-negative-fit", full_page=False)
    flip.click()
    page.get_by_text("Sensor sign flipped", exact=False).wait_for(timeout=60_000)
    body = page.inner_text("body")
    assert "−1 (flipped: the loop sees −G)" in body
    page.get_by_text("Sensor sign flipped", exact=False).scroll_into_view_if_needed()
    screenshot(page, "polarity-2-flipped-fit", full_page=False)
    stored = httpx.get(stack.api("/model/stored"), timeout=10).json()
    fit = next(m for m in stored if m["source"] == "fit" and m["profile"]["sensor_sign"] == -1)
    assert fit["profile"]["g_sensor"]["gain"] < 0  # the measured model, as fitted
    assert len(fit["profile"]["g_sensor"]["poles_hz"]) == 4  # the order given, not chosen
    # nothing active changed by fitting
    assert httpx.get(stack.api("/model"), timeout=10).json()["profile"] == before_model["profile"]

    # --- auto-tune the stored fit -------------------------------------------------------
    open_tab(page, "Auto-tune")
    pick_option(page, "Plant", f"Stored #{fit['id']}:")
    rates_id = page.evaluate(
        "(v) => Array.from(document.querySelectorAll('input')).find(e => e.value === v).id",
        DEFAULT_RATES,
    )
    rates = page.locator(f"[id='{rates_id}']")
    rates.fill("90")  # one target rate: the path under test is the sign, not the rates
    rates.press("Tab")
    pick_option(page, "Search", "small")
    earlier_job = _data(page, "afm-autotune-status")["job"]  # the panel tune's, if it ran
    page.get_by_role("button", name="Run auto-tune", exact=True).click()
    page.wait_for_function(
        "(earlier) => { const s = document.getElementById('afm-autotune-status');"
        " const e = document.getElementById('afm-autotune-result');"
        " return s && s.dataset.job !== earlier && e && e.dataset.state === 'done'; }",
        arg=earlier_job,
        timeout=240_000,
    )
    job = _data(page, "afm-autotune-status")["job"]
    j = httpx.get(stack.api(f"/autotune/{job}"), timeout=10).json()
    assert j["plant_model"]["model_id"] == fit["id"]
    # tuned for the plant the loop sees (sign applied): no polarity flip left to do
    assert j["result"]["polarity"]["inverted"] is False

    # --- apply: refused, tuned for another plant, both named ----------------------------------
    page.get_by_role("button", name="Apply", exact=True).click()
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-autotune-verdict');"
        " return e && e.dataset.code === 'other-plant'; }",
        timeout=30_000,
    )
    verdict = _data(page, "afm-autotune-verdict")["text"]
    assert fit["name"] in verdict and "paper-metris-2000nc-x" in verdict, verdict
    again = page.get_by_role("button", name="Make that model active, then apply", exact=True)
    again.scroll_into_view_if_needed()
    screenshot(page, "polarity-3-refused-other-plant", full_page=False)
    assert httpx.get(stack.api("/controller"), timeout=10).json() == before_ctrl
    assert httpx.get(stack.api("/model"), timeout=10).json()["profile"]["name"] == (
        "paper-metris-2000nc-x"
    )

    # --- make that model active, then apply: accepted -----------------------------------------
    again.click()
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-autotune-verdict');"
        " return e && (e.dataset.applied === '1' || (e.dataset.code || '') !== 'other-plant'); }",
        timeout=30_000,
    )
    applied = _data(page, "afm-autotune-verdict")
    if applied.get("applied") != "1":
        screenshot(page, "polarity-4-not-applied", full_page=False)
    assert applied.get("applied") == "1", applied
    m = httpx.get(stack.api("/model"), timeout=10).json()
    assert m["profile"]["name"] == fit["name"] and m["profile"]["sensor_sign"] == -1
    assert m["dc_gain"] > 0  # the loop sees −G: positive
    ctl = httpx.get(stack.api("/controller"), timeout=10).json()
    assert x_axis(ctl) == j["result"]["controller"]
    page.locator("#afm-autotune-verdict").scroll_into_view_if_needed()
    screenshot(page, "polarity-4-activated-and-applied", full_page=False)
