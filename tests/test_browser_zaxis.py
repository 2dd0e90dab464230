"""The dashboard's Z axis section in a real headless Chromium (issue 21, "Must show").

Switch the scan to constant force, scan one frame and see the height (topography) and
deflection-error images side by side, with the force readout; then raise the z loop's
K_I step by step until the gate refuses it: the margins readout says "refused" for the
candidate, the field shows the active value again, the refusal stands next to it, and
the server's z design is the last one accepted; the readout's gain margins are
python-control's (``control.margin``) for the active and the refused loop. Then Identify
z → Use identified z model → Tune z (the certificate as a proposal: nothing changed) →
Apply tuned z (the server runs it). Screenshots:
``test-artifacts/zaxis-1-height-and-error.png``, ``zaxis-2-ki-refused.png``,
``zaxis-3-tuned-applied.png``.
Without /usr/bin/chromium it skips (fails when ``CI`` is set).
"""

from __future__ import annotations

import io
import math

import httpx
import numpy as np
import pytest

from frontend.testing import open_tab, pick_option, set_number, slider_root
from tests.helpers import put_scan, screenshot

pytestmark = [pytest.mark.browser, pytest.mark.slow]

PAGE_HEIGHT_PX = 1000
KI_LABEL = "z K_I (V/V/s)"


def _data(page, elem_id: str) -> dict:
    return page.evaluate(
        "(id) => { const e = document.getElementById(id); if (!e) return null;"
        " return {...e.dataset, text: e.innerText}; }",
        elem_id,
    )


def _gm_python_control(z: dict) -> float:
    """The gain margin (dB) of the z loop ``z`` by python-control's ``margin`` on
    L = C_z·D·P_z (the twin's nominal z plant), not by the server's analysis."""
    import control

    from afmcore.zaxis.loop import z_loop_transfer, z_pi_design
    from afmcore.zaxis.physics import ZTwinParams

    notch = z["notch_hz"] if z["notch_enabled"] else None
    design = z_pi_design(ki=z["ki"], kp=z["kp"], kd=z["kd"], notch_hz=notch)
    gm, _pm, _wg, _wp = control.margin(z_loop_transfer(ZTwinParams(), design).to_control())
    return 20 * math.log10(gm)


def _z(stack) -> dict:
    return httpx.get(stack.api("/controller"), timeout=10).json()["z"]


def test_constant_force_images_side_by_side_then_a_refused_ki_reverts(page, stack):
    put_scan(stack, 150.0, pixels=32, seed=1)  # a short frame (PUT: constant height)
    open_tab(page, "Z axis")

    # --- constant force: one frame, the height and error images side by side ----------
    pick_option(page, "Imaging", "Constant force")
    page.wait_for_function(
        "() => document.getElementById('afm-z-imaging').dataset.imaging === 'constant_force'"
    )
    assert httpx.get(stack.api("/scan"), timeout=10).json()["imaging"] == "constant_force"
    page.get_by_role("button", name="Start z scan", exact=True).click()
    page.wait_for_function(
        "() => document.getElementById('afm-z-images').dataset.channels === 'topography,error'",
        timeout=60_000,
    )
    httpx.post(stack.api("/scan/stop"), timeout=10)
    force = _data(page, "afm-z-force")
    assert force["have"] == "1", force  # the readout shows a constant-force line's figures
    assert float(force["forceErrorMaxNn"]) >= float(force["forceErrorRmsNn"]) > 0
    assert int(force["contactLostSamples"]) >= 0
    note = _data(page, "afm-z-images")
    topo = httpx.get(stack.api("/image"), params={"channel": "topography", "format": "npy"})
    err = httpx.get(stack.api("/image"), params={"channel": "error", "format": "npy"})
    assert topo.status_code == err.status_code == 200
    shape = np.load(io.BytesIO(topo.content)).shape
    assert note["shape"] == f"{shape[0]}x{shape[1]}"
    # the image under the label "Height | error": two square frames side by side
    size = page.evaluate(
        "() => { const i = Array.from(document.querySelectorAll('img')).find(e =>"
        " e.parentElement.parentElement.innerText.trim() === 'Height | error');"
        " i.scrollIntoView(); return [i.naturalWidth, i.naturalHeight]; }"
    )
    assert size[0] > 1.8 * size[1], size
    titles = page.locator(".u-title").all_inner_texts()
    assert any(t.startswith("Height per line") for t in titles)
    assert any(t.startswith("Deflection error per line") for t in titles)
    # the force readout, the traces and the images in one view
    page.evaluate("() => document.getElementById('afm-z-force').scrollIntoView({block: 'start'})")
    screenshot(page, "zaxis-1-height-and-error", full_page=False)

    # --- raise K_I until the gate refuses: the field reverts, the refusal stands --------
    accepted = float(_z(stack)["ki"])
    for factor in (1.25, 1.6, 2.0, 3.0, 5.0):
        asked = float(f"{accepted * factor:.4g}")
        set_number(page, KI_LABEL, f"{asked:g}")
        page.wait_for_function(
            "(v) => { const m = document.getElementById('afm-z-margins').dataset;"
            " const r = document.getElementById('afm-z-refusal').dataset;"
            " return +m.activeKi === v || (+r.value === v && m.previewVerdict === 'refused'"
            " && +m.previewKi === v); }",
            arg=asked,
        )
        refusal = _data(page, "afm-z-refusal")
        if refusal["field"] == "z.ki" and float(refusal["value"]) == asked:
            break
        assert float(_z(stack)["ki"]) == asked  # accepted: the server runs it
        accepted = asked
    else:
        pytest.fail(f"K_I up to {asked:g} was never refused")
    margins = _data(page, "afm-z-margins")
    policy = httpx.get(stack.api("/analysis/z"), timeout=10).json()["policy"]
    assert margins["verdict"] == "ok" and margins["previewVerdict"] == "refused"
    assert float(margins["previewGm"]) < policy["gain_margin_db"] <= float(margins["gm"])
    # the readout's gain margins are python-control's, of the active and the refused loop
    active_z = _z(stack)
    assert float(margins["gm"]) == pytest.approx(_gm_python_control(active_z), abs=0.02)
    refused_gm = _gm_python_control({**active_z, "ki": asked})
    assert float(margins["previewGm"]) == pytest.approx(refused_gm, abs=0.02)
    assert "REFUSED" in margins["text"]
    # the field shows the active value again; the server kept the last accepted design
    assert float(page.get_by_label(KI_LABEL, exact=True).input_value()) == accepted
    thumb = slider_root(page, "z K_I (log₁₀)").locator("[role=slider]").first
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(
        math.log10(accepted), abs=0.006
    )  # the log slider too
    assert float(refusal["active"]) == accepted and refusal["status"] == "409"
    assert float(_z(stack)["ki"]) == accepted
    assert "refused (409), NOT applied" in refusal["text"]
    # the K_I field (showing the active value), the refusal and the margins in one view
    slider_root(page, "z K_I (log₁₀)").evaluate("e => e.scrollIntoView({block: 'start'})")
    screenshot(page, "zaxis-2-ki-refused", full_page=False)


