"""Issue 18 item 7, "One fit": the CLI, the API and the dashboard fit a file with the same
settings to the same model; the order is chosen when none is given; long fits run as jobs
with progress and can be cancelled; the notes say which points were used and why.

Expected values come from outside the code under test: the CubeSpec CSV's rows counted
with the ``csv`` module, the thinning rule's arithmetic, the generating models of the
synthetic FRFs, and the twin measured through the identify route. No timed assertions
(the polling loops have liveness bounds only).
"""

from __future__ import annotations

import csv
import json
import math
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from afmcore.errors import ParameterError
from afmcore.identification.frf import Frf, example_frf_path, load_frf_csv
from afmcore.identification.one_fit import AUTO_CANDIDATES, MAX_FIT_POINTS, fit_frf, thin_points
from afmcore.identification.order_selection import damped_pairs_in_band
from afmcore.models import ZpkModel
from afmtune.cli import main
from frontend.client import ApiClient
from frontend.client_fit import FitApi, run_job
from frontend.panels.model import fit_settings
from server.testing import make_app

API = "/api/v1"
#: the README's flags for the CubeSpec FRF (afmtune tune --frf … --poles 9 --zeros 9 …)
N_POLES, N_ZEROS, FMIN_HZ, FMAX_HZ = 9, 9, 5.0, 1250.0
REL = 1e-12


def _csv_rows_in_band(path, lo, hi) -> tuple[int, int]:
    """(all data rows, rows with lo ≤ f ≤ hi), read with the csv module (not afmcore)."""
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(line for line in fh if not line.startswith("#"))]
    freqs = [float(r[0]) for r in rows[1:] if r]
    return len(freqs), sum(lo <= f <= hi for f in freqs)


def _roots(pairs) -> list[complex]:
    return sorted((complex(re, im) for re, im in pairs), key=lambda z: (z.real, z.imag))


def _same_model(a: dict, b: dict) -> None:
    assert a["gain"] == pytest.approx(b["gain"], rel=REL)
    for key in ("zeros_hz", "poles_hz"):
        ra, rb = _roots(a[key]), _roots(b[key])
        assert len(ra) == len(rb)
        for x, y in zip(ra, rb, strict=True):
            assert abs(x - y) <= REL * abs(y), (key, x, y)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """One app for the module's TestClient tests, so its fit worker process (spawned on the
    first fit: a fresh interpreter importing the numeric stack) serves them all. No test
    here activates a fit (the cancelled job's activation is the one asserted not to
    happen), and those that read the active model assert it is the paper's first."""
    with TestClient(make_app(tmp_path_factory.mktemp("one-fit"))) as c:
        yield c


# --- one fit, three ways -------------------------------------------------------------------
def test_cli_api_and_dashboard_fit_the_example_to_the_same_model(client, capsys):
    path = example_frf_path()
    n_given, n_band = _csv_rows_in_band(path, FMIN_HZ, FMAX_HZ)
    assert (n_given, n_band) == (3200, 1594)
    stride = math.ceil(n_band / MAX_FIT_POINTS)  # the stated rule: every k-th point
    n_used = math.ceil(n_band / stride)
    assert (stride, n_used) == (2, 797)

    # 1. the CLI (its main function, as `afmtune fit` runs it)
    rc = main(["fit", str(path), "--poles", str(N_POLES), "--zeros", str(N_ZEROS),
               "--fmin", str(FMIN_HZ), "--fmax", str(FMAX_HZ), "--json"])  # fmt: skip
    out, _ = capsys.readouterr()
    assert rc == 0
    cli = json.loads(out)

    # 2. the REST route
    files = {"file": (path.name, path.read_bytes(), "text/csv")}
    form = {"n_poles": str(N_POLES), "n_zeros": str(N_ZEROS), "fmin_hz": str(FMIN_HZ),
            "fmax_hz": str(FMAX_HZ)}  # fmt: skip
    r = client.post(API + "/model/fit", files=files, data=form)
    assert r.status_code == 200, r.text
    rest = r.json()["fit"]

    # 3. the dashboard's call path: the panel's form from its widget values, the job API
    # through the dashboard's own client, followed as the panel follows it
    dash_form = fit_settings(False, N_POLES, N_ZEROS, FMIN_HZ, FMAX_HZ, False)
    fits = FitApi(ApiClient("http://testserver", http=client))
    st = run_job(fits, fits.start_fit(path.read_bytes(), path.name, dash_form), poll_s=0.1)
    assert st["state"] == "done", st
    dash = st["result"]["fit"]

    for other in (rest, dash):
        _same_model(cli, other)
        assert other["notes"] == cli["notes"]
        assert other["points"] == cli["points"]
    pts = cli["points"]
    assert (pts["given"], pts["in_band"], pts["used"], pts["stride"]) == (3200, 1594, 797, 2)
    assert cli["notes"][0].startswith("fitted on 797 of 3200 points given (1594 in the band")
    assert "every 2nd point of the band" in cli["notes"][0]
    # Eqs. 2-3 are reported on every point of the band, not only the fitted ones
    assert cli["n_points"] == 1594
    # the CubeSpec gain is negative (µm/V, drive → displacement): the polarity note says so
    assert cli["polarity"] == -1
    assert any(n.startswith("polarity: negative") for n in cli["notes"])


