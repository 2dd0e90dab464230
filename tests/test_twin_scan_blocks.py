"""TwinScanner.scan_frame_blocks: the frame's lines per compiled batch (the 3-axis twin's
x side) are scan_frame's lines bit for bit, and the scanner ends in the same state."""

from __future__ import annotations

import numpy as np
import pytest

from afmcore.errors import ParameterError
from afmcore.twin.scanner import TwinScanner


def _scanner():
    return TwinScanner(mode="inv", scan_rate_hz=150.0, imaging=False, seed=5, pixels=24)


@pytest.fixture(scope="module")
def line_by_line():
    """Two frames of scan_frame (LineResult per line) and the scanner after them."""
    xs = _scanner()
    frames = [[(ln.x_um.copy(), ln.y_um, ln.x_opt_um) for ln in xs.scan_frame()] for _ in "ab"]
    return frames, xs


@pytest.mark.parametrize("batch_lines", [5, 256])
def test_blocks_are_the_lines_of_scan_frame_bit_for_bit(line_by_line, batch_lines):
    frames, ref = line_by_line
    xs = _scanner()
    for lines in frames:
        blocks = list(xs.scan_frame_blocks(batch_lines=batch_lines))
        # 24 lines in batches of at most batch_lines, rows in order
        assert [b.first_line for b in blocks] == list(range(0, 24, min(batch_lines, 24)))
        assert max(b.lines for b in blocks) == min(batch_lines, 24)
        x = np.concatenate([b.x_um for b in blocks])
        ys = [y for b in blocks for y in b.y_um]
        assert x.shape == (24, len(lines[0][0]))
        assert np.array_equal(x, np.array([ln[0] for ln in lines]))
        assert ys == [ln[1] for ln in lines]
        assert all(np.array_equal(b.x_opt_um, lines[0][2]) for b in blocks)
        assert blocks[0].scan_rate_hz == pytest.approx(150.0, rel=1e-3)
    # the scanner ends where the line-by-line one did, frame results alike
    assert xs.engine.samples == ref.engine.samples and xs.t_s == ref.t_s
    assert np.array_equal(xs.engine.states, ref.engine.states)
    assert xs.last_frame.metrics == ref.last_frame.metrics
    assert xs.last_frame.lines == 24 and xs.last_frame.complete
    assert xs.frame_index == ref.frame_index == 2
    assert xs.engine.rng.bit_generator.state == ref.engine.rng.bit_generator.state


def test_blocks_refuse_a_bad_batch_size():
    xs = _scanner()
    for bad in (0, 257, 2.5, True):
        with pytest.raises(ParameterError, match="batch_lines"):
            xs.scan_frame_blocks(batch_lines=bad)
    assert xs.frame_index == 0  # nothing ran
