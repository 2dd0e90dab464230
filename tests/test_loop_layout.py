"""The packed-vector layout of the compiled loop (afmcore.twin.loop_layout)."""

from __future__ import annotations

import numpy as np
import pytest

from afmcore.twin import loop_layout as L
from afmcore.twin.amplifier import SATURATION_KEYS
from afmcore.twin.engine import TwinEngine
from afmcore.twin.loop import run_loop
from afmcore.twin.profile import default_twin_profile


def _distinct_and_dense(slots: dict, n: int) -> None:
    vals = sorted(slots.values())
    assert vals == list(range(n)), "slots must be exactly 0 … n−1, each once"


def test_slots_are_distinct_and_fill_the_arrays():
    _distinct_and_dense(L.FLOAT_SLOTS, L.N_FLOAT)
    _distinct_and_dense(L.INT_SLOTS, L.N_INT)
    assert L.I_CNT_DEFL - L.I_CNT_DRIVE + 1 == L.N_COUNTS == len(SATURATION_KEYS)
    assert [L.I_CNT_DRIVE, L.I_CNT_SLEW, L.I_CNT_ADC, L.I_CNT_DEFL] == list(
        range(L.I_CNT_DRIVE, L.I_CNT_DRIVE + 4)
    )
    assert sorted([L.FS_U_PREV, L.FS_V_PREV, L.FS_X]) == list(range(L.N_FSTATE))
    assert sorted([L.ACC_E_MAX, L.ACC_E_SUMSQ]) == list(range(L.N_ACC))
    sec = [L.SEC_A11, L.SEC_A12, L.SEC_A21, L.SEC_A22, L.SEC_B1, L.SEC_B2]
    sec += [L.SEC_C1, L.SEC_C2, L.SEC_D]
    assert sec == list(range(L.CSEC_COLS))
    assert [L.PSEC_CA1, L.PSEC_CA2, L.PSEC_CB] == list(range(L.CSEC_COLS, L.PSEC_COLS))


def test_engine_packs_by_name():
    """Pack a parameter set and read it back by name, independently of the packer."""
    prof = default_twin_profile()
    eng = TwinEngine(prof)
    fp, ip = eng.float_params, eng.int_params
    assert fp.shape == (L.N_FLOAT,) and ip.shape == (L.N_INT,)
    fs = prof.sample_rate_hz
    sens_gain = prof.sensor.gain_ratio / prof.scanner.sensor_um_per_v
    assert fp[L.F_REF_SCALE] == prof.scanner.reference_scale
    assert fp[L.F_U_LO] == prof.amplifier.v_min and fp[L.F_U_HI] == prof.amplifier.v_max
    assert fp[L.F_SENS_GAIN] == sens_gain
    assert fp[L.F_SENS_SIGMA] == pytest.approx(prof.sensor.noise_nm * 1e-3 * sens_gain)
    assert fp[L.F_ADC_HI] == prof.sensor.adc_range_v == -fp[L.F_ADC_LO]
    assert fp[L.F_DEFL_GAIN] == prof.imaging.deflection_v_per_nm
    assert fp[L.F_HYST_W0] == prof.hysteresis.linear_weight
    d = prof.mismatch.delay_s * fs
    assert ip[L.I_DELAY_INT] + fp[L.F_DELAY_FRAC] == pytest.approx(d, abs=1e-9)
    assert ip[L.I_ERR_SENSOR] == (1 if prof.metrics_on == "sensor" else 0)
    assert ip[L.I_NH] == prof.hysteresis.n_operators
    assert ip[L.I_NCR] == len(prof.creep.time_constants_s)
    assert ip[L.I_LAYOUT_SIG] == L.LAYOUT_SIG
    # each block sits at its offset, and the blocks tile the packed vectors without overlap
    blocks = [
        (L.I_O_PSEC, ip[L.I_NPS] * L.PSEC_COLS, eng.psec),
        (L.I_O_CSEC, ip[L.I_NCS] * L.CSEC_COLS, eng.csec),
        (L.I_O_HR, ip[L.I_NH], eng.h_r),
        (L.I_O_HW, ip[L.I_NH], eng.h_w),
        (L.I_O_CA, ip[L.I_NCR], eng.c_a),
        (L.I_O_CB, ip[L.I_NCR], eng.c_b),
    ]
    spans = []
    for slot, size, arr in blocks:
        o = ip[slot]
        np.testing.assert_array_equal(eng.coefs[o : o + size], np.ravel(arr))
        spans.append((o, o + size))
    spans.sort()
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))
    assert spans[-1][1] == sum(s for _, s, _ in blocks) == eng.coefs.size
    o = ip[L.I_O_FSTATE]
    eng.fstate[L.FS_X] = 1.25  # a view into the packed states
    assert eng.states[o + L.FS_X] == 1.25


