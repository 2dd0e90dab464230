"""analyze_z_loop builds the z plant and its default grid once per parameter value: the
analysis is the one of a freshly built plant on a fresh grid, and other parameters get
their own plant."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from afmcore.loop_analysis import analyze_loop
from afmcore.zaxis.loop import analyze_z_loop, z_pi_design
from afmcore.zaxis.physics import ZTwinParams, z_loop_plant

KEYS = ("stable", "gain_margin_db", "phase_margin_deg", "gain_margin_freq_hz",
        "phase_margin_freq_hz", "bandwidth_hz")  # fmt: skip


def _fresh(p, d, true=False):
    grid = np.geomspace(1.0, p.sample_rate_hz / 2, 1500)
    return analyze_loop(z_loop_plant(p, true=true), d, freq_hz=grid)


def test_the_cached_plant_and_grid_give_the_fresh_analysis():
    d = z_pi_design(ki=3600.0, notch_hz=8000.0)
    p = ZTwinParams()
    for true in (False, True):
        a, b = analyze_z_loop(p, d, true=true), _fresh(p, d, true)
        assert all(getattr(a, k) == getattr(b, k) for k in KEYS)
        assert np.array_equal(a.open_loop, b.open_loop) and np.array_equal(a.freq_hz, b.freq_hz)
    # a stiffer z piezo (another value): its own plant, other margins
    q = replace(p, piezo=replace(p.piezo, resonance_hz=12_000.0))
    a, b = analyze_z_loop(q, d), _fresh(q, d)
    assert all(getattr(a, k) == getattr(b, k) for k in KEYS)
    assert a.gain_margin_db != analyze_z_loop(p, d).gain_margin_db
    assert not analyze_z_loop(p, d).freq_hz.flags.writeable  # the shared grid is read-only
