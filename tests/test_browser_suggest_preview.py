"""Issue 19 in headless Chromium against the real stack: the Model panel says how the
active model came and shows the points it was fitted to (item 6), a suggestion is a preview
(item 3), and the Auto-tune panel hands over the tuning report (item 8). One module, so
that they share one stack and one page (the test budget), in this order:

* a small tune is started through the API first (it takes ~15 s of CPU): it runs while the
  model tests do, and the report test uses it;
* Model: the paper's Eq. 1 reads "the paper's Eq. 1" and Fig. 2 says it has no measured
  points; the example FRF fitted from the panel with a given order (9 poles, 9 zeros, sign
  flipped: the CubeSpec sensor reads inverted) and made active with *Make the last fit
  active* reads "example FRF (cubespec-fsm-g11-frf.csv)" — on the page and in GET /model,
  not "put" — and Fig. 2's uPlot holds the measured points of GET /model/frf (read from the
  chart's own data) with the fit band shaded;
* *Download the tuning report (HTML)* delivers the report of the last finished tune (the
  small one, which the panel learns of from the stream) as ``tuning-report-<job>.html``,
  whose content is the HTML report with that tune's spec;
* *Suggest a safe design* after a margin-policy refusal shows each field (now → suggested,
  and why) and changes nothing — the Auto-tune fields, the controller on the server and the
  tuner stay as they were — until *Accept the suggestion*; *Dismiss the suggestion* leaves
  everything as it was. Accept sets the fields and starts the tune with them (cancelled at
  once: the test is about what changes, not about the tune).

Screenshots: ``test-artifacts/model-source-*.png``, ``suggest-*.png``. Every shared GUI
state changed here (checkboxes, numbers, the K_C box, the model, the controller) is
restored.
"""

from __future__ import annotations

import time

import httpx
import pytest

from afmcore.identification.frf import EXAMPLE_FRF_NAME
from frontend.testing import download, open_tab, set_number, text_box
from tests.helpers import screenshot

pytestmark = pytest.mark.browser

PAGE_HEIGHT_PX = 1400
#: a tune that takes seconds: the active model, one rate, no twin, no perturbed models
SMALL_TUNE = {
    "use_active_model": True,
    "gain_margin_db": 7.25,
    "phase_margin_deg": 31.0,
    "max_error_pct": 3.5,
    "scan_rates_hz": [90.0],
    "modes": ["inv"],
    "grid": "small",
    "n_perturbed": 0,
    "twin": False,
}


#: JS: Fig. 2's magnitude chart as the browser holds it (viser's uPlot registry)
FIG2_JS = r"""
() => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  for (const k of Object.keys(reg)) {
    const c = reg[k].chart;
    const t = c && c.root && c.root.querySelector('.u-title');
    if (!t || !t.textContent.startsWith('Fig. 2 — |G|')) continue;
    const d = c.data.map((s) => Array.from(s));
    return {series: c.series.map((s) => s.label), lengths: d.map((s) => s.length),
            x: d[0], measured: d[1], band: d[d.length - 1],
            points: c.series.map((s) => !!(s.points && s.points.show))};
  }
  return null;
}
"""


def _api(stack, method: str, path: str, **kw) -> httpx.Response:
    return httpx.request(method, stack.api(path), timeout=60, **kw)


def _rows(page, elem_id: str) -> list[dict]:
    return page.evaluate(
        "(id) => Array.from(document.querySelectorAll('#' + id + ' tr[data-field]'))"
        ".map((r) => ({...r.dataset}))",
        elem_id,
    )


def _state(page, elem_id: str) -> str | None:
    return page.evaluate(
        "(id) => { const e = document.getElementById(id); return e ? e.dataset.state : null; }",
        elem_id,
    )


