"""Fig. 4 at a new K_C before the gate answers (``frontend.plots.kc_preview``): the
curves scaled from the active analysis equal the server's own analysis of the loop at that
K_C (``POST /analysis``, computed from the model by afmcore), and it claims no margins."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from frontend.plots import fig4_specs, kc_preview
from server.testing import make_app


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with TestClient(make_app(tmp_path_factory.mktemp("kcpreview"))) as c:
        yield c


def _bode(a: dict) -> dict:
    return {k: np.asarray(v, dtype=float) for k, v in a["bode"].items()}


@pytest.mark.parametrize("factor", [0.3, 0.9, 1.7, 4.0])
def test_preview_curves_are_the_servers_at_that_kc(api, factor):
    active = api.get("/api/v1/analysis").json()
    kc0 = active["controller"]["kc"]
    kc1 = kc0 * factor
    want = api.post("/api/v1/analysis", json={**active["controller"], "kc": kc1})
    # a high K_C may be refused (409) with the proposal's analysis: the curves still hold
    body = want.json()
    ref = body if want.status_code == 200 else (body.get("analysis") or body.get("proposal"))
    assert ref is not None and ref["kc"] == pytest.approx(kc1)
    got = kc_preview(active, kc1)
    assert got is not None and got["preview"] is True
    g, r = _bode(got), _bode(ref)
    np.testing.assert_array_equal(g["freq_hz"], r["freq_hz"])
    for key in ("open_loop_mag_db", "closed_loop_mag_db"):
        np.testing.assert_allclose(g[key], r[key], rtol=0, atol=1e-8, err_msg=key)
    np.testing.assert_allclose(g["open_loop_phase_deg"], r["open_loop_phase_deg"], atol=1e-9)
    # the server unwraps ∠T from its first point as the preview does
    np.testing.assert_allclose(g["closed_loop_phase_deg"], r["closed_loop_phase_deg"], atol=1e-7)
    # no margins claimed, so Fig. 4 draws no margin marks for the preview
    assert got["gain_margin_db"] is None and got["phase_margin_deg"] is None
    specs = fig4_specs(got, keys=["open_loop_mag_db"])
    assert specs["open_loop_mag_db"] is not None


@pytest.mark.parametrize(
    "analysis, kc",
    [
        (None, 1.0),
        ({}, 1.0),
        ({"kc": 1.0}, 1.0),  # no Bode arrays
        (
            {
                "kc": 0.0,
                "bode": {
                    "freq_hz": [1, 2],
                    "open_loop_mag_db": [0, 0],
                    "open_loop_phase_deg": [0, 0],
                },
            },
            1.0,
        ),  # fmt: skip
        (
            {
                "kc": 1.0,
                "bode": {
                    "freq_hz": [1, 2],
                    "open_loop_mag_db": [0, 0],
                    "open_loop_phase_deg": [0, 0],
                },
            },
            float("nan"),
        ),  # fmt: skip
        (
            {
                "kc": 1.0,
                "bode": {"freq_hz": [1, 2], "open_loop_mag_db": [0], "open_loop_phase_deg": [0, 0]},
            },
            2.0,
        ),  # fmt: skip
    ],
)
def test_no_preview_without_what_it_needs(analysis, kc):
    assert kc_preview(analysis, kc) is None
