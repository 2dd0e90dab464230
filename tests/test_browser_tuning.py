"""End-to-end, in headless Chromium: the tuning view renders the server's truth (issue 12,
items 1–5).

One API + dashboard (speed ×4) and one browser page for the module. Each test does what a
user did in the issue, then checks the page: readouts refresh when another client changes
the model (item 1), the active model and its figures are the server's (item 2), a margin
policy refusal is labelled as such next to the range the gate accepts (item 3), refused and
invalid input is marked and revertible and toasts do not pile up (item 4), and the K_C
slider, the readouts and the loop plots share the screen, with the margins marked (item 5).
Screenshots go to ``test-artifacts/tuning-*.png``.
"""

from __future__ import annotations

import math
import re
import time

import httpx
import pytest

from frontend.testing import open_dashboard, open_tab, slider_root, text_box
from tests.helpers import fit_example_frf_in_the_page, screenshot, twin_large_signal_bounds_db

pytestmark = pytest.mark.browser

KC_BOX = "K_C (V/V)"
#: a remote change must reach the screen within this (the issue's bound)
LIVENESS_S = 2.0


#: JS: the page is live and shows the server's state version
TUNING_READY_JS = (
    "() => { const e = document.getElementById('afm-readout');"
    " return e && e.dataset.gm !== '—' && e.dataset.version !== ''; }"
)


@pytest.fixture(scope="module")
def page(browser, stack):
    return open_dashboard(browser, stack.ui_url, TUNING_READY_JS)


def _api(stack, method: str, path: str, **kw) -> httpx.Response:
    return httpx.request(method, stack.api(path), timeout=120, **kw)


def _readout(page) -> dict:
    return page.evaluate(
        "() => { const e = document.getElementById('afm-readout');"
        " return {...e.dataset, text: e.innerText}; }"
    )


def _fmt4(v: float) -> str:
    return format(v, ".4g")


def _inward4(v: float) -> str:
    """``v`` to 4 significant digits, rounded down (towards what the gate accepts)."""
    e = math.floor(math.log10(abs(v))) - 3
    return _fmt4(math.floor(v / 10.0**e) * 10.0**e)


def _required_gain_margin_db(stack, a: dict) -> tuple[float, float]:
    """The gain margin the gate requires (the 6 dB policy plus the piezo's large-signal
    allowance for the active scan on the twin) and the allowance, from the analysis
    ``a``'s policy, checked against the twin's hysteresis law (tests.helpers)."""
    pol = a["policy"]
    extra = pol["large_signal_allowance_db"]
    model = _api(stack, "GET", "/model").json()
    size = _api(stack, "GET", "/scan").json()["scan_size_um"]
    lo, hi = twin_large_signal_bounds_db(model["profile"], size)
    assert lo <= extra <= hi
    assert pol["min_gain_margin_db"] == pytest.approx(6.0 + extra, rel=1e-12)
    return pol["min_gain_margin_db"], extra


def _shot(page, name: str) -> None:
    screenshot(page, f"tuning-{name}", full_page=False)


def _type_kc(page, text: str) -> None:
    box = text_box(page, KC_BOX)
    box.fill(text)


def _wait_active_kc(page, kc: str) -> None:
    page.wait_for_function(
        "(v) => document.getElementById('afm-readout').dataset.activeKc === v", arg=kc
    )


def _set_active_kc_rest(stack, page, kc: float) -> None:
    r = _api(stack, "PATCH", "/controller", json={"kc": kc})
    assert r.status_code == 200, r.text
    _wait_active_kc(page, format(kc, ".6g"))


def _wait_text(page, selector: str, needle: str, timeout_ms: float) -> None:
    page.wait_for_function(
        "([s, t]) => { const e = document.querySelector(s); return !!e && e.innerText.includes(t); }",
        arg=[selector, needle],
        timeout=timeout_ms,
    )


def _range_text(kc_range) -> str:
    lo, hi = kc_range
    return f"{'0' if not lo else _fmt4(lo)} < K_C < {_fmt4(hi)}"


# --- item 1: another client changes the model; the readouts follow within 2 s --------------


