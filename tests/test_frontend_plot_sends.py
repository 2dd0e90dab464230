"""apply_spec sends a chart only what changed: options when they change, data when they
change, nothing for an identical spec (every browser would redraw it for nothing)."""

from __future__ import annotations

import numpy as np

from frontend import plots


class RecordingHandle:
    """Records each property assigned, as viser's handle would queue it."""

    def __init__(self):
        object.__setattr__(self, "sets", [])

    def __setattr__(self, k, v):
        self.sets.append(k)
        object.__setattr__(self, k, v)


def _spec(kc: float) -> plots.UplotSpec:
    f = np.logspace(1, 4, 50)
    return plots.bode_spec(f, [plots.Curve("L", 20 * np.log10(kc / f))], title="Open loop")


def test_identical_spec_sends_nothing_new_data_sends_data_only():
    h = RecordingHandle()
    assert plots.apply_spec(h, _spec(1.0)) is True
    assert h.sets == ["series", "scales", "axes", "title", "data"]
    h.sets.clear()
    assert plots.apply_spec(h, _spec(1.0)) is False  # equal values, a fresh array
    assert h.sets == []
    assert plots.apply_spec(h, _spec(2.0)) is True
    assert h.sets == ["data"]
    h.sets.clear()
    assert plots.apply_spec(h, _spec(2.0), full=True) is True  # forced: everything again
    assert h.sets == ["series", "scales", "axes", "title", "data"]


def test_digest_tells_shape_dtype_and_values_apart():
    a = np.arange(6.0)
    assert plots.data_digest((a,)) == plots.data_digest((a.copy(),))
    assert plots.data_digest((a,)) != plots.data_digest((a.reshape(2, 3),))
    assert plots.data_digest((a,)) != plots.data_digest((a.astype(np.float32),))
    b = a.copy()
    b[3] = np.nextafter(b[3], 10)
    assert plots.data_digest((a,)) != plots.data_digest((b,))
