"""The x→z coupling identified on the twin (issue 21, item 3): the identified ratio and
x drive → deflection response against the twin's *stated* coupling (its
``CouplingParams.ratio`` times its true x plant, :func:`afmcore.twin.dynamics.twin_freqresp`),
on the default twin, on generated scanners with other couplings, across noise seeds.

The reference is independent of the estimate: the estimate reads only the recorded drive,
x sensor and deflection (:func:`afmcore.zaxis.coupling_id.estimate_coupling`); the
reference is the twin's stated parameters."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from afmcore.errors import ParameterError
from afmcore.twin.dynamics import twin_freqresp
from afmcore.twin.profile import default_twin_profile
from afmcore.zaxis.coupling_id import estimate_coupling, identify_coupling, measure_coupling
from afmcore.zaxis.generate import generate_case
from afmcore.zaxis.physics import CouplingParams, ZTwinParams

PROFILE = default_twin_profile()
FS = PROFILE.sample_rate_hz


def _reference(ratio: float, freq_hz) -> np.ndarray:
    """ratio·G_x,true (nm of deflection per V of x drive), the sampled loop's ZOH
    half-sample lag included."""
    f = np.asarray(freq_hz, float)
    return ratio * 1e3 * twin_freqresp(PROFILE, f) * np.exp(-1j * np.pi * f / FS)


@pytest.fixture(scope="module")
def default_id():
    return identify_coupling(seed=0)


def test_the_ratio_is_the_twins_stated_coupling(default_id):
    r = default_id
    assert r.valid and r.contact_lost_samples == 0 and r.z_drive_ptp_v == 0.0
    assert r.ratio == pytest.approx(ZTwinParams().coupling.ratio, rel=0.01)
    assert abs(r.phase_deg) < 1.0  # static, as the feedforward's model
    assert r.ratio_spread < 0.02


def test_the_drive_to_deflection_response_is_the_stated_one_over_the_band(default_id):
    r = default_id
    f = r.frf.freq_hz
    assert f[0] == pytest.approx(10.0) and f[-1] == pytest.approx(1500.0)  # past 484 Hz
    ref = _reference(ZTwinParams().coupling.ratio, f)
    err = np.abs(r.frf.response - ref)
    # every line within 1 % of the band's peak; within 5 % of itself where the response
    # is at least half its low-frequency level (10 Hz to ≈ 650 Hz, the resonance
    # included; above, the mass line and the antiresonance near 1.06 kHz are smaller)
    assert err.max() <= 0.01 * np.abs(ref).max()
    big = np.abs(ref) >= 0.5 * np.abs(ref[0])
    assert big.sum() >= 0.7 * len(f) and f[big].max() > 600.0
    assert (err[big] / np.abs(ref[big])).max() <= 0.05


def test_the_x_resonance_shows_in_z_at_the_true_peak(default_id):
    grid = np.linspace(10.0, 1500.0, 200_001)
    mag = np.abs(_reference(ZTwinParams().coupling.ratio, grid))
    f_true, peak_true = grid[np.argmax(mag)], mag.max()
    assert 480.0 < f_true < 488.0  # the twin's 484 Hz
    assert default_id.resonance_hz == pytest.approx(f_true, rel=0.01)
    assert default_id.peak_nm_per_v == pytest.approx(peak_true, rel=0.03)


@pytest.mark.parametrize("seed", [2, 4, 7])  # couplings 0.45 %, 0.85 %, 1.99 %
def test_generated_scanners_with_other_couplings(seed):
    case = generate_case(seed)
    r = identify_coupling(None, case.params, seed=seed, safety=case.safety)
    assert r.valid
    assert r.ratio == pytest.approx(case.params.coupling.ratio, rel=0.01)
    f = r.frf.freq_hz
    ref = _reference(case.params.coupling.ratio, f)
    assert np.abs(r.frf.response - ref).max() <= 0.01 * np.abs(ref).max()
    assert r.resonance_hz == pytest.approx(484.0, rel=0.02)


def test_the_generated_couplings_differ():
    ratios = [generate_case(s).params.coupling.ratio for s in (2, 4, 7)]
    assert max(ratios) / min(ratios) > 4


def test_the_fit_is_stable_across_noise_seeds(default_id):
    ratios = [default_id.ratio] + [identify_coupling(seed=s).ratio for s in (1, 2, 3)]
    assert np.std(ratios) / np.mean(ratios) < 0.005
    assert max(abs(x / 0.01 - 1) for x in ratios) < 0.01


def test_no_coupling_identifies_none():
    p = replace(ZTwinParams(), coupling=CouplingParams(enabled=False))
    r = identify_coupling(None, p, seed=0)
    assert r.valid and abs(r.ratio) < 1e-4


def test_the_estimate_reads_the_record_only():
    rec = measure_coupling(seed=0)
    doubled = replace(rec, deflection_nm=2.0 * rec.deflection_nm)
    assert estimate_coupling(doubled).ratio == pytest.approx(2 * estimate_coupling(rec).ratio)


def test_a_drive_that_loses_contact_is_not_valid():
    rec = measure_coupling(amplitude_v=1.0, setpoint_nm=5.0, seed=0)
    assert rec.contact_lost_samples > 0 and not rec.valid


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"amplitude_v": float("nan")}, "amplitude_v"),
        ({"amplitude_v": 5.0}, "amplitude_v"),
        ({"setpoint_nm": float("inf")}, "setpoint_nm"),
        ({"fmax_hz": 60_000.0}, "fmax_hz"),
        ({"n_periods": 0}, "n_periods"),
    ],
)
def test_bad_input_names_the_field(kw, field):
    with pytest.raises(ParameterError) as e:
        measure_coupling(**kw)
    assert e.value.field == field


def test_the_z_axis_feedforward_takes_an_identified_ratio_and_refuses_a_bad_one():
    from afmcore.zaxis.device import TwinZAxis
    from afmcore.zaxis.loop import ZLoopSettings, z_pi_design

    z = TwinZAxis()
    z.configure(ZLoopSettings(z_pi_design(ki=3000.0), feedforward="coupling"))
    x = np.linspace(0.0, 2.4, 200)
    flat = np.zeros(200)
    z.run_line(flat, x, x, 100, 16)
    u_stated = z._ff.drive_v(x)
    z.set_feedforward_coupling(0.02)  # twice the stated 1 %
    z.run_line(flat, x, x, 100, 16)  # the line's thread takes it
    assert z.ff_params.coupling.ratio == 0.02 and z.params.coupling.ratio == 0.01
    np.testing.assert_allclose(z._ff.drive_v(x), 2.0 * u_stated, rtol=1e-9, atol=1e-15)
    for bad in (float("nan"), float("inf"), True, 5.0):
        with pytest.raises(ParameterError) as e:
            z.set_feedforward_coupling(bad)
        assert "coupling" in e.value.field
    z.set_feedforward_coupling(None)  # back to the stated coupling
    z.run_line(flat, x, x, 100, 16)
    assert z.ff_params is z.params
