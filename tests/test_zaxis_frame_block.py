"""The fused frame path (:meth:`ConstantForceScan.scan_frame`: one compiled
``kernel.frame_block`` call per x block, feedforward FFTs inside) against the server's
per-line path (:meth:`afmcore.zaxis.device.TwinZAxis.run_line` over the same x lines:
``ZEngine.run_line`` and ``FeedforwardState`` line by line, Python between lines): the
same image rows to 1e-12 relative, the same counters, contact-lost samples and stopped
lines, in every feedforward mode — with a tall step that trips the force limit mid-frame
(the lines after the trip run stopped, and the frame still has every line)."""

from __future__ import annotations

import numpy as np
import pytest

from afmcore.twin.sample import CollagenSample
from afmcore.zaxis import kernel as K
from afmcore.zaxis.device import TwinZAxis
from afmcore.zaxis.loop import FEEDFORWARD_MODES, ZLoopSettings, z_pi_design
from afmcore.zaxis.physics import ZTwinParams
from afmcore.zaxis.safety import ZSafety
from afmcore.zaxis.sim import ConstantForceScan, ZEngine, _XLine

PIXELS = 16
LINES = 12
N = 667
STEP_LINE = 7  # the first line whose y is over the step


class _Raster:
    pixels = PIXELS


def _sample() -> CollagenSample:
    """A rough 60 × 60 grid (x, y from −1.5 µm, 50 nm pitch) with a 400 nm step up
    (12 nN on the 0.03 N/m lever, twice the 6 nN force limit) over x ≥ 0 from
    y = −0.25 µm: line 7 (y = −0.15 µm) runs onto it half-way."""
    h = np.random.default_rng(3).normal(0.0, 5.0, (60, 60))
    h[25:, 30:] += 400.0
    return CollagenSample(h, -1.5, -1.5, 0.05, 2.4)


class _StubX:
    """Triangular x lines (the true x lagging the plan a little), a new plan object
    every 5 lines (the "both" mode's plan change), y stepping 0.15 µm per line."""

    scan = _Raster()

    def __init__(self, traced):
        self._traced = traced

    def sample(self):
        return self._traced

    def lines(self):
        t = np.arange(N) / N
        plan = None
        for i in range(LINES):
            if i % 5 == 0:
                plan = (1.0 + 0.01 * i) * 1.2 * (1.0 - 2.0 * np.abs(2.0 * t - 1.0))
            yield plan + 0.002 * np.sin(40.0 * t + i), -1.2 + 0.15 * i, plan

    def scan_frame(self, stop=None, max_lines=None):
        for x, y, plan in self.lines():
            yield _XLine(x, y, plan, 150.0)


def _settings(mode):
    return ZLoopSettings(z_pi_design(ki=3600.0, notch_hz=8000.0), 90.0, mode)


def _per_line(mode, traced, stub):
    """The server's path: TwinZAxis.run_line per line, rows stacked."""
    zx = TwinZAxis(ZTwinParams(), ZSafety(), rng=np.random.default_rng(7), settle_lines=2)
    zx.configure(_settings(mode))
    zx.begin_frame()
    rows, results = [], []
    for x, y, plan in stub.lines():
        surf = np.empty(N)
        K.surface_line(traced.height_nm, traced.x0_um, traced.y0_um, traced.dx_um, x, y, surf)
        res = zx.run_line(surf, x, plan, N // 2, PIXELS)
        rows.append([res.rows[c] for c in ("topography", "error", "force")])
        results.append(res)
    return np.array(rows).transpose(1, 0, 2), results, zx.engine


@pytest.mark.parametrize("mode", FEEDFORWARD_MODES)
def test_the_fused_block_frame_is_the_servers_per_line_frame(mode):
    traced = _sample()
    stub = _StubX(traced)
    eng = ZEngine(ZTwinParams(), _settings(mode), ZSafety(), rng=np.random.default_rng(7))
    fr = ConstantForceScan(stub, eng).scan_frame()
    ref, results, ref_eng = _per_line(mode, traced, stub)
    assert fr.topography_nm.shape == (LINES, PIXELS)  # the trip did not end the frame
    for got, want in zip((fr.topography_nm, fr.error_nm, fr.force_error_nn), ref, strict=True):
        assert np.max(np.abs(got - want)) <= 1e-12 * np.max(np.abs(want))
    for i, (m, res) in enumerate(zip(fr.per_line, results, strict=True)):
        assert m["counts"] == res.line.counts, i
        assert m["contact_lost_samples"] == res.metrics["contact_lost_samples"], i
        assert m["force_error_max_nN"] == pytest.approx(
            res.metrics["force_error_max_nN"], rel=1e-12, abs=1e-12
        ), i
    # the step tripped the force limit in line 7; every line from there on is stopped
    stopped = [m["stopped_lines"] for m in fr.per_line]
    assert stopped == [0] * STEP_LINE + [1] * (LINES - STEP_LINE)
    assert [r.stop_index >= 0 for r in results] == [bool(s) for s in stopped]
    assert results[STEP_LINE].stop_reason == "force limit"
    assert fr.metrics["counts"]["force_limit_trips"] == 1
    assert fr.metrics["stopped_lines"] == LINES - STEP_LINE
    # and the engines end alike: state, counters, samples, noise generator
    assert np.array_equal(eng.counts, ref_eng.counts) and eng.samples == ref_eng.samples
    np.testing.assert_allclose(eng.states, ref_eng.states, rtol=1e-12, atol=1e-12)
    assert eng.rng.bit_generator.state == ref_eng.rng.bit_generator.state