def test_model_changed_elsewhere_refreshes_the_readouts(page, stack):
    paper = _api(stack, "GET", "/analysis").json()
    assert _range_text(paper["kc_range"]) in _readout(page)["text"]
    # the identified model's limit is ≈ 1.7: K_C = 0.5 keeps the 6 dB margin on it
    _set_active_kc_rest(stack, page, 0.5)
    # the order given: the one order selection chooses for the default twin (8/6, the same
    # model to the last digit, checked against {"activate": true}), so the route fits once
    # instead of 188 fold fits (≈ 5 s); what changed elsewhere is the subject here
    r = _api(stack, "POST", "/model/identify", json={"activate": True, "n_poles": 8, "n_zeros": 6})
    assert r.status_code == 200, r.text
    t0 = time.monotonic()
    ident = _api(stack, "GET", "/analysis").json()
    model = _api(stack, "GET", "/model").json()
    assert model["source"] == "identify"
    want = _range_text(ident["kc_range"])
    assert want != _range_text(paper["kc_range"])  # the figure really moved
    # no touch of any control: the stream's model message (with its state version) makes
    # the dashboard fetch the server's analysis
    _wait_text(page, "#afm-readout", want, timeout_ms=LIVENESS_S * 1e3 + 3000)
    dt = time.monotonic() - t0
    ro = _readout(page)
    assert dt <= LIVENESS_S + 1.0, f"readout refreshed after {dt:.2f} s"
    assert int(ro["version"]) == ident["state_version"]
    assert "source: identify" in ro["text"]
    assert f"DC gain {_fmt4(model['dc_gain'])}" in ro["text"]  # item 2: not "—"
    assert "3.026" not in ro["text"]
    _shot(page, "01-after-remote-identify")
    # "Back to the paper's model", from another client too
    r = _api(stack, "POST", "/model/reset")
    assert r.status_code == 200, r.text
    t0 = time.monotonic()
    _wait_text(page, "#afm-readout", _range_text(paper["kc_range"]), LIVENESS_S * 1e3 + 3000)
    _wait_text(page, "#afm-readout", "source: paper", LIVENESS_S * 1e3 + 3000)  # its model line
    assert time.monotonic() - t0 <= LIVENESS_S + 1.0
    assert _range_text(ident["kc_range"]) not in _readout(page)["text"]
    _set_active_kc_rest(stack, page, 1.0)


# --- item 2: the active model is the server's, a fit that is not active says so -------------


def test_a_fit_that_is_not_active_is_not_shown_as_active(page, stack):
    from afmcore.models import ZpkModel

    csv = fit_example_frf_in_the_page(page)
    summary = page.locator("#afm-model").inner_text()
    assert "Last fit (NOT active)" in summary and "fit:cubespec" in summary
    assert "Active model" not in summary
    # the API agrees that the paper's model is still active, and the readout says so
    assert _api(stack, "GET", "/model").json()["source"] == "paper"
    assert "source: paper" in _readout(page)["text"]
    # DC gain of the fit: from its zpk (the same fit through the API, afmcore's G(0))
    form = {"n_poles": "4"}  # the rest as the Model tab sent it (0 = the data's band)
    for key, label in (("n_zeros", "Zeros (count)"), ("fmin_hz", "Fit f_min (Hz)"),
                       ("fmax_hz", "Fit f_max (Hz)")):  # fmt: skip
        v = float(page.get_by_label(label, exact=True).input_value() or 0)
        if v:
            form[key] = str(int(v)) if key == "n_zeros" else repr(v)
    fit = _api(
        stack,
        "POST",
        "/model/fit",
        files={"file": ("cubespec-fsm-g11-frf.csv", csv.read_bytes(), "text/csv")},
        data=form,
    ).json()
    g = fit["model"]["g_sensor"]
    dc = ZpkModel(gain=g["gain"], zeros_hz=g["zeros_hz"], poles_hz=g["poles_hz"]).dc_gain()
    m = re.search(r"DC gain \(V/V, measured\)\s+(\S+)", summary)
    assert m and m.group(1) != "—"
    assert float(m.group(1)) == pytest.approx(dc, rel=1e-3)
    assert not re.search(r"Resonance\s+—", summary)
    _shot(page, "02-fit-not-active")


# --- item 3: one truth about the K_C limits --------------------------------------------------