def _spec_fields(page) -> tuple[str, str, str]:
    """The Auto-tune form's gain margin, phase margin and plant, as the page shows them."""
    open_tab(page, "Auto-tune")
    return (
        page.get_by_label("Gain margin (dB)", exact=True).input_value(),
        page.get_by_label("Phase margin (deg)", exact=True).input_value(),
        page.get_by_label("Plant", exact=True).input_value(),
    )


def _suggest(page) -> list[dict]:
    page.get_by_role("button", name="Suggest a safe design", exact=True).first.click()
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-suggestion-feedback');"
        " return e && e.dataset.state === 'pending'; }"
    )
    return _rows(page, "afm-suggestion-feedback")


def _wait_job(stack, job: str, states: tuple[str, ...], timeout_s: float = 120.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        j = _api(stack, "GET", f"/autotune/{job}").json()
        if j["state"] in states:
            return j
        time.sleep(0.2)
    raise AssertionError(f"tune {job} not {states} within {timeout_s} s: {j['state']}")


def _fig2(page) -> dict:
    return page.evaluate(FIG2_JS)


def _wait_fig2_series(page, label_part: str, timeout_ms: int = 20_000) -> dict:
    page.wait_for_function(
        "(s) => { const reg = (window.__viserTestpoints || {}).uplots || {};"
        " return Object.values(reg).some((r) => { const c = r.chart;"
        " const t = c.root.querySelector('.u-title');"
        " return t && t.textContent.startsWith('Fig. 2 — |G|')"
        " && c.series.some((x) => (x.label || '').includes(s)); }); }",
        arg=label_part,
        timeout=timeout_ms,
    )
    return _fig2(page)


@pytest.fixture(scope="module")
def page_errors(page) -> list[str]:
    """The page's uncaught errors (a chart that cannot draw its axis throws on every
    redraw, and the page stalls)."""
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


@pytest.fixture(scope="module")
def small_tune(stack) -> str:
    """A small tune of the paper's model, started through the API: its job id."""
    r = _api(stack, "POST", "/autotune", json=SMALL_TUNE)
    assert r.status_code == 202, r.text
    return r.json()["job"]


def test_the_paper_model_says_eq1_and_has_no_measured_points(page, stack, small_tune, page_errors):
    # (small_tune: started now, so that it runs while the model tests do)
    _api(stack, "POST", "/model/reset")
    open_tab(page, "Model")
    note = page.locator("#afm-fig2-note")
    page.wait_for_function(
        "() => { const e = document.getElementById('afm-fig2-note');"
        " return e && e.innerText.includes('No measured points'); }"
    )
    assert "the paper's Eq. 1 model was not fitted to measured points" in note.inner_text()
    assert note.get_attribute("data-points") == "0"
    assert "the paper's Eq. 1" in page.locator("#afm-model").inner_text()
    fig = _fig2(page)
    assert not any("measured" in (s or "") for s in fig["series"]), fig["series"]
    screenshot(page, "model-source-1-paper", full_page=False)


def test_example_fit_activated_says_so_and_fig2_holds_its_measured_points(page, stack, page_errors):
    ctrl_before = _api(stack, "GET", "/controller").json()
    open_tab(page, "Model")
    auto = page.get_by_label("Choose the order", exact=True)
    flip = page.get_by_label("Flip sensor sign", exact=True)
    poles, zeros = (
        page.get_by_label("Poles (count)", exact=True),
        page.get_by_label("Zeros (count)", exact=True),
    )
    was = (auto.is_checked(), flip.is_checked(), poles.input_value(), zeros.input_value())
    try:
        # the paper's controller is unstable on the mirror: a K_C the gate accepts on both
        r = _api(stack, "PUT", "/controller", json={**ctrl_before, "kc": 0.002})
        assert r.status_code == 200, r.text
        if was[0]:
            auto.uncheck()  # a given order: 9/9 fits in about a second (chosen: ~35 s)
        if not was[1]:
            flip.check()
        poles.fill("9")
        poles.press("Enter")
        zeros.fill("9")
        zeros.press("Enter")
        page.get_by_role("button", name="Try the example FRF", exact=True).click()
        page.get_by_text("Fit done", exact=False).wait_for(timeout=60_000)
        assert "Last fit (NOT active)" in page.locator("#afm-model").inner_text()
        page.get_by_role("button", name="Make the last fit active", exact=True).click()
        want = f"example FRF ({EXAMPLE_FRF_NAME})"
        page.wait_for_function(
            "(w) => { const e = document.getElementById('afm-model');"
            " return e && e.innerText.includes('Active model') && e.innerText.includes(w); }",
            arg=want,
        )
        model = _api(stack, "GET", "/model").json()
        assert model["source"] == "fit" and model["source_text"] == want  # not "put"
        measured = _api(stack, "GET", "/model/frf").json()
        assert 100 < len(measured["freq_hz"]) <= 1000 < measured["given"]
        fig = _wait_fig2_series(page, "measured points")
        summary = page.locator("#afm-model").inner_text()
        assert want in summary and "PUT /model" not in summary
        assert f"source: fit — {want}" in page.locator("#afm-readout").inner_text()
        # the chart's own data: the measured points of GET /model/frf, the model, the band
        n = len(measured["freq_hz"])
        assert fig["series"][1] == f"G_mea: {n} measured points" and fig["points"][1]
        assert fig["series"][-1].startswith("fit band")
        assert len(fig["lengths"]) == 4 and len(set(fig["lengths"])) == 1
        # each band edge repeats one sample: the measured points are the server's, no more
        pairs = sorted(set(zip(fig["x"], fig["measured"], strict=True)))
        assert len(pairs) == n
        assert [p[0] for p in pairs] == pytest.approx(measured["freq_hz"], rel=1e-9)
        lo, hi = measured["band_hz"]
        inside = [x for x, b in zip(fig["x"], fig["band"], strict=True) if b == max(fig["band"])]
        assert min(inside) == pytest.approx(lo, rel=1e-6)
        assert max(inside) == pytest.approx(hi, rel=1e-6)
        note = page.locator("#afm-fig2-note")
        assert note.get_attribute("data-points") == str(n)
        assert "is shaded" in note.inner_text()
        page.locator("#afm-fig2-note").scroll_into_view_if_needed()
        screenshot(page, "model-source-2-example-active", full_page=False)
    finally:  # the model, the controller and the panel's inputs are shared state
        _api(stack, "POST", "/model/reset")
        _api(stack, "PUT", "/controller", json=ctrl_before)
        poles.fill(was[2])
        poles.press("Enter")
        zeros.fill(was[3])
        zeros.press("Enter")
        if flip.is_checked() != was[1]:
            flip.set_checked(was[1])
        if auto.is_checked() != was[0]:
            auto.set_checked(was[0])
    assert _api(stack, "GET", "/controller").json() == ctrl_before
    # back to Eq. 1: the chart goes back to the model's frequencies, with a valid axis
    fig = _wait_fig2_series(page, "paper-metris")
    assert fig["lengths"][0] == len(_api(stack, "GET", "/model").json()["bode"]["freq_hz"])
    page.wait_for_timeout(300)  # a redraw or two
    assert page_errors == []


def test_the_report_button_delivers_the_last_tunes_html_report(page, stack, small_tune):
    job = small_tune
    _wait_job(stack, job, ("done",))
    open_tab(page, "Auto-tune")
    page.wait_for_function(
        "(j) => { const e = document.getElementById('afm-autotune-report');"
        " return e && e.dataset.job === j; }",
        arg=job,
    )
    button = page.get_by_role("button", name="Download the tuning report (HTML)", exact=True)
    assert button.is_enabled()
    dl = download(page, button.click, timeout_ms=60_000, stack=stack)
    assert dl.suggested_filename == f"tuning-report-{job}.html"
    html = open(dl.path(), encoding="utf-8").read()
    assert html.lstrip().lower().startswith("<!doctype html")
    assert "<h2 id='spec'>1. Spec</h2>" in html
    spec = html[html.index("<h2 id='spec'>") : html.index("<h2 id='plant'>")]
    for v in ("7.25", "3.5"):  # this tune's own spec: gain margin and e_max goal
        assert v in spec, spec[:2000]
    page.locator("#afm-autotune-report").scroll_into_view_if_needed()
    screenshot(page, "suggest-3-report-sent", full_page=False)


def test_a_suggestion_changes_nothing_until_accepted(page, stack, page_errors):
    ctrl = _api(stack, "GET", "/controller").json()
    fields = _spec_fields(page)
    assert fields[:2] == ("6", "30")  # the form's own values (SPEC_NUMBERS)
    status_before = _state(page, "afm-autotune-status")
    try:
        # K_C = 2: stable, but below the gate's 6 dB policy: refused, a suggestion offered
        text_box(page, "K_C (V/V)").fill("2")
        page.get_by_role("button", name="Suggest a safe design").first.wait_for(state="visible")
        rows = _suggest(page)
        by = {r["field"]: r for r in rows}
        assert set(by) == {"Gain margin (dB)", "Phase margin (deg)", "Plant"}
        assert by["Gain margin (dB)"]["current"] == "6"
        assert by["Gain margin (dB)"]["suggested"] == "6.5"  # required 6 dB + 0.5 dB
        assert by["Gain margin (dB)"]["changed"] == "1"
        assert by["Plant"]["suggested"] == "Active model"
        text = page.locator("#afm-suggestion-feedback").inner_text()
        assert "Nothing changes until you press Accept" in text and "the gate requires 6 dB" in text
        page.locator("#afm-suggestion-feedback").scroll_into_view_if_needed()
        screenshot(page, "suggest-1-preview", full_page=False)
        # a preview: no field, no tune, nothing on the server changed
        assert _spec_fields(page) == fields
        assert _state(page, "afm-autotune-status") == status_before
        assert _rows(page, "afm-suggestion-autotune") == rows  # the same preview there
        assert _api(stack, "GET", "/controller").json() == ctrl

        page.get_by_role("button", name="Dismiss the suggestion", exact=True).first.click()
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-suggestion-feedback');"
            " return !e || e.dataset.state === 'none'; }"
        )
        assert _spec_fields(page) == fields
        assert _state(page, "afm-autotune-status") == status_before
        assert _api(stack, "GET", "/controller").json() == ctrl

        rows = _suggest(page)
        page.get_by_role("button", name="Accept the suggestion", exact=True).first.click()
        page.wait_for_function(
            "() => { const e = document.getElementById('afm-autotune-status');"
            " return e && e.dataset.state === 'running' && e.dataset.job; }"
        )
        job = page.locator("#afm-autotune-status").get_attribute("data-job")
        after = _spec_fields(page)
        assert after[:2] == ("6.5", rows[1]["suggested"]) and after[2] == "Active model"
        req = _api(stack, "GET", f"/autotune/{job}").json()["request"]
        assert req["gain_margin_db"] == 6.5 and req["use_active_model"] is True
        assert _state(page, "afm-suggestion-feedback") in (None, "none")  # hidden
        screenshot(page, "suggest-2-accepted", full_page=False)
        # the tune's result would be a proposal: the controller is still the same
        page.get_by_role("button", name="Discard", exact=True).click()  # cancels the tune
        _wait_job(stack, job, ("cancelled", "failed", "done"))
        assert _api(stack, "GET", "/controller").json() == ctrl
    finally:  # the form and the K_C box are shared GUI state
        open_tab(page, "Auto-tune")
        set_number(page, "Gain margin (dB)", fields[0])
        set_number(page, "Phase margin (deg)", fields[1])
        page.get_by_role("button", name="Revert to active", exact=True).click()
    assert _spec_fields(page) == fields
    assert page_errors == []