def test_stale_layout_signature_runs_nothing():
    """A kernel given an int_params with another layout checksum returns −1 and leaves
    every state and output untouched (what a stale numba cache would see)."""
    eng = TwinEngine(default_twin_profile())
    n = 16
    ip = eng.int_params.copy()
    ip[L.I_LAYOUT_SIG] = L.LAYOUT_SIG + 1
    states0 = eng.states.copy()
    out = np.full((4, n), 7.0)
    row = np.full(1, 7.0)
    u = np.ones(n)
    args = (np.zeros(n), u, eng.float_params, ip, eng.coefs, eng.states, eng.noise)
    assert run_loop(*args, eng._topo, out, row) == -1
    np.testing.assert_array_equal(eng.states, states0)
    assert np.all(out == 7.0)
    ip[L.I_LAYOUT_SIG] = L.LAYOUT_SIG
    assert run_loop(*args, eng._topo, out, row) == n
    assert not np.all(out == 7.0)


def _linear_profile():
    """Default twin with every nonlinear or random piece off (delay and mismatch kept)."""
    from dataclasses import replace

    from afmcore.twin import AmplifierParams, SensorParams
    from afmcore.twin.creep import CreepParams

    p = default_twin_profile()
    return replace(
        p,
        hysteresis=replace(p.hysteresis, enabled=False),
        creep=CreepParams(enabled=False),
        sensor=SensorParams(noise_nm=0.0, adc_bits=0),
        amplifier=AmplifierParams(dac_bits=0),
    )


def _cascade_ss(model):
    """python-control state space of a ZpkModel as a series of first/second-order factors
    (a companion-form realization of the whole 9th-order polynomial is too ill-conditioned
    for a ZOH reference; the twin itself uses a parallel bank, so this is independent)."""
    import control

    def groups(roots_hz):
        r = np.asarray(roots_hz) * 2 * np.pi
        pairs = [np.array([x, np.conj(x)]) for x in r if x.imag > 0]
        return pairs + [np.array([x.real]) for x in r if x.imag == 0]

    pg, zg = groups(model.poles_hz), groups(model.zeros_hz)
    assert len(zg) <= len(pg)
    sys = control.ss([], [], [], [[model.gain]])
    for i, pk in enumerate(pg):
        num = np.real(np.poly(zg[i])) if i < len(zg) else np.array([1.0])
        sys = control.series(sys, control.ss(control.tf(num, np.real(np.poly(pk)))))
    return sys


def test_kernel_is_deterministic_and_matches_an_independent_linear_reference():
    """Open loop with the nonlinear pieces off the kernel is linear: x = ZOH-discretized
    true scanner (scipy's cont2discrete of a python-control cascade, not the twin's
    section banks) driven by the drive delayed by the integer delay."""
    from scipy import signal

    from afmcore.twin.dynamics import true_scanner_position

    prof = _linear_profile()
    fs = prof.sample_rate_hz
    n = 3000
    rng = np.random.default_rng(5)
    u = np.cumsum(rng.standard_normal(n)) * 0.05  # a random walk, V (inside the rails)
    assert np.max(np.abs(u)) < prof.amplifier.v_max
    runs = [TwinEngine(prof).run(np.zeros(n), u, fb=False) for _ in range(2)]
    for a in ("x_um", "u_v", "sensor_v", "error_um"):
        np.testing.assert_array_equal(getattr(runs[0], a), getattr(runs[1], a))
    d = prof.mismatch.delay_s * fs
    d_int = int(round(d))
    assert d == pytest.approx(d_int, abs=1e-9)  # the default delay is whole samples
    g = true_scanner_position(prof.scanner, prof.mismatch)
    ss = _cascade_ss(g)
    assert float(ss.dcgain()) == pytest.approx(g.dc_gain(), rel=1e-9)
    ad, bd, cd, dd, _ = signal.cont2discrete((ss.A, ss.B, ss.C, ss.D), 1.0 / fs, "zoh")
    ud = np.concatenate([np.zeros(d_int), u[: n - d_int]])
    _, y, _ = signal.dlsim((ad, bd, cd, dd, 1.0 / fs), ud)
    x = runs[0].x_um
    scale = np.max(np.abs(y))
    assert scale > 0.5  # µm: a real excursion
    assert np.max(np.abs(x - y[:, 0])) < 1e-7 * scale
    # the sensor reads g_s · x (no noise, no ADC) and the drive passes unchanged
    sens_gain = prof.sensor.gain_ratio / prof.scanner.sensor_um_per_v
    np.testing.assert_allclose(runs[0].sensor_v, sens_gain * x, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(runs[0].u_v, u)