def test_the_dashboard_example_and_an_empty_order_leave_the_order_to_the_server():
    form = fit_settings(True, 4, 2, 0.0, 0.0, False)  # "Choose the order" ticked (default)
    assert "n_poles" not in form and "n_zeros" not in form
    assert "fmin_hz" not in form and "fmax_hz" not in form  # 0 = the file's own ends


# --- the order is chosen ---------------------------------------------------------------------
def test_identify_chooses_an_order_without_the_spurious_pair(tmp_path):
    """The twin measured through POST /model/identify with its defaults (no order): the
    chosen order has no complex pole pair with ζ > 0.5 inside 10–3000 Hz, where the old
    default 6/2 keeps one (≈ −465 ± 302j Hz in the run), and a lower median E_mag.

    Numbers from the run (2026-12-24): chosen 8/6, E_mag median 0.61 %, max 23 %;
    6/2: median 8.9 %, max 48 %. Tolerance: the chosen median below half the 6/2 one."""
    from server.scanner.sim import twin_available, twin_backend

    if not twin_available():
        pytest.skip("the digital twin (numba) is not importable")
    with TestClient(make_app(tmp_path, backend=twin_backend())) as c:
        r = c.post(API + "/model/identify", json={})
        assert r.status_code == 200, r.text
        out = r.json()
    fit = out["fit"]
    assert fit["order"]["chosen_by"] == "order_selection"
    lo, hi = fit["band_hz"]
    chosen = ZpkModel(fit["gain"], _roots(fit["zeros_hz"]), _roots(fit["poles_hz"]))
    assert damped_pairs_in_band(chosen, lo, hi, 0.5) == []
    # the old default order on the same measured FRF, through the same one fit
    frf = Frf.from_dict(out["frf"])
    old = fit_frf(frf, 6, 2)
    spurious = damped_pairs_in_band(old.model, lo, hi, 0.5)
    assert len(spurious) == 1 and abs(spurious[0] - complex(-465, 302)) < 0.1 * 554
    assert fit["e_mag_median"] < 0.5 * old.e_mag_median
    assert fit["n_poles"] >= 8  # room for the twin's extra 2.9 kHz mode


# --- jobs: progress and cancel ---------------------------------------------------------------
def _poll(c, job, until, bound_s=300.0):
    t_end = time.monotonic() + bound_s  # liveness bound, not a timing assertion
    while time.monotonic() < t_end:
        st = c.get(f"{API}/model/jobs/{job}").json()
        if until(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"job {job} never reached the state asked for: {st}")