def test_a_margin_policy_refusal_is_labelled_and_shows_the_accepted_range(page, stack):
    a = _api(stack, "GET", "/analysis").json()
    lo_acc, hi_acc = a["kc_accepted_range"]
    # the gate itself agrees with the range it advertises (just inside / just outside)
    ctrl = _api(stack, "GET", "/controller").json()
    ok = _api(stack, "POST", "/analysis", json=dict(ctrl, kc=hi_acc * 0.995)).json()
    bad = _api(stack, "POST", "/analysis", json=dict(ctrl, kc=hi_acc * 1.005)).json()
    assert ok["safety"]["safe"] is True
    assert bad["safety"]["safe"] is False and bad["stable"] is True
    assert {r["code"] for r in bad["safety"]["reasons"]} <= {"gain_margin", "phase_margin"}
    assert hi_acc < a["kc_range"][1]  # stricter than stability

    need, extra = _required_gain_margin_db(stack, a)
    ro = _readout(page)["text"]
    # rounded inwards to 4 digits: a value shown is one the gate accepts (issue 18 item 5);
    # the twin's piezo allowance is named (issue 20 item 9)
    rule = f"GM ≥ {need:.3g} dB = 6 + {extra:.2g} dB large-signal, PM ≥ 30°"
    assert f"K_C ≤ {_inward4(hi_acc)} ({rule})" in ro
    assert _range_text(a["kc_range"]) in ro
    # K_C = 2: stable (below 3.026) but under the 6 dB policy
    _type_kc(page, "2")
    warning = page.locator("#afm-warning")
    warning.wait_for(state="visible")
    text = warning.inner_text()
    assert "MARGIN POLICY — NOT APPLIED" in text and "UNSTABLE" not in text
    assert f"K_C ≤ {_inward4(hi_acc)}" in text  # the range the gate accepts, right there
    assert "stable, but refused" in _readout(page)["text"]
    assert "Next step: lower K_C to" in text  # the gate's hint, in the banner
    # the refusal offers a design that meets the gate
    page.get_by_role("button", name="Suggest a safe design").wait_for(state="visible")
    _shot(page, "03-margin-policy-refusal")
    # K_C = 5: really unstable, and labelled so
    _type_kc(page, "5")
    page.wait_for_function(
        "() => document.getElementById('afm-warning').innerText.includes('UNSTABLE — NOT APPLIED')"
    )
    # the slider's tooltip carries no (third) stability figure of the paper's model
    slider_root(page, "K_C (log₁₀)").hover()
    tip = page.get_by_role("tooltip").first
    tip.wait_for(timeout=5000)
    assert "2.70" not in tip.inner_text() and "stable up to" not in tip.inner_text()
    page.get_by_role("button", name="Revert to active").click()
    warning.wait_for(state="hidden")


# --- item 4: refused and invalid input --------------------------------------------------------


def _slider_value(page) -> float:
    root = slider_root(page, "K_C (log₁₀)")
    return float(root.locator("[role=slider]").first.get_attribute("aria-valuenow"))


def test_refused_input_is_a_marked_preview_with_revert(page, stack):
    _set_active_kc_rest(stack, page, 1.0)
    _type_kc(page, "2.5")
    page.wait_for_function("() => document.getElementById('afm-readout').dataset.preview === '1'")
    ro = _readout(page)
    assert ro["kc"] == "2.5" and ro["activeKc"] == "1"
    assert "Active (server)" in ro["text"] and "Proposal — refused, NOT applied" in ro["text"]
    assert "refused proposal (not applied)" in page.inner_text("body")  # the plot's legend
    _shot(page, "04-refused-preview")
    page.get_by_role("button", name="Revert to active").click()
    page.wait_for_function("() => document.getElementById('afm-readout').dataset.preview === '0'")
    assert text_box(page, KC_BOX).input_value() == "1"
    assert _slider_value(page) == pytest.approx(0.0, abs=0.006)  # log₁₀ 1
    assert page.locator("#afm-warning").is_hidden()
    assert "refused proposal" not in page.inner_text("body")
    # the notch checkbox: off at K_C = 1 is unstable on the paper's model (limit 0.0077)
    open_tab(page, "Feedback")
    notch = page.get_by_label("Notch on", exact=True)
    assert notch.is_checked()
    notch.uncheck()
    page.wait_for_function("() => document.getElementById('afm-readout').dataset.preview === '1'")
    assert _api(stack, "GET", "/controller").json()["notch_enabled"] is True
    page.get_by_role("button", name="Revert to active").click()
    page.wait_for_function("() => document.getElementById('afm-readout').dataset.preview === '0'")
    assert notch.is_checked()


def test_invalid_input_is_shown_as_invalid_and_not_sent(page, stack):
    _set_active_kc_rest(stack, page, 1.0)
    inv = page.locator("#afm-invalid")
    for text, why in (("-1", "must be > 0"), ("0", "must be > 0"), ("1e9", "above the maximum")):
        _type_kc(page, text)
        inv.wait_for(state="visible")
        page.wait_for_function(
            "(w) => document.getElementById('afm-invalid').innerText.includes(w)", arg=why
        )
        assert "INVALID INPUT — NOT SENT" in inv.inner_text()
        assert _api(stack, "GET", "/controller").json()["kc"] == 1.0
        assert _readout(page)["activeKc"] == "1"
    _shot(page, "05-invalid-input")
    # exponent notation is a number, not "11" or "19"
    _type_kc(page, "5e-1")
    _wait_active_kc(page, "0.5")
    inv.wait_for(state="hidden")
    assert _api(stack, "GET", "/controller").json()["kc"] == pytest.approx(0.5)
    _set_active_kc_rest(stack, page, 1.0)


