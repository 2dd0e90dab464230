"""The constant-force frame path (one compiled call per x block, buffers reused) gives bit for
bit the frame of the line-by-line reference (``keep_lines=True``: a :class:`ZLine` per
line through :meth:`ZEngine._run` and :class:`FeedforwardState`), in every feedforward
mode, also when the x plan or the line length changes inside the frame (the
feedforward's fallbacks)."""

from __future__ import annotations

import numpy as np
import pytest

from afmcore.twin.sample import CollagenSample
from afmcore.zaxis.loop import FEEDFORWARD_MODES, ZLoopSettings, z_pi_design
from afmcore.zaxis.sim import ConstantForceScan, ZEngine, _XLine


class _Raster:
    pixels = 32


class _StubX:
    """Lines of a triangular x scan (forward then back) over a fixed rough sample: line
    ``i`` has ``lengths[i]`` samples and, every ``plan_every`` lines, a new x plan object
    (the same values scaled), as a drive change would."""

    scan = _Raster()

    def __init__(self, lengths, plan_every):
        h = np.random.default_rng(3).normal(0.0, 10.0, (60, 60))
        self._traced = CollagenSample(h, -1.5, -1.5, 0.05, 2.4)
        self.lengths, self.plan_every = lengths, plan_every
        self.fail_at = -1

    def sample(self):
        return self._traced

    def scan_frame(self, stop=None, max_lines=None):
        plan = None
        for i, n in enumerate(self.lengths[:max_lines]):
            if i == self.fail_at:
                raise RuntimeError("the x twin failed")
            if plan is None or len(plan) != n or i % self.plan_every == 0:
                t = np.arange(n) / n
                plan = (1.0 + 0.01 * i) * 1.2 * (1.0 - 2.0 * np.abs(2.0 * t - 1.0))
            x = plan + 0.002 * np.sin(40.0 * t + i)  # the true x lags the plan a little
            yield _XLine(x, -1.2 + 0.15 * i, plan, 150.0)


def _engine(mode):
    return ZEngine(
        settings=ZLoopSettings(z_pi_design(ki=3600.0, notch_hz=8000.0), 90.0, mode),
        rng=np.random.default_rng(7),
    )


def _frame(mode, keep, lengths, plan_every):
    eng = _engine(mode)
    fr = ConstantForceScan(_StubX(lengths, plan_every), eng).scan_frame(keep_lines=keep)
    return fr, eng


@pytest.mark.parametrize("mode", FEEDFORWARD_MODES)
def test_the_frame_path_is_the_line_by_line_frame_bit_for_bit(mode):
    # 10 lines: the length changes at line 4 (new buffers, no previous line) and back at
    # line 7; a new plan object every 3 lines ("both" adds the new plan's coupling)
    lengths = [667] * 4 + [500] * 3 + [667] * 3
    (a, ea), (b, eb) = (_frame(mode, keep, lengths, 3) for keep in (False, True))
    assert a.topography_nm.shape == (10, 32)
    for name in ("topography_nm", "error_nm", "force_error_nn"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metrics == b.metrics and a.per_line == b.per_line
    assert ea.samples == eb.samples == 2 * 667 + sum(lengths)
    assert np.array_equal(ea.counts, eb.counts) and np.array_equal(ea.states, eb.states)
    # the noise offsets drawn in blocks leave the generator as the line-by-line draws
    assert ea.rng.bit_generator.state == eb.rng.bit_generator.state
    # the frames differ between modes (the feedforward reached the loop)
    if mode != "none":
        c, _ = _frame("none", False, lengths, 3)
        assert not np.array_equal(a.topography_nm, c.topography_nm)


def test_the_packed_state_is_the_named_arrays():
    """ZEngine's named state arrays are views of the packed vectors the frame path runs
    on, also after new settings change the controller's size."""
    eng = ZEngine(settings=ZLoopSettings(z_pi_design(ki=3000.0, notch_hz=8000.0), 50.0))
    eng.run_line(np.linspace(0.0, 5.0, 300))
    cst = eng.cst.copy()
    assert np.shares_memory(eng.cst, eng.states) and np.shares_memory(eng.fp, eng.coefs)
    eng.set_settings(ZLoopSettings(z_pi_design(ki=3000.0), 50.0))  # no notch: fewer sections
    assert eng.cst.shape[0] < cst.shape[0]
    assert np.shares_memory(eng.cst, eng.states) and np.shares_memory(eng.csec, eng.coefs)
    eng.set_settings(ZLoopSettings(z_pi_design(ki=3000.0), 60.0))  # same shape: state kept
    before = eng.cst.copy()
    eng.set_settings(ZLoopSettings(z_pi_design(ki=3100.0), 60.0))
    assert np.array_equal(eng.cst, before)


def test_a_frame_cut_short_leaves_the_engine_as_the_lines_it_ran():
    """The x twin failing at line 13 of 20: the error reaches the caller, and the engine
    (state, counters, samples, noise generator) is the line-by-line run's — also with
    the x twin in a worker thread (x_ahead: the lines before the error still run)."""
    engines = []
    for keep, ahead in ((False, False), (True, False), (False, True)):
        x = _StubX([667] * 20, 3)
        x.fail_at = 13
        eng = _engine("both")
        with pytest.raises(RuntimeError, match="x twin failed"):
            ConstantForceScan(x, eng, x_ahead=ahead).scan_frame(keep_lines=keep)
        engines.append(eng)
    b = engines[1]
    for a in (engines[0], engines[2]):
        assert a.samples == b.samples == 15 * 667
        assert np.array_equal(a.states, b.states) and np.array_equal(a.counts, b.counts)
        assert a.rng.bit_generator.state == b.rng.bit_generator.state
    # and the next draw is the same
    assert np.array_equal(engines[0]._noise(667), b._noise(667))


def test_the_x_twin_ahead_in_chunks_gives_the_same_frame():
    """x_ahead hands the x lines over in blocks (GROUP_LINES, cut at a new plan): a
    frame of 21 lines (a new plan every 5 lines) is the plain frame."""
    frames = []
    for ahead in (False, True):
        eng = _engine("both")
        frames.append(ConstantForceScan(_StubX([667] * 21, 5), eng, x_ahead=ahead).scan_frame())
    a, b = frames
    assert a.topography_nm.shape[0] == 21
    assert np.array_equal(a.topography_nm, b.topography_nm) and a.per_line == b.per_line


def test_the_compiled_inverse_is_the_scipy_fft_inverse_to_rounding():
    """FeedforwardState's inverse (compiled: numpy.fft in numba through rocket-fft, on
    DUCC0) gives inverse_drive_v's numbers (scipy.fft rfft → −G_opt·X → irfft) to
    rounding — within 1e-13 of the largest value (measured ~3e-16: two FFT
    implementations of the same algorithms) — for odd and even line lengths and any
    scale; and it leaves its input alone."""
    from afmcore.zaxis.feedforward import FeedforwardState, inverse_drive_v
    from afmcore.zaxis.physics import ZTwinParams

    p = ZTwinParams()
    rng = np.random.default_rng(0)
    for n in (4, 5, 16, 500, 667):
        ff = FeedforwardState(p, "both")
        for scale in (1e-3, 1.0, 1e3):
            d = scale * rng.standard_normal(n)
            keep = d.copy()
            a, b = ff.inverse(d), inverse_drive_v(d, p)
            assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b)), (n, scale)
            assert np.array_equal(d, keep)
    assert np.any(a != 0.0)