def _wait_data(page, elem_id: str, key: str, value: str, timeout_ms: int = 30_000) -> dict:
    page.wait_for_function(
        "([id, k, v]) => { const e = document.getElementById(id);"
        " return !!e && e.dataset[k] === v; }",
        arg=[elem_id, key, value],
        timeout=timeout_ms,
    )
    return _data(page, elem_id)


def test_identify_then_tune_z_and_apply_the_certificate(page, stack):
    """Issue 21 items 3–4 in the dashboard: the identified plant becomes the z model only
    on "Use"; the tuned z loop is a proposal until "Apply tuned z"."""
    if httpx.get(stack.api("/image"), params={"channel": "topography"}).status_code != 200:
        put_scan(stack, 150.0, pixels=32, seed=1)  # this test alone: one constant-force frame
        httpx.patch(stack.api("/scan"), json={"imaging": "constant_force"}, timeout=10)
        httpx.post(stack.api("/scan/start"), json={"frames": 1}, timeout=10)
        for _ in range(600):
            if httpx.get(stack.api("/scan"), timeout=10).json()["state"] != "running":
                break
            page.wait_for_timeout(100)
    open_tab(page, "Z axis")
    page.get_by_role("button", name="Identify z", exact=True).click()
    ident = _wait_data(page, "afm-z-ident", "have", "1")
    assert ident["active"] == "0" and float(ident["resonanceHz"]) == pytest.approx(7760, rel=0.01)
    assert ident["couplingSource"] == "nominal"  # identified, not yet in use
    assert httpx.get(stack.api("/zaxis/model"), timeout=10).json()["source"] == "nominal"
    page.get_by_role("button", name="Use identified z model", exact=True).click()
    ident = _wait_data(page, "afm-z-ident", "active", "1")
    assert ident["couplingSource"] == "identified" and "identified</b> coupling" in (
        page.inner_html("#afm-z-coupling-source")
    )
    model = httpx.get(stack.api("/zaxis/model"), timeout=10).json()
    assert model["source"] == "identified" and model["coupling_source"] == "identified"
    page.evaluate("() => document.getElementById('afm-z-ident').scrollIntoView({block: 'center'})")
    screenshot(page, "zaxis-coupling-source", full_page=False)

    before = _z(stack)
    page.get_by_role("button", name="Tune z", exact=True).click()
    cert = _wait_data(page, "afm-z-cert", "state", "proposal")
    assert _z(stack) == before  # a proposal: nothing changed
    assert float(cert["boundNn"]) > 0 and float(cert["gm"]) >= 5.0
    # the 32-pixel frame (75 nm pixels) is coarser than the certificate's stated pitch
    assert cert["resolved"] == "0" and "coarser than 20 nm" in cert["text"]
    page.get_by_role("button", name="Apply tuned z", exact=True).click()
    cert = _wait_data(page, "afm-z-cert", "state", "applied")
    z = _z(stack)
    assert z["ki"] == pytest.approx(float(cert["ki"]), rel=1e-9)
    assert z["setpoint_nm"] == float(cert["setpointNm"])
    assert "APPLIED" in cert["text"] and "Highest certified rate" in cert["text"]
    page.evaluate("() => document.getElementById('afm-z-cert').scrollIntoView({block: 'center'})")
    screenshot(page, "zaxis-3-tuned-applied", full_page=False)
    assert httpx.delete(stack.api("/zaxis/model"), timeout=10).status_code == 200