def test_refusal_toasts_do_not_pile_up(page, stack):
    for kc in ("2", "2.5", "5", "8"):  # four distinct refusals
        _type_kc(page, kc)
        page.wait_for_function(
            "(v) => document.getElementById('afm-readout').dataset.kc === v", arg=kc
        )
    page.wait_for_timeout(500)
    toasts = page.locator(".mantine-Notification-root", has_text="NOT APPLIED")
    assert toasts.count() == 1
    assert "K_C = 8" in toasts.first.inner_text() or "8" in toasts.first.inner_text()
    page.get_by_role("button", name="Revert to active").click()
    page.wait_for_function("() => document.getElementById('afm-readout').dataset.preview === '0'")


# --- item 5: layout, margins on the plots, gain margin against K_C ---------------------------

CHARTS_JS = """() => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  const out = [];
  for (const k of Object.keys(reg)) {
    const c = reg[k].chart;
    const t = c && c.root && c.root.querySelector('.u-title');
    if (!t || !c.root.isConnected) continue;
    const r = c.root.getBoundingClientRect();
    out.push({title: t.textContent, top: r.top, bottom: r.bottom, visible: r.height > 0,
              labels: c.series.map(s => s.label), data: c.data.map(d => Array.from(d)),
              ysize: c.axes[1]._size ?? (typeof c.axes[1].size === "number" ? c.axes[1].size : null)});
  }
  return out;
}"""


def _charts(page) -> dict[str, dict]:
    return {c["title"]: c for c in page.evaluate(CHARTS_JS) if c["visible"]}


def test_slider_readouts_and_loop_plots_share_the_screen(page, stack):
    _set_active_kc_rest(stack, page, 1.0)
    page.get_by_role("button", name="Open loop", exact=True).click()
    page.wait_for_timeout(500)
    h = 900
    slider = slider_root(page, "K_C (log₁₀)").bounding_box()
    readout = page.locator("#afm-readout").bounding_box()
    assert 0 <= slider["y"] and slider["y"] + slider["height"] <= h
    assert readout["y"] + readout["height"] <= h
    charts = _charts(page)
    mag = next(c for t, c in charts.items() if t.startswith("Open loop |L"))
    phase = next(c for t, c in charts.items() if t.startswith("Open loop ∠L"))
    assert mag["bottom"] <= h and phase["bottom"] <= h  # both Bode plots in view, unscrolled
    assert mag["ysize"] >= 60  # the y axis is wide enough for "−100" and its label
    a = _api(stack, "GET", "/analysis").json()
    # gain margin: the 0 dB line has a spike down to −GM at the phase crossover
    i0 = mag["labels"].index("0 dB · spike = gain margin")
    assert min(mag["data"][i0]) == pytest.approx(-a["gain_margin_db"], abs=1e-6)
    j = mag["data"][i0].index(min(mag["data"][i0]))
    assert mag["data"][0][j] == pytest.approx(a["gain_margin_freq_hz"], rel=1e-9)
    # phase margin: the −180° line with a spike up to ∠L at the gain crossover
    i1 = phase["labels"].index("−180° · spike = phase margin")
    ref = phase["data"][i1]
    assert ref[0] == pytest.approx(-180.0, abs=1e-9) or ref[0] % 360 == pytest.approx(180.0)
    assert max(ref) - ref[0] == pytest.approx(a["phase_margin_deg"], abs=0.5)
    _shot(page, "06-layout-open-loop")
    # the gain margin against K_C, with the gate's threshold
    page.get_by_role("button", name="GM vs K_C", exact=True).click()
    page.wait_for_function(
        "() => document.body.innerText.includes('Gain margin against K_C')", timeout=10_000
    )
    page.wait_for_timeout(300)
    charts = _charts(page)
    gm = charts["Gain margin against K_C"]
    assert not any(t.startswith("Open loop") for t in charts)  # hidden plots are not drawn
    ks, g = gm["data"][0], gm["data"][1]
    need, _ = _required_gain_margin_db(stack, a)
    thr = gm["data"][gm["labels"].index(f"gate: GM ≥ {need:.3g} dB")]
    assert all(v == pytest.approx(need, rel=1e-9) for v in thr)
    # GM(K_C) = 20·log₁₀(K_C,max / K_C) inside the stable interval (the analysis' definition)
    kmax = a["kc_range"][1]
    for k, v in zip(ks, g, strict=True):
        if 0.05 * kmax < k < 0.9 * kmax:
            assert v == pytest.approx(20 * math.log10(kmax / k), abs=1e-6)
    _shot(page, "07-gm-vs-kc")
    page.get_by_role("button", name="Open loop", exact=True).click()
