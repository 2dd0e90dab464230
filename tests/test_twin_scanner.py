"""Streaming API of the digital twin: line-by-line frames, changes between lines, stopping,
continuity of state, determinism."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from afmcore.feedback import paper_design
from afmcore.inversion import InversionWeights
from afmcore.twin import SATURATION_KEYS, TwinEngine, TwinScanner, default_twin_profile

FAST = dict(scan_size_um=2.4, scan_rate_hz=150.0, pixels=32, settle_s=0.02)


def test_scan_frame_yields_one_line_per_row_with_the_documented_fields():
    sc = TwinScanner(mode="inv", seed=1, **FAST)
    lines = list(sc.scan_frame())
    assert [ln.index for ln in lines] == list(range(32))
    ln = lines[5]
    n = ln.n_samples
    assert n == round(1e5 / 150)
    for arr in (ln.x_um, ln.x_opt_um, ln.error_um, ln.u_v, ln.x_sensor_um, ln.t_s):
        assert arr.shape == (n,)
    assert np.allclose(ln.error_um, ln.x_opt_um - ln.x_um)
    assert ln.deflection_row_v.shape == (32,)
    assert ln.t_s[0] == pytest.approx(ln.t0_s)
    assert lines[6].t0_s == pytest.approx(ln.t0_s + n / 1e5)  # lines follow without a gap
    assert set(ln.saturation) == set(SATURATION_KEYS)
    assert ln.metrics_so_far["lines"] == 6
    assert ln.metrics_so_far["e_max_pct"] == pytest.approx(max(x.e_max_pct for x in lines[:6]))
    assert ln.metrics.e_max_pct == pytest.approx(ln.e_max_pct)
    assert 0 < ln.e_max_pct < 3
    d = ln.to_dict(decimate=10)
    assert len(d["x_um"]) == len(ln.x_um[::10]) and d["metrics"]["e_max_pct"] > 0
    fr = sc.last_frame
    assert fr.complete and fr.lines == 32 and fr.image_v.shape == (32, 32)
    assert np.all(np.isfinite(fr.image_v))
    assert fr.distortion["correlation"] > 0.8
    # Eq. 13 by hand on this frame alone: (V − mean V) / max |V|
    v = fr.image_v
    np.testing.assert_allclose(fr.normalized, (v - v.mean()) / np.max(np.abs(v)), rtol=1e-12)


def test_changes_between_lines_stop_event_and_close():
    sc = TwinScanner(mode="inv", seed=2, **FAST)
    stop = threading.Event()

    def before(i, scanner):
        if i == 4:
            return {"mode": "dc"}
        if i == 6:
            return {"design": paper_design(kc=0.8), "cutoff_hz": 500.0}
        if i == 8:
            return {"scan_rate_hz": 100.0}
        if i == 10:
            stop.set()
        return None

    lines = list(sc.scan_frame(stop=stop, before_line=before))
    assert len(lines) == 10
    assert [ln.mode for ln in lines[3:6]] == ["inv", "dc", "dc"]
    assert lines[8].scan_rate_hz == pytest.approx(100.0) and lines[7].scan_rate_hz > 140
    assert lines[8].n_samples == 1000
    fr = sc.last_frame
    assert not fr.complete and fr.lines == 10 and fr.modes == ["inv", "dc"]
    assert np.all(np.isnan(fr.image_v[10:])) and np.all(np.isfinite(fr.image_v[:10]))
    assert sc.mode == "dc" and sc.cutoff_hz == 500.0 and sc.design.kc == 0.8
    # settable attributes apply at the next line; closing the generator ends the frame
    gen = sc.scan_frame()
    first = next(gen)
    sc.mode = "inv"
    sc.weights = InversionWeights(cutoff_hz=650.0, transition_hz=100.0)
    second = next(gen)
    gen.close()
    assert first.mode == "dc" and second.mode == "inv"
    assert sc.last_frame.lines == 2 and sc.weights.transition_hz == 100.0
    # frame-level settings wait for the next frame; impossible settings raise at once
    sc.update(pixels=16)
    assert sc.pixels == 32
    assert next(sc.scan_frame()).deflection_row_v.shape == (16,)
    with pytest.raises(ValueError):
        sc.update(mode="open")
    with pytest.raises(ValueError):
        sc.update(scan_rate_hz=5000.0)  # 20 samples per line < 2·pixels


def test_state_is_continuous_across_segments():
    prof = default_twin_profile()
    n = 1500
    rng = np.random.default_rng(0)
    x_opt = np.cumsum(rng.standard_normal(2 * n)) * 1e-3
    u_ff = x_opt / prof.scanner.g_position.dc_gain()
    # one long segment reads the noise table contiguously, two segments from two offsets,
    # so compare with the sensor noise off
    from dataclasses import replace

    from afmcore.twin import SensorParams

    quiet = replace(prof, sensor=SensorParams(noise_nm=0.0))
    a = TwinEngine(quiet, paper_design(), np.random.default_rng(5))
    b = TwinEngine(quiet, paper_design(), np.random.default_rng(5))
    whole = a.run(x_opt, u_ff, fb=True)
    p1 = b.run(x_opt[:n], u_ff[:n], fb=True)
    p2 = b.run(x_opt[n:], u_ff[n:], fb=True)
    assert np.array_equal(whole.x_um, np.concatenate([p1.x_um, p2.x_um]))
    assert np.array_equal(whole.u_v, np.concatenate([p1.u_v, p2.u_v]))
    assert b.t_s == pytest.approx(2 * n / prof.sample_rate_hz)
    # a K_C change keeps the controller state (only the output gain changes)
    st = b.cst.copy()
    b.set_design(paper_design(kc=0.5))
    assert np.array_equal(b.cst, st)


def test_identical_output_for_a_fixed_seed():
    def run(seed):
        sc = TwinScanner(mode="inv", seed=seed, **FAST)
        lines = list(sc.scan_frame(max_lines=6))
        return np.concatenate([ln.x_sensor_um for ln in lines]), sc.last_frame.image_v[:6]

    x1, im1 = run(3)
    x2, im2 = run(3)
    x3, im3 = run(4)
    assert np.array_equal(x1, x2) and np.array_equal(im1, im2)
    assert not np.array_equal(x1, x3)
    g = np.random.default_rng(9)
    a = TwinScanner(mode="dc", rng=g, **FAST).steady_state_line()
    b = TwinScanner(mode="dc", rng=np.random.default_rng(9), **FAST).steady_state_line()
    assert np.array_equal(a.x_sensor_um, b.x_sensor_um)


def test_saturation_is_reported_per_line_and_in_total():
    from dataclasses import replace

    from afmcore.twin import AmplifierParams

    prof = replace(default_twin_profile(), amplifier=AmplifierParams(v_min=-0.2, v_max=0.2))
    sc = TwinScanner(prof, mode="dc", seed=1, **FAST)
    lines = list(sc.scan_frame(max_lines=4))
    per_line = [ln.saturation["drive_clip"] for ln in lines]
    assert all(c > 0 for c in per_line)
    clipped = [int(np.count_nonzero(np.abs(ln.u_v) >= 0.2 - 1e-12)) for ln in lines]
    assert per_line == clipped
    assert sc.last_frame.saturation["drive_clip"] == sum(per_line)
    assert lines[-1].saturation_total["drive_clip"] >= sum(per_line)


def test_loop_recovers_after_an_unstable_gain_excursion():
    # the true loop is unstable above K_C ≈ 1.70 (the model says ≈ 3): the drive clips at
    # the rails, every clipped sample is counted, and back at K_C = 1 the scan recovers
    sc = TwinScanner(mode="inv", scan_rate_hz=90.0, pixels=32, seed=0, imaging=False)
    sc.update(design=paper_design(kc=2.5))
    bad = sc.acquire_frame()
    assert bad.saturation["drive_clip"] > 0 and bad.metrics["e_rms_pct"] > 20
    sc.update(design=paper_design(kc=1.0))
    sc.acquire_frame()
    good = sc.acquire_frame()
    assert good.saturation["drive_clip"] == 0
    assert good.metrics["e_max_pct"] < 3