def test_a_long_fit_shows_progress_and_cancel_stops_it_leaving_the_model(client):
    before = client.get(API + "/model").json()
    path = example_frf_path()
    files = {"file": (path.name, path.read_bytes(), "text/csv")}
    r = client.post(API + "/model/fit/jobs", files=files, data={"activate": "true"})
    assert r.status_code == 202, r.text
    job = r.json()["job"]
    # the order is chosen: one task per fold fit, 4 folds of every candidate
    n_candidates = sum(p // 2 + 1 for p in range(2, 13))  # zeros 0, 2, …, p
    assert n_candidates == len(AUTO_CANDIDATES) == 47
    st = _poll(client, job, lambda s: s["stage"] == "select" and s["done"] >= 2)
    assert st["state"] == "running" and st["total"] == 4 * n_candidates
    assert 0 < st["fraction"] < 1
    # a second job waits for none: one at a time
    busy = client.post(API + "/model/fit/jobs", files=files, data={})
    assert busy.status_code == 409 and busy.json()["running_job"] == job
    pid = client.app.state.fit_worker.pid
    assert pid is not None
    r = client.delete(f"{API}/model/jobs/{job}")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    with pytest.raises(ProcessLookupError):  # the worker that ran it is gone
        import os

        os.kill(pid, 0)
    after = client.get(API + "/model").json()
    assert after["source"] == before["source"] == "paper"
    assert after["profile"] == before["profile"]
    # a finished job is forgotten by a second DELETE
    assert client.delete(f"{API}/model/jobs/{job}").status_code == 200
    assert client.get(f"{API}/model/jobs/{job}").status_code == 404


def test_bad_input_in_a_job_names_the_line_and_column_and_changes_nothing(client):
    bad = b"freq_hz,re,im\n10,1,0\n20,abc,0\n30,1,0\n"
    r = client.post(API + "/model/fit/jobs", files={"file": ("bad.csv", bad, "text/csv")},
                    data={"n_poles": "1", "n_zeros": "0", "activate": "true"})  # fmt: skip
    assert r.status_code == 202
    st = _poll(client, r.json()["job"], lambda s: s["state"] != "running")
    assert st["state"] == "failed"
    (d,) = st["error_detail"]
    assert (d["loc"], d["line"], d["column"]) == (["body", "file"], 3, "re")
    assert client.get(API + "/model").json()["source"] == "paper"
    # half an order is refused naming the missing field, sync and as a job
    path = example_frf_path()
    files = {"file": (path.name, path.read_bytes(), "text/csv")}
    r = client.post(API + "/model/fit", files=files, data={"n_poles": "4"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "n_zeros"]


# --- the rule and the notes ------------------------------------------------------------------
def test_thinning_rule_every_kth_point_of_the_band():
    f = np.linspace(1.0, 2500.0, 2500)
    frf = Frf(f, 1.0 / (1.0 + 1j * f / 100.0))
    band, used, pts = thin_points(frf, 10.0, 2010.0)
    assert len(band) == 2001 and pts.stride == 3 and len(used) == 667  # ceil(2001/3)
    np.testing.assert_array_equal(used.freq_hz, band.freq_hz[::3])
    assert pts.note.startswith("fitted on 667 of 2500 points given (2001 in the band 10–2010 Hz)")
    _, used, pts = thin_points(frf, None, 1000.0)
    assert len(used) == 1000 and pts.stride == 1 and pts.reason == "all of the band"
    with pytest.raises(ParameterError) as e:
        thin_points(frf, 3000.0, None)
    assert e.value.field == "fmin_hz"


def test_notes_name_right_half_plane_zeros_and_a_negative_polarity():
    """A known plant: one mode at 600 Hz (ζ 2 %), a real RHP zero at +900 Hz and negative
    DC gain −2; noise-free, log-spaced 10–3000 Hz."""
    p = 600 * complex(-0.02, math.sqrt(1 - 0.02**2))
    truth = ZpkModel(1.0, np.array([900.0 + 0j]), np.array([p, p.conjugate(), -1500.0 + 0j]))
    truth = ZpkModel(-2.0 / truth.dc_gain(), truth.zeros_hz, truth.poles_hz)
    f = np.geomspace(10, 3000, 300)
    res = fit_frf(Frf(f, truth.freqresp(f)), 3, 1)
    assert res.polarity == -1 and res.model.dc_gain() == pytest.approx(-2.0, rel=1e-6)
    (z,) = res.rhp_zeros_hz
    assert z.real == pytest.approx(900.0, rel=1e-6)
    assert any(n.startswith("right-half-plane zeros (non-minimum phase): 900") for n in res.notes)
    assert any(n.startswith("polarity: negative") for n in res.notes)
    assert res.notes[0] == "fitted on 300 of 300 points given: all of them"
    d = res.to_dict()
    assert d["rhp_zeros_hz"][0][0] == pytest.approx(900.0, rel=1e-6) and d["polarity"] == -1


def test_half_an_order_is_refused_naming_the_field():
    frf = load_frf_csv(example_frf_path())
    with pytest.raises(ParameterError) as e:
        fit_frf(frf, 4, None)
    assert e.value.field == "n_zeros"
    with pytest.raises(ParameterError) as e:
        fit_frf(frf, None, 2)
    assert e.value.field == "n_poles"


def test_with_no_order_all_three_choose_the_same_order_and_model(client, capsys, tmp_path):
    """The chosen order is the same rule everywhere: the paper's model (Eq. 1) with 1 %
    seeded complex noise at 120 log-spaced points, no order given, CLI / REST / dashboard."""
    from afmcore.identification.frf import write_frf_csv
    from afmcore.models import paper_scanner_model

    f = np.geomspace(10, 3000, 120)
    rng = np.random.default_rng(5)
    n = rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)
    path = tmp_path / "paper_noisy.csv"
    write_frf_csv(Frf(f, paper_scanner_model().freqresp(f) * (1 + 0.01 * n / np.sqrt(2))), path)
    assert main(["fit", str(path), "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    files = {"file": (path.name, path.read_bytes(), "text/csv")}
    r = client.post(API + "/model/fit", files=files, data={})
    assert r.status_code == 200, r.text
    rest = r.json()["fit"]
    fits = FitApi(ApiClient("http://testserver", http=client))
    form = fit_settings(True, 1, 0, 0.0, 0.0, False)
    st = run_job(fits, fits.start_fit(path.read_bytes(), path.name, form), poll_s=0.1)
    assert st["state"] == "done", st
    dash = st["result"]["fit"]
    assert cli["order"]["chosen_by"] == "order_selection"
    for other in (rest, dash):
        assert (other["n_poles"], other["n_zeros"]) == (cli["n_poles"], cli["n_zeros"])
        _same_model(cli, other)
        assert other["notes"] == cli["notes"] and other["order"] == cli["order"]
    # Eq. 1 has 6 poles and 2 zeros; the noise may let the rule take that or a neighbour
    assert 5 <= cli["n_poles"] <= 8
    assert cli["notes"][0] == "fitted on 120 of 120 points given: all of them"


def test_identify_job_on_the_live_scanner_chooses_the_order(tmp_path):
    from server.scanner.linear import LinearBackend

    with TestClient(make_app(tmp_path, backend=LinearBackend(noise_v=1e-4))) as c:
        body = {"fmin_hz": 20, "fmax_hz": 3000, "duration_s": 0.4}
        r = c.post(API + "/model/identify/jobs", json=body)
        assert r.status_code == 202, r.text
        assert r.json()["kind"] == "identify"
        st = _poll(c, r.json()["job"], lambda s: s["state"] != "running")
        assert st["state"] == "done", st
        fit = st["result"]["fit"]
        assert fit["order"]["chosen_by"] == "order_selection"
        assert fit["e_mag_median"] < 0.05  # 1e-4 V noise on a ~0.27 V/V plant
        assert st["result"]["activated"] is False
        assert c.get(API + "/model").json()["source"] == "paper"
        # half an order is refused before anything is measured
        r = c.post(API + "/model/identify/jobs", json={**body, "n_poles": 6})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "n_zeros"]


def test_damping_rule_counts_only_heavily_damped_complex_pairs_in_the_band():
    """ζ = −Re p / |p| by hand: −465 ± 302j → 465/554.5 = 0.839 (counted); −5 ± 486j →
    0.0103; −300 ± 400j → 0.6 but |p| = 500 Hz; real −1000 Hz is no pair."""
    pair = complex(-465, 302)
    m = ZpkModel(
        1.0,
        np.zeros(0, complex),
        np.array([pair, pair.conjugate(), -5 + 486j, -5 - 486j, -300 + 400j, -300 - 400j, -1000]),
    )
    assert damped_pairs_in_band(m, 10.0, 3000.0, 0.5) == [pair, complex(-300, 400)]
    assert damped_pairs_in_band(m, 10.0, 3000.0, 0.7) == [pair]  # 0.6 < 0.7 < 0.839
    assert damped_pairs_in_band(m, 10.0, 520.0, 0.5) == [complex(-300, 400)]  # |pair| 554 Hz
