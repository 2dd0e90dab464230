"""Identification of the x→z coupling (issue 21, item 3): the x scan excites z.

The feedforward's coupling model (:func:`afmcore.zaxis.feedforward.coupling_prediction_nm`)
is a static ratio of the x *position*: coupling_nm = ratio·x (nm of z per nm of x), so
the x resonance shows in z through x itself (the x drive → z response is ratio·G_x). This
module measures that ratio on the scanner instead of taking the twin's stated one.

**The test** (:func:`measure_coupling`): in contact at a deflection set point on a flat
(reference) area, the z loop *held* — its integrator gain set to :data:`HOLD_KI` V/V/s,
so the z drive stays where the approach left it (the record keeps the z drive's
peak-to-peak, which must be ~0) — x is driven open loop with a random-phase multisine
(:func:`afmcore.identification.multisine`, log-spaced lines over [``fmin_hz``,
``fmax_hz``], by default 10 Hz … 1.5 kHz: the scan's harmonics, the x resonance
(484 Hz on the default twin) and past it, to about 3× the resonance), at a peak drive of
``amplitude_v`` (default 0.1 V: about ±0.55 µm of x on the default twin, ±5.5 nm of z at
its 1 % coupling, ±11 nm at the generated cases' highest 2 %: the deflection stays well
inside the 50 nm set point and far from the force limit; the z guard stays armed, and a
test that lost contact or tripped it is not valid). What is recorded is what an instrument measures: the applied x drive (V), the x
sensor (µm, through the *nominal* sensor calibration) and the deflection sensor (nm,
through its calibration). On the twin the x part is a fresh
:class:`~afmcore.twin.device.TwinDevice` of the scanner's profile (its true plant,
hysteresis, creep, sensor noise and converters) and the z part a fresh
:class:`~afmcore.zaxis.sim.ZEngine` of the z twin (its true coupling of the true x, its
deflection noise and ADC) — as :func:`afmcore.zaxis.identify.identify_z_plant` builds its
own engine.

**The estimate** (:func:`estimate_coupling`), from the record alone (no twin parameter
is read):

* ``frf``: x drive (V) → deflection (nm) at the excited lines, whole periods after one
  settling period (:func:`afmcore.identification.frf_at_lines`);
* ``position_frf``: x position (nm, the sensor) → deflection (nm) at the same lines: flat
  for a static coupling;
* ``ratio``: the least-squares static ratio D ≈ ratio·X over every line and period
  (Re Σ X̄·D / Σ |X|²: the lines where x moves most — the resonance, the low band — weigh
  most, where the sensor's noise matters least), and ``phase_deg`` the phase of the
  complex ratio (≈ 0 for the static coupling the feedforward assumes);
* ``fit``: the x drive → deflection FRF fitted in the x model's form (Eq. 1: six poles,
  two zeros, :func:`afmcore.identification.fit_frf`), and ``resonance_hz`` /
  ``peak_nm_per_v`` its peak: the x resonance as it shows in z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afmcore.errors import ParameterError
from afmcore.identification import Frf, fit_frf, frf_at_lines, multisine
from afmcore.validation import check_int, check_range

__all__ = [
    "HOLD_KI",
    "COUPLING_BAND_HZ",
    "CouplingRecord",
    "CouplingIdentification",
    "measure_coupling",
    "estimate_coupling",
    "identify_coupling",
]

#: the held z loop's integrator gain (V/V/s): small enough that the drive does not move
#: (1e-9 V/V/s on ~10 nm·0.02 V/nm of deflection over a second is ~1e-10 V)
HOLD_KI = 1e-9
#: the default excitation band (Hz): the scan's harmonics up to past the x resonance
COUPLING_BAND_HZ = (10.0, 1500.0)
#: the x model's form the drive → deflection FRF is fitted with (Eq. 1: poles, zeros)
FIT_ORDER = (6, 2)
#: points of the grid the fitted model's peak is searched on
_PEAK_GRID = 20_000


@dataclass(frozen=True)
class CouplingRecord:
    """What the coupling test measured: ``u_v`` the applied x drive (V), ``x_um`` the x
    sensor (µm, nominal calibration), ``deflection_nm`` the deflection sensor (nm), at
    ``sample_rate_hz``; the multisine's ``freq_hz`` lines and ``period_samples``; the
    first ``skip_periods`` periods settle. ``contact_lost_samples`` must be 0 and
    ``stopped_samples`` (the z guard's) 0 and ``z_drive_ptp_v`` ~0 (the z loop held) for
    the test to be valid (:attr:`valid`);
    ``deflection_range_nm`` the measured deflection's (min, max)."""

    u_v: np.ndarray
    x_um: np.ndarray
    deflection_nm: np.ndarray
    sample_rate_hz: float
    freq_hz: np.ndarray
    period_samples: int
    skip_periods: int
    contact_lost_samples: int
    stopped_samples: int
    z_drive_ptp_v: float
    deflection_range_nm: tuple[float, float]
    amplitude_v: float
    setpoint_nm: float

    @property
    def valid(self) -> bool:
        """In contact throughout, the z guard never tripped, the z drive held."""
        return (
            self.contact_lost_samples == 0
            and self.stopped_samples == 0
            and (self.z_drive_ptp_v < 1e-6)
        )


@dataclass(frozen=True)
class CouplingIdentification:
    """The identified x→z coupling (module docstring): ``ratio`` (nm/nm, the
    feedforward's model), ``phase_deg``, ``ratio_spread`` (the weighted rms relative
    deviation of the per-line x position → z response from ``ratio``: ≈ 0 for a static
    coupling), the FRFs, the fit and its peak (``resonance_hz``, ``peak_nm_per_v``), the
    band and the test's validity figures (:class:`CouplingRecord`; ``valid``: use the
    ratio only when True)."""

    ratio: float
    phase_deg: float
    ratio_spread: float
    frf: Frf
    position_frf: Frf
    fit: object
    resonance_hz: float
    peak_nm_per_v: float
    band_hz: tuple[float, float]
    contact_lost_samples: int
    stopped_samples: int
    z_drive_ptp_v: float
    deflection_range_nm: tuple[float, float]
    amplitude_v: float
    setpoint_nm: float
    valid: bool

    def to_dict(self) -> dict:
        """The JSON numbers (no arrays) of the identification."""
        return {
            "ratio": float(self.ratio),
            "phase_deg": float(self.phase_deg),
            "ratio_spread": float(self.ratio_spread),
            "resonance_hz": float(self.resonance_hz),
            "peak_nm_per_v": float(self.peak_nm_per_v),
            "band_hz": [float(self.band_hz[0]), float(self.band_hz[1])],
            "amplitude_v": float(self.amplitude_v),
            "setpoint_nm": float(self.setpoint_nm),
            "contact_lost_samples": int(self.contact_lost_samples),
            "stopped_samples": int(self.stopped_samples),
            "valid": bool(self.valid),
            "z_drive_ptp_v": float(self.z_drive_ptp_v),
            "deflection_range_nm": [float(v) for v in self.deflection_range_nm],
            "fit_errors": {
                "e_mag_median": float(self.fit.e_mag_median),
                "e_mag_p90": float(self.fit.e_mag_p90),
                "e_mag_max": float(self.fit.e_mag_max),
            },
        }


def measure_coupling(
    x_profile=None,
    z_params=None,
    *,
    fmin_hz: float = COUPLING_BAND_HZ[0],
    fmax_hz: float = COUPLING_BAND_HZ[1],
    amplitude_v: float = 0.1,
    setpoint_nm: float = 50.0,
    period_samples: int = 20_000,
    n_periods: int = 3,
    n_lines: int = 150,
    seed: int = 0,
    safety=None,
) -> CouplingRecord:
    """Run the coupling test (module docstring) on the twin: ``x_profile`` (a
    :class:`~afmcore.twin.profile.TwinProfile`, default the default twin) and ``z_params``
    (a :class:`~afmcore.zaxis.physics.ZTwinParams`, default the default z twin).
    ``n_periods`` measured periods of ``period_samples`` after one settling period;
    ``n_lines`` about that many log-spaced lines; ``seed`` the multisine's phases and the
    noise; ``safety`` the z guard (:class:`~afmcore.zaxis.safety.ZSafety`, default its
    defaults: it stays armed, and a trip stops the test — :attr:`CouplingRecord.valid`
    is then False). Bad input raises :class:`ParameterError` naming the field."""
    from afmcore.twin.device import TwinDevice
    from afmcore.twin.profile import TwinProfile, default_twin_profile
    from afmcore.zaxis.loop import ZLoopSettings, z_pi_design
    from afmcore.zaxis.physics import ZTwinParams
    from afmcore.zaxis.sim import ZEngine

    prof = default_twin_profile() if x_profile is None else x_profile
    if not isinstance(prof, TwinProfile):
        raise ParameterError("x_profile", "expected a TwinProfile")
    zp = ZTwinParams() if z_params is None else z_params
    if not isinstance(zp, ZTwinParams):
        raise ParameterError("z_params", "expected a ZTwinParams")
    fs = float(prof.sample_rate_hz)
    if abs(fs - zp.sample_rate_hz) > 1e-9 * fs:
        raise ParameterError(
            "z_params.sample_rate_hz", f"{zp.sample_rate_hz:g} Hz, the x twin runs at {fs:g} Hz"
        )
    check_range(amplitude_v, "amplitude_v", 1e-4, 2.0)
    check_range(setpoint_nm, "setpoint_nm", 1.0, 1e4)
    period = check_int(period_samples, "period_samples", 1000, 1 << 20)
    n_per = check_int(n_periods, "n_periods", 1, 50)
    lines = check_int(n_lines, "n_lines", 4, 2000)
    seed = check_int(seed, "seed", 0, 2**31 - 1)
    ex = multisine(fs, period, fmin_hz, fmax_hz, n_periods=n_per + 1, amplitude=amplitude_v,
                   n_lines=lines, rng=np.random.default_rng([seed, 1]))  # fmt: skip
    dev = TwinDevice(prof, np.random.default_rng([seed, 2]))
    dev.configure(None, False)  # open loop: u = u_ff
    zero = np.zeros(len(ex.u))
    blk = dev.run_block(zero, ex.u, zero)
    held = ZLoopSettings(z_pi_design(ki=HOLD_KI), setpoint_nm=float(setpoint_nm))
    eng = ZEngine(zp, held, safety=safety, rng=np.random.default_rng([seed, 3]))
    # the twin's physics: the coupling of the TRUE x (the estimate below never reads it)
    cp = zp.coupling
    coup = (cp.ratio if cp.enabled else 0.0) * np.asarray(blk.x_true_um, float) * 1e3
    eng.approach(0.0, float(coup[0]))
    ln = eng.run_line(zero, coup)
    defl = ln.deflection_v / zp.cantilever.deflection_v_per_nm
    return CouplingRecord(
        u_v=np.asarray(blk.u_v, float).copy(),
        x_um=np.asarray(blk.x_hat_v, float) * float(prof.scanner.sensor_um_per_v),
        deflection_nm=defl,
        sample_rate_hz=fs,
        freq_hz=np.asarray(ex.freq_hz, float),
        period_samples=period,
        skip_periods=1,
        contact_lost_samples=int(ln.counts["contact_lost"]),
        stopped_samples=int(ln.counts["stopped_samples"]),
        z_drive_ptp_v=float(np.ptp(ln.u_v)),
        deflection_range_nm=(float(defl.min()), float(defl.max())),
        amplitude_v=float(amplitude_v),
        setpoint_nm=float(setpoint_nm),
    )


def _line_spectra(sig: np.ndarray, rec: CouplingRecord) -> np.ndarray:
    """The rfft of each measured period of ``sig`` at the excited lines (periods × lines)."""
    p, skip = rec.period_samples, rec.skip_periods
    n_per = len(sig) // p
    k = np.round(rec.freq_hz * p / rec.sample_rate_hz).astype(int)
    return np.fft.rfft(sig[skip * p : n_per * p].reshape(-1, p), axis=1)[:, k]


def estimate_coupling(rec: CouplingRecord) -> CouplingIdentification:
    """The coupling from a test's record (module docstring); reads only what the
    instrument measured. Raises :class:`ParameterError` for a record without x motion."""
    if not isinstance(rec, CouplingRecord):
        raise ParameterError("record", "expected a CouplingRecord")
    fs, p = rec.sample_rate_hz, rec.period_samples
    for name in ("u_v", "x_um", "deflection_nm"):
        if not np.all(np.isfinite(getattr(rec, name))):
            raise ParameterError(name, "must be finite (NaN or inf found)")
    frf = frf_at_lines(rec.u_v, rec.deflection_nm, fs, rec.freq_hz, period_samples=p,
                       skip_periods=rec.skip_periods)  # fmt: skip
    x_nm = rec.x_um * 1e3
    pos = frf_at_lines(x_nm, rec.deflection_nm, fs, rec.freq_hz, period_samples=p,
                       skip_periods=rec.skip_periods)  # fmt: skip
    X = _line_spectra(x_nm, rec)
    D = _line_spectra(rec.deflection_nm, rec)
    power = float(np.sum(np.abs(X) ** 2))
    if not power > 0:
        raise ParameterError("x_um", "the x sensor saw no motion at the excited lines")
    c = complex(np.sum(np.conj(X) * D) / power)
    ratio = c.real
    # per-line deviation of the x position → z response from the ratio, weighted as the fit
    w = np.sum(np.abs(X) ** 2, axis=0)
    dev = np.abs(pos.response - ratio) ** 2
    spread = math.sqrt(float(np.sum(w * dev) / np.sum(w))) / abs(ratio) if ratio else math.inf
    fit = fit_frf(frf, *FIT_ORDER)
    lo, hi = float(rec.freq_hz[0]), float(rec.freq_hz[-1])
    grid = np.linspace(lo, hi, _PEAK_GRID)
    mag = np.abs(fit.model.freqresp(grid))
    i = int(np.argmax(mag))
    return CouplingIdentification(
        ratio=float(ratio),
        phase_deg=math.degrees(math.atan2(c.imag, c.real)),
        ratio_spread=float(spread),
        frf=frf,
        position_frf=pos,
        fit=fit,
        resonance_hz=float(grid[i]),
        peak_nm_per_v=float(mag[i]),
        band_hz=(lo, hi),
        contact_lost_samples=rec.contact_lost_samples,
        stopped_samples=rec.stopped_samples,
        z_drive_ptp_v=rec.z_drive_ptp_v,
        deflection_range_nm=rec.deflection_range_nm,
        amplitude_v=rec.amplitude_v,
        setpoint_nm=rec.setpoint_nm,
        valid=rec.valid,
    )


def identify_coupling(x_profile=None, z_params=None, **test) -> CouplingIdentification:
    """:func:`estimate_coupling` of :func:`measure_coupling` (``test``: its keywords)."""
    return estimate_coupling(measure_coupling(x_profile, z_params, **test))
