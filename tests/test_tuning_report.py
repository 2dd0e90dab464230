"""The tuning report (issue 19, item 8): one self-contained HTML page from a certificate.

A real (small) tune of 48 points of the paper's model gives the certificate: the page names
no URL, embeds every figure as a PNG data URI, shows the spec, the plant with the measured
points, the design, the margins, the certificate with what binds, the planner's rates and
what reproduces it; it is a pure function of certificate and spec; a certificate with
missing or unknown fields still renders. ``afmtune tune --report`` writes it, and
``GET /autotune/{job}/report`` serves it.
"""

from __future__ import annotations

import base64
import io
import re

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from afmcore.autotune import TuneSpec, tune
from afmcore.identification.frf import parse_frf_csv
from afmtune.reports.tuning import binding_constraint, tuning_report_html, write_tuning_report
from server.schemas.examples import example_frf_csv

API = "/api/v1"


@pytest.fixture(scope="module")
def tuned():
    frf = parse_frf_csv(example_frf_csv(), source="example.csv")
    spec = TuneSpec(
        frf=frf,
        n_poles=6,
        n_zeros=2,
        sensor_um_per_v=18.9,
        executor="serial",
        grid="small",
        twin=False,
        scan_rates_hz=(30.0, 150.0),
        n_perturbed=4,
        seed=7,
    )
    return tune(spec), spec


@pytest.fixture(scope="module")
def page(tuned):
    return tuning_report_html(*tuned)


def _images(page: str) -> list[str]:
    return re.findall(r"<img [^>]*src=\"([^\"]+)\"", page)


def test_the_page_names_no_url_and_embeds_its_figures(page):
    bare = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    assert not re.search(r"https?:|//[a-z0-9]|\burl\(|@import", bare, re.I)
    assert not re.search(r"<(script|link|iframe|object|embed)\b|\bhref=", bare, re.I)
    srcs = _images(page)
    assert len(srcs) == 4  # plant, loop, margins vs K_C, rates
    for uri in srcs:
        assert uri.startswith("data:image/png;base64,")
        im = Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1])))
        assert im.format == "PNG" and im.size[0] > 500 and im.size[1] > 250
        assert np.unique(np.asarray(im.convert("L"))).size > 20  # drawn, not blank


def test_the_page_shows_spec_plant_design_certificate_rates_and_versions(tuned, page):
    cert, spec = tuned
    c = cert["certificate"]
    text = re.sub(r"<[^>]+>", " ", page)
    for anchor in ("spec", "plant", "design", "loop", "kc", "certificate", "rates", "reproduce"):
        assert f"id='{anchor}'" in page
    assert ("SPEC MET" if c["met"] else "SPEC NOT MET") in text
    assert "with the 48 measured points" in text
    assert f"{cert['controller']['kc']:.6g}" in text
    assert f"{c['gain_margin_db']:.3g} dB" in text and f"{c['phase_margin_deg']:.3g}°" in text
    for r in cert["rates"]:
        assert f"<td>{r['e_max_pct_predicted']:.3g}</td>" in page
    assert "afmtune tune --frf FILE.csv --poles 6 --zeros 2" in text
    assert "--rates 30,150 --grid small" in text
    assert re.search(r"seed\s*</td>\s*<td[^>]*>\s*7\s*<", page)
    for pkg in ("numpy", "scipy", "control", "matplotlib"):
        assert f"<td>{pkg}</td>" in page


def test_what_binds_is_the_smallest_relative_slack(tuned, page):
    cert, _ = tuned
    b = binding_constraint(cert)
    assert b is not None and b["ok"]
    c, s = cert["certificate"], cert["spec"]
    slacks = {
        "gain margin (model, closed-loop poles)": (c["gain_margin_db"] - s["gain_margin_db"])
        / max(s["gain_margin_db"], 1.0),
        "robustness max |W·T| (small gain: < 1)": 1 - c["robust"]["max_wt"],
    }
    assert b["rel"] <= min(slacks.values()) + 1e-12
    assert f"<b>Binds:</b> {b['name']}" in page
    assert page.count('class="bind"') == 1


