"""What the twin must show with its default profile: the paper's trends in
Tables 1–2 and Figs. 5–6, and the reproduction's outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from afmtune.images import write_png
from afmtune.reports.twin import format_twin_report, run_twin_reproduction

RATES = [5.0, 30.0, 50.0, 90.0, 150.0]


@pytest.fixture(scope="module")
def rep(tmp_path_factory):
    out = tmp_path_factory.mktemp("twin")
    return run_twin_reproduction(out_dir=out, fast=True, write_image=write_png), out


def _col(table, mode, key="e_max_pct"):
    return [row[mode][key] for row in table]


def test_table1_dc_error_grows_to_about_30_percent_and_inv_stays_below_3(rep):
    r, _ = rep
    t1 = r["table1"]
    assert [row["scan_rate_hz"] for row in t1] == RATES
    dc = _col(t1, "dc")
    inv = _col(t1, "inv")
    assert 0.5 < dc[0] < 5.0  # a few % at 5 Hz …
    assert 20.0 < dc[-1] < 45.0  # … about 30 % at 150 Hz
    assert all(b > a for a, b in zip(dc, dc[1:], strict=False))
    assert all(0 < v <= 3.0 for v in inv)
    # the twin is not the model: even the true-position INV error is above zero
    assert all(v > 0.05 for v in _col(t1, "inv", "e_max_true_pct"))
    # feedforward beats the DC-gain approach at every rate, increasingly so
    assert all(i < d for i, d in zip(inv, dc, strict=True))
    assert dc[-1] / inv[-1] > 8


def test_table2_hysteresis_dominates_dc_at_5hz_and_inv_stays_below_1p5_to_50hz(rep):
    r, _ = rep
    t2 = r["table2"]
    dc = _col(t2, "dc")
    inv = _col(t2, "inv")
    t1_dc5 = r["table1"][0]["dc"]["e_max_pct"]
    assert dc[0] >= 3.0  # several % at 5 Hz …
    assert dc[0] > 2 * t1_dc5  # … much more than at 2.4 µm (hysteresis grows with range)
    lin = r["linear_only_32um_5hz_dc"]["e_max_pct"]
    assert dc[0] - lin > lin  # most of it is hysteresis, not dynamics
    assert all(v <= 1.5 for v in inv[:3])  # 5, 30, 50 Hz
    assert inv[0] < dc[0] / 4


def test_dc_image_distortion_grows_with_rate_while_inv_stays_near_the_5hz_level(rep):
    r, _ = rep
    dc = [im["distortion"]["nrmse"] for im in r["images"] if im["mode"] == "dc"]
    inv = [im["distortion"]["nrmse"] for im in r["images"] if im["mode"] == "inv"]
    assert len(dc) == len(inv) == 5
    assert all(b > a for a, b in zip(dc[:4], dc[1:4], strict=False))
    assert dc[-1] > 4 * dc[0]
    # the paper: INV even at 150 Hz is similar to DC-gain at 5 Hz (Figs. 5a, 6d)
    assert max(inv) < 2 * dc[0]
    assert all(i < d for i, d in zip(inv[1:], dc[1:], strict=True))
    corr_dc = [im["distortion"]["correlation"] for im in r["images"] if im["mode"] == "dc"]
    assert corr_dc[0] > 0.9 and corr_dc[-1] < 0.7


def test_reproduction_schema_files_and_report(rep):
    r, out = rep
    assert r["source"] == "twin"
    for key in ("scanner", "table1", "table2", "images", "paper", "differences"):
        assert key in r
    m = r["table1"][2]["inv"]
    assert set(m) >= {"e_max_pct", "e_rms_pct", "e_s_db", "f_n_hz", "e_n_db"}
    assert r["paper"]["table1"][0]["dc"]["e_max_pct"] == 2.01
    assert r["paper"]["table2"][4]["dc"]["e_max_pct"] == 43.1
    assert {im["mode"] for im in r["images"]} == {"dc", "inv"}
    for im in r["images"]:
        assert set(im["distortion"]) >= {"nrmse", "correlation", "shift_nm"}
        assert im["file"] and (out / im["file"].split("/")[-1]).read_bytes()[:4] == b"\x89PNG"
    for name in (
        "table1.csv",
        "table2.csv",
        "images.csv",
        "same_cutoff.csv",
        "figs5_6.png",
        "truth.png",
    ):
        assert (out / name).exists()
    # 2 cutoffs × 9 rates × (INV, ILC), one header
    assert len((out / "same_cutoff.csv").read_text().splitlines()) == 1 + 2 * 9 * 2
    # the montage: a 14-pixel label strip above each row of panels, with text in it
    from PIL import Image

    mosaic = np.asarray(Image.open(out / "figs5_6.png"))
    tile = np.asarray(Image.open(out / r["images"][0]["file"].split("/")[-1]))
    h, w = tile.shape[:2]
    assert mosaic.shape[0] == 2 * (14 + h + 4) - 4
    for strip in (mosaic[:14, :w], mosaic[14 + h + 4 : 2 * 14 + h + 4, :w]):
        assert strip.min() < 128 and np.median(strip) == 255  # dark text on white
    on_disk = json.loads((out / "twin_reproduction.json").read_text())
    assert on_disk["table2"][0]["inv"]["e_max_pct"] == pytest.approx(
        r["table2"][0]["inv"]["e_max_pct"]
    )
    assert all(isinstance(s, str) and s for s in r["differences"])
    sc = r["scanner"]
    assert sc["discretization_check"]["max_abs_db"] < 0.5
    assert sc["kc_max_true"] < sc["kc_max_model"]
    text = format_twin_report(r)
    assert "Table 2" in text and "Where the twin and the paper differ" in text
    assert "INV and ILC at the same cutoff" in text and "What was tracked, Table 1" in text
    json.dumps(r)  # plain JSON types only
    assert np.isfinite(r["table1"][0]["dc"]["e_max_pct"])


def test_constant_force_table_beside_tables_1_2(rep):
    """Issue 21: the constant-force rows (rates × z feedforward), each measured in this run,
    the certificate's bound beside them, the CSV and the text table."""
    r, out = rep
    t = r["constant_force"]
    got = [(row["scan_rate_hz"], row["feedforward"]) for row in t["rows"]]
    assert got == [(rate, ff) for rate in (150.0, 300.0, 500.0) for ff in ("none", "both")]
    none150 = t["rows"][0]
    # at the paper's rate, feedback alone runs inside its own certificate
    assert none150["contact_lost_samples"] == 0 and not none150["diverged"]
    assert 0 < none150["force_error_max_nN"] <= none150["force_error_bound_nN"]
    assert t["certificates"][0]["contact_kept"]
    assert t["setpoint_nN"] == pytest.approx(0.03 * t["setpoint_nm"])
    assert any(p["path"] == "z.piezo.resonance_hz" for p in t["parameters"]["z_provenance"])
    assert t["parameters"]["coupling"].startswith("nominal")  # the stated ratio, said so
    csv_rows = (out / "constant_force.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + 6 and csv_rows[0].startswith("scan_rate_hz,x_mode,feedforward")
    text = format_twin_report(r)
    assert "Constant force (2.4 µm" in text and "F err max nN" in text
    assert "z.cantilever.spring_constant_n_per_m" in text  # its provenance row
