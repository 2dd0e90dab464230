"""The 3-axis frame reads the x twin per compiled batch (TwinScanner.scan_frame_blocks)
and gives bit for bit the frame, the z engine and the x twin of reading it line by line
(scan_frame's LineResults); the feedforward's compiled inverse (DUCC0 through
rocket-fft) is scipy.fft's rfft/irfft path to rounding."""

from __future__ import annotations

import numpy as np

from afmcore.twin.sample import CollagenSample
from afmcore.twin.scanner import TwinScanner
from afmcore.zaxis.loop import ZLoopSettings, z_pi_design
from afmcore.zaxis.sim import ConstantForceScan, ZEngine


class _LinesOnly:
    """A TwinScanner seen without scan_frame_blocks: the frame path falls back to the
    line-by-line scan_frame (the reference)."""

    def __init__(self, xs):
        self._xs = xs
        self.scan = xs.scan

    def sample(self):
        return self._xs.sample()

    def scan_frame(self, stop=None, max_lines=None):
        return self._xs.scan_frame(stop=stop, max_lines=max_lines)


def _run(wrap, ahead, keep):
    # a small rough surface over the scan: what is tested is where x comes from
    h = np.random.default_rng(3).normal(0.0, 10.0, (80, 80))
    traced = CollagenSample(h, -2.0, -2.0, 0.05, 2.4)
    xs = TwinScanner(mode="inv", scan_rate_hz=150.0, imaging=False, seed=2, pixels=20)
    eng = ZEngine(
        settings=ZLoopSettings(z_pi_design(ki=3600.0, notch_hz=8000.0), 90.0, "both"),
        rng=np.random.default_rng(7),
    )
    scan = ConstantForceScan(_LinesOnly(xs) if wrap else xs, eng, traced=traced, x_ahead=ahead)
    frames = [scan.scan_frame(keep_lines=keep), scan.scan_frame(max_lines=13)]
    return frames, eng, xs


def test_the_frame_from_x_blocks_is_the_line_by_line_frame_bit_for_bit():
    ref_frames, ref_eng, ref_xs = _run(wrap=True, ahead=False, keep=False)
    assert [f.topography_nm.shape[0] for f in ref_frames] == [20, 13]
    for ahead, keep in ((False, False), (True, False), (False, True)):
        frames, eng, xs = _run(wrap=False, ahead=ahead, keep=keep)
        for a, b in zip(frames, ref_frames, strict=True):
            for name in ("topography_nm", "error_nm", "force_error_nn"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), (name, ahead, keep)
            assert a.metrics == b.metrics and a.per_line == b.per_line
            assert a.line_rate_hz == b.line_rate_hz
        # the z engine and the x twin end as the line-by-line run's
        assert eng.samples == ref_eng.samples and np.array_equal(eng.states, ref_eng.states)
        assert eng.rng.bit_generator.state == ref_eng.rng.bit_generator.state
        assert xs.engine.samples == ref_xs.engine.samples and xs.t_s == ref_xs.t_s
        assert np.array_equal(xs.engine.states, ref_xs.engine.states)
        assert xs.last_frame.metrics == ref_xs.last_frame.metrics
        assert xs.last_frame.lines == 13 and xs.frame_index == ref_xs.frame_index == 2


def _close(a, b) -> bool:
    """Equal to rounding: within 1e-13 of the largest value (two FFT implementations,
    DUCC0 and scipy.fft's pocketfft, differ by ~3e-16)."""
    return bool(np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b)))


def test_the_compiled_inverse_is_scipy_fft_path_to_rounding():
    from afmcore.zaxis import feedforward as F
    from afmcore.zaxis.physics import ZTwinParams

    rng = np.random.default_rng(1)
    for n in (667, 500, 5, 4):
        ff = F.FeedforwardState(ZTwinParams(), "both")
        d = rng.normal(0.0, 30.0, n)
        d[1] = -0.0
        a = ff.inverse(d)
        b = F.inverse_drive_v(d, ff.params)  # scipy.fft's complex rfft/irfft
        assert _close(a, b), n
        # a strided or non-float64 line is taken as its contiguous float64 copy
        strided = np.repeat(d, 2)[::2]
        assert ff.inverse(strided).tobytes() == a.tobytes()
        assert n < 100 or np.any(a != 0.0)  # (a 4- or 5-sample line has no band to invert)


def test_the_kept_line_filter_is_the_filter_designed_anew_and_follows_the_length():
    """FeedforwardState takes its filter from the per-(params, length) store: the same
    numbers (to rounding: DUCC0's FFT, scipy.fft's) as inverse_drive_v with a filter
    designed for the line, and the same bits in every state; read-only and shared
    by the states; a length change to n + 1 (same len(G_opt): 666 → 667) or to another
    params gets that line's filter."""
    from dataclasses import replace

    from afmcore.zaxis import feedforward as F
    from afmcore.zaxis.physics import ZTwinParams

    p = ZTwinParams()
    rng = np.random.default_rng(2)
    a, b = F.FeedforwardState(p, "both"), F.FeedforwardState(ZTwinParams(), "both")
    for n in (666, 667, 666):
        d = rng.normal(0.0, 30.0, n)
        fresh = F.inverse_drive_v(d, p, g_opt=F.inverse_filter(n, p))
        assert a.inverse(d).tobytes() == b.inverse(d).tobytes(), n
        assert _close(a.inverse(d), fresh), n
    assert a._g is b._g and not a._g.flags.writeable and not a._neg_g.flags.writeable
    other = replace(p, piezo=replace(p.piezo, delay_s=p.piezo.delay_s + 3e-5))  # 3 samples more
    c = F.FeedforwardState(other, "both")
    d = rng.normal(0.0, 30.0, 666)
    assert _close(c.inverse(d), F.inverse_drive_v(d, other))
    assert not np.array_equal(c.inverse(d), a.inverse(d))