def test_binding_constraint_on_a_made_up_certificate():
    cert = {
        "spec": {"gain_margin_db": 6.0, "phase_margin_deg": 30.0},
        "certificate": {
            "gain_margin_db": 6.5,  # slack 0.5/6
            "phase_margin_deg": 45.0,  # slack 15/30
            "robust": {"max_wt": 0.5},  # slack 0.5
        },
    }
    assert binding_constraint(cert)["name"].startswith("gain margin (model")
    cert["certificate"]["gain_margin_db"] = 5.0
    b = binding_constraint(cert)
    assert b["ok"] is False and b["slack"] == "-1 dB"


def test_the_page_is_a_pure_function_of_certificate_and_spec(tuned, page):
    assert tuning_report_html(*tuned) == page


def test_missing_and_unknown_fields_still_render():
    cert = {
        "certificate": {"met": False, "reasons": ["no design <met>"], "new_metric": 3},
        "controller": {"kc": 1.0},
        "rates": [{"scan_rate_hz": 30.0, "mode": "inv"}],
        "something_new": {"x": 1},
    }
    page = tuning_report_html(cert)
    assert "SPEC NOT MET" in page and "no design &lt;met&gt;" in page  # escaped
    assert "no plant model in the certificate" in page
    assert "<td>n/a</td>" in page  # the rate's missing e_max
    assert _images(page) == []  # no model, no rates: no figure, and no error


def test_a_non_dict_certificate_is_refused_naming_it():
    with pytest.raises(ValueError, match="^cert: expected the certificate dict, got list"):
        tuning_report_html([1, 2])


def test_cli_writes_the_report(tmp_path, capsys):
    from afmtune.cli import main

    frf = tmp_path / "frf.csv"
    frf.write_text(example_frf_csv())
    out = tmp_path / "report.html"
    code = main(
        [
            "tune",
            *("--frf", str(frf), "--poles", "6", "--zeros", "2", "--sensor-um-per-v", "18.9"),
            *("--rates", "30,150", "--grid", "small", "--executor", "serial"),
            *("--report", str(out)),
        ]
    )
    assert code in (0, 1)
    assert f"Report: {out}" in capsys.readouterr().out
    page = out.read_text(encoding="utf-8")
    assert page.startswith("<!DOCTYPE html>") and len(_images(page)) == 4


def test_cli_refuses_a_report_path_in_no_folder_before_tuning(tmp_path, capsys):
    from afmtune.cli import main

    bad = tmp_path / "missing" / "report.html"
    assert main(["tune", "--report", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--report" in err and "no folder" in err and not bad.exists()


def test_write_tuning_report_returns_the_path(tmp_path, tuned, page):
    p = write_tuning_report(tmp_path / "r.html", *tuned)
    # ``page`` is tuning_report_html(*tuned), rendered once for the module (the rendering is
    # a pure function: test_the_page_is_a_pure_function_of_certificate_and_spec)
    assert p.read_text(encoding="utf-8") == page


def test_the_api_serves_a_finished_tunes_report(tmp_path):
    from server.autotune_jobs import AutotuneJobs
    from server.testing import make_app

    app = make_app(tmp_path)
    with TestClient(app) as client:
        app.state.autotune_jobs = AutotuneJobs(
            publish=app.state.hub.publish, runner="server.autotune_jobs:stub_tune"
        )
        assert client.get(API + "/autotune/0123456789ab/report").status_code == 404
        body = {
            "use_active_model": False,
            "frf": {"csv": example_frf_csv(), "n_poles": 6, "n_zeros": 2},
            "grid": "small",
            "twin": False,
        }
        r = client.post(API + "/autotune", json=body)
        assert r.status_code == 202, r.text
        job = r.json()["job"]
        assert app.state.autotune_jobs.wait(job, 60.0)
        rep = client.get(f"{API}/autotune/{job}/report")
        assert rep.status_code == 200 and rep.headers["content-type"].startswith("text/html")
        assert "AFMTune tuning report" in rep.text and "SPEC MET" in rep.text
        assert "https://" not in rep.text
        dl = client.get(f"{API}/autotune/{job}/report", params={"download": True})
        assert dl.headers["content-disposition"] == (
            f'attachment; filename="tuning-report-{job}.html"'
        )
        assert dl.text == rep.text  # rendered once, kept
