"""The Z axis section's identification and certificate boxes (frontend.ztune): the
numbers of the API's answers, their data attributes, the states, and the Apply change."""

from __future__ import annotations

import re

from frontend.ztune import certificate_html, identification_html, tuned_change

TUNE = {
    "z": {"kp": 0.0, "ki": 3596.8, "kd": 0.0, "notch_enabled": True, "notch_hz": 7756.9,
          "notch_damping_ratio": 0.02, "notch_pole_ratio": 1.0, "setpoint_nm": 98.0,
          "feedforward": "none"},
    "certificate": {"line_rate_hz": 149.9, "gain_margin_db": 9.26, "phase_margin_deg": 44.4,
                    "z_bandwidth_hz": 4860.0, "z_resonance_hz": 7756.9,
                    "bandwidth_over_resonance": 0.627, "force_error_bound_nN": 2.448,
                    "min_setpoint_nm": 81.6, "setpoint_nm": 98.0, "contact_margin_nm": 16.4,
                    "contact_margin_nN": 0.49, "contact_rate_limit_hz": 10000.0,
                    "true_plant": {"stable": True, "gain_margin_db": 9.16,
                                   "phase_margin_deg": 44.0},
                    "required": {"gain_margin_db": 5.0, "phase_margin_deg": 30.0},
                    "plant": "identified"},
    "spectrum": {"source": "frame", "run_id": 3, "frame_id": 1},
}  # fmt: skip


def _data(html: str, name: str) -> str:
    return re.search(rf"data-{name}='([^']*)'", html).group(1)


def test_certificate_box_shows_the_numbers_and_the_state():
    html = certificate_html(TUNE)
    assert _data(html, "state") == "proposal" and "nothing applied until Apply" in html
    assert float(_data(html, "bound-nn")) == 2.448 and float(_data(html, "ki")) == 3596.8
    assert "2.45 nN" in html and "81.6 nm" in html and "run #3 frame 1" in html
    assert "≥ 10000 Hz (the search cap)" in html  # the contact-rate search's upper end
    refused = certificate_html(TUNE, "refused", "z.ki: gain margin below 5 dB <b>")
    assert _data(refused, "state") == "refused" and "&lt;b&gt;" in refused  # escaped
    assert _data(certificate_html(None), "state") == "none"
    assert tuned_change(TUNE) == TUNE["z"] and tuned_change(None) is None


def test_identification_box_says_whether_it_is_the_z_model():
    ident = {"resonance_hz": 7756.9, "damping_ratio": 0.0201, "dc_gain_v_per_v": 4.94,
             "fit_errors": {"e_mag_median": 0.087}, "contact_lost_samples": 0,
             "analysis": {"gain_margin_db": 8.8, "phase_margin_deg": 50.1, "verdict": "ok"},
             "activated": False,
             "model": {"source": "nominal", "nominal": {"resonance_hz": 8000.0}}}  # fmt: skip
    html = identification_html(ident)
    assert _data(html, "active") == "0" and float(_data(html, "resonance-hz")) == 7756.9
    assert "7756.9 Hz" in html and "8000 Hz" in html and "not the z model" in html
    on = identification_html({**ident, "activated": True, "model": {"source": "identified"}})
    assert _data(on, "active") == "1" and "the z model now" in on
    assert _data(identification_html(None), "have") == "0"


def test_the_certificate_box_says_certified_or_names_what_fails():
    ok = {**TUNE, "certificate": {**TUNE["certificate"], "certified": True, "failures": []}}
    assert _data(certificate_html(ok), "certified") == "1" and "'>yes</td>" in certificate_html(ok)
    coarse = "the frame's pixels (75 nm) are coarser than 20 nm"
    bad = {
        **TUNE,
        "certificate": {**TUNE["certificate"], "certified": False, "failures": [coarse]},
    }
    html = certificate_html(bad)
    assert _data(html, "certified") == "0" and "NO — the frame&#x27;s pixels (75 nm)" in html


def test_identification_box_says_which_coupling_the_feedforward_uses():
    ident = {"resonance_hz": 7756.9, "damping_ratio": 0.0201, "dc_gain_v_per_v": 4.94,
             "activated": True, "analysis": {},
             "coupling": {"ratio": 0.0100028, "resonance_hz": 484.29},
             "model": {"source": "identified", "coupling_source": "identified",
                       "coupling_ratio": 0.0100028,
                       "nominal": {"coupling_ratio": 0.01}}}  # fmt: skip
    html = identification_html(ident)
    assert _data(html, "coupling-source") == "identified"
    assert "<b>identified</b> coupling (1.0003 %" in html and "484.3 Hz" in html
    assert "x→z coupling" in html and "1 %" in html  # the nominal column
    nominal = {**ident, "coupling": None,
               "model": {"source": "identified", "coupling_source": "nominal",
                         "coupling_ratio": 0.01}}  # fmt: skip
    html = identification_html(nominal)
    assert _data(html, "coupling-source") == "nominal" and "<b>nominal</b> coupling" in html
    assert "x→z coupling" not in html  # not identified: no row
    assert _data(identification_html(None), "coupling-source") == "nominal"
