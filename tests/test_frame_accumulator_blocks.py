"""The x frame's fast path: a batch of lines accumulated at once (FrameAccumulator.add_block)
is the frame of the lines added one by one, the one-pass error statistics of
measure_batch are numpy's, and the runner hands back its last plan for the same inputs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from afmcore.errors import ParameterError
from afmcore.pipeline.measure import measure_batch
from afmcore.pipeline.runner import FrameAccumulator
from afmcore.twin.scanner import TwinScanner


@pytest.fixture(scope="module")
def played():
    """Two batches of a short frame (5 + 3 lines, 16 pixels) of the twin, each line with
    an image row (made up: the twin's sample takes seconds to generate, and the rows are
    only copied)."""
    sc = TwinScanner(mode="inv", scan_rate_hz=150.0, seed=3, pixels=16, imaging=False)
    raster = sc.scan
    rng = np.random.default_rng(1)
    out = []
    for first, k in ((0, 5), (5, 3)):
        p = sc._run(raster, first, k, False)
        p.keep(k)
        rows = rng.standard_normal((k, 16))
        out.append(replace(p, measured=replace(p.measured, row_v=rows)))
    return raster, out


def _frame_state(f: FrameAccumulator) -> tuple:
    return (f.lines, f.e_max_pct, f.e_rms_pct, f.metrics, f.modes, f.saturation, f._n, f._ss)


def test_add_block_is_add_line_by_line_bit_for_bit(played):
    raster, batches = played
    by_line, by_block = FrameAccumulator(raster), FrameAccumulator(raster)
    for p in batches:
        for j in range(p.lines):
            by_line.add(p, j)
        by_block.add_block(p)
    assert by_block.lines == 8 and by_block.modes == ["inv"]
    assert _frame_state(by_block) == _frame_state(by_line)
    assert np.array_equal(by_block.image, by_line.image, equal_nan=True)
    assert np.isnan(by_block.image[8:]).all() and not np.isnan(by_block.image[:8]).any()
    # against the lines themselves (Eqs. 14–15 over the frame)
    e_max = [v for p in batches for v in p.measured.e_max_pct.tolist()]
    assert by_block.e_max_pct == max(e_max)
    ss = sum(v for p in batches for v in p.measured.e_sumsq_norm.tolist())
    n = 8 * batches[0].drive.samples_per_line
    assert by_block.e_rms_pct == pytest.approx(100 * math.sqrt(ss / n), rel=1e-12)


def test_add_block_of_a_prefix_and_a_nan_line(played):
    raster, batches = played
    p = batches[0]
    m = p.measured
    e_nan = m.e_max_pct.copy()
    e_nan[1] = np.nan  # add() skips a NaN e_max (a failed comparison); so must add_block
    q = replace(p, measured=replace(m, e_max_pct=e_nan))
    by_line, by_block = FrameAccumulator(raster), FrameAccumulator(raster)
    for j in range(3):
        by_line.add(q, j)
    by_block.add_block(q, 3)
    by_block.add_block(q, 0)  # nothing
    assert _frame_state(by_block) == _frame_state(by_line)
    assert by_block.lines == 3 and by_block.e_max_pct == max(e_nan[0], e_nan[2])
    assert np.array_equal(by_block.image, by_line.image, equal_nan=True)
    before = _frame_state(by_block)
    for bad in (-1, 6, 2.0, True):
        with pytest.raises(ParameterError) as ei:
            by_block.add_block(q, bad)
        assert ei.value.field == "k"
    assert _frame_state(by_block) == before  # refused: nothing added


def test_measure_batch_stats_are_numpys():
    """max|e| bit for bit, Σe² within rounding, NaN and inf carried as numpy carries them."""
    sc = TwinScanner(mode="fb", scan_rate_hz=150.0, seed=2, pixels=16, imaging=False)
    d = sc.line_drive()
    n = d.samples_per_line
    rng = np.random.default_rng(0)
    xh = d.x_ref_v / 0.053 / 18.9 + 1e-3 * rng.standard_normal((4, n))
    xh[2, 7] = np.nan
    xh[3, n - 1] = np.inf
    m = measure_batch(d, xh, sensor_um_per_v=18.9, resonance_hz=486.0)
    err = d.x_opt_um - xh * 18.9
    a = np.ptp(d.x_opt_um)
    with np.errstate(invalid="ignore"):
        want_max = 100.0 * np.abs(err).max(axis=1) / a
        want_rms = 100.0 * np.sqrt(np.einsum("ij,ij->i", err, err) / n) / a
    assert np.array_equal(m.e_max_pct, want_max, equal_nan=True)
    assert np.isnan(m.e_max_pct[2]) and np.isnan(m.e_rms_pct[2]) and np.isinf(m.e_max_pct[3])
    np.testing.assert_allclose(m.e_rms_pct[:2], want_rms[:2], rtol=1e-13, atol=0)
    assert np.array_equal(m.error_um, err, equal_nan=True)  # formed on access, as before


def test_runner_hands_back_its_last_plan(played):
    sc = TwinScanner(mode="inv", scan_rate_hz=150.0, seed=3, pixels=16, imaging=False)
    kw = dict(
        model=sc._model(),
        reference_scale=sc.profile.scanner.reference_scale,
        mode="inv",
        weights=sc.weights,
        raster=sc.scan,
    )
    a = sc.runner.plan(**kw)
    asked = sc.planner.hits + sc.planner.misses
    assert sc.runner.plan(**kw) is a  # the same objects: not asked again
    assert sc.planner.hits + sc.planner.misses == asked
    b = sc.runner.plan(**{**kw, "mode": "fb"})
    assert b is not a and b.mode == "fb" and sc.planner.misses == asked + 1
    assert sc.runner.plan(**kw) is a and sc.planner.hits >= 1  # back: the planner's cache
