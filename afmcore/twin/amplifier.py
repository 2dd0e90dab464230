"""Drive amplifier limits, DAC/ADC quantization and the saturation counters.

The drive chain is DAC (``dac_bits`` over ±``dac_range_v``) → amplifier with rails
[``v_min``, ``v_max``] and an optional slew-rate limit. The position sensor and the
cantilever-deflection channel are read by ADCs (``adc_bits`` over ±``adc_range_v``).
Every sample that is clipped — drive at a rail, drive slew-limited, sensor ADC or
deflection ADC over range — is counted; the counters are reported per line and in total
under the names in :data:`SATURATION_KEYS`.

Units: the drive is in the model's volts (the paper's u, Eq. 1); 10 V on the paper
scanner is ≈ 52 µm, so a ±10 V drive covers a ≈ 100 µm range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afmcore.twin.provenance import ParameterProvenance as _P
from afmcore.validation import (
    CheckedFields,
    check_finite_scalar,
    check_int,
    check_nonnegative,
    check_positive,
    checked,
)

__all__ = [
    "AmplifierParams",
    "SensorParams",
    "SATURATION_KEYS",
    "quantum",
    "saturation_dict",
]

#: Names of the saturation counters (index order used inside the compiled loop).
SATURATION_KEYS = ("drive_clip", "drive_slew", "sensor_adc_clip", "deflection_adc_clip")


def quantum(bits: int, range_v: float) -> float:
    """LSB of a converter spanning ±``range_v`` with ``bits`` bits (0 bits → no quantization)."""
    if bits <= 0:
        return 0.0
    return 2.0 * range_v / (2**bits)


@dataclass(frozen=True)
class AmplifierParams:
    """Drive limits. ``slew_v_per_s = inf`` disables the slew limit; ``dac_bits = 0`` the
    DAC quantization."""

    v_min: float = -10.0
    v_max: float = 10.0
    slew_v_per_s: float = math.inf
    dac_bits: int = 16
    dac_range_v: float = 10.0

    def __post_init__(self) -> None:
        check_finite_scalar(self.v_min, "amplifier.v_min")
        check_finite_scalar(self.v_max, "amplifier.v_max")
        if not self.v_max > self.v_min:
            raise ValueError("amplifier.v_max: must exceed v_min")
        if not (self.slew_v_per_s > 0):
            raise ValueError("amplifier.slew_v_per_s: must be > 0 (inf disables)")
        check_int(self.dac_bits, "amplifier.dac_bits", 0, 32)
        check_positive(self.dac_range_v, "amplifier.dac_range_v")

    @property
    def dac_lsb_v(self) -> float:
        return quantum(self.dac_bits, self.dac_range_v)

    def to_dict(self) -> dict:
        return {
            "v_min": self.v_min,
            "v_max": self.v_max,
            "slew_v_per_s": None if math.isinf(self.slew_v_per_s) else self.slew_v_per_s,
            "dac_bits": self.dac_bits,
            "dac_range_v": self.dac_range_v,
        }

    @classmethod
    def from_dict(cls, d: dict) -> AmplifierParams:
        d = dict(d)
        if d.get("slew_v_per_s") is None:
            d["slew_v_per_s"] = math.inf
        return cls(**d)


#: Where each :class:`AmplifierParams` default comes from (:mod:`afmcore.twin.provenance`).
AMPLIFIER_PROVENANCE = (
    _P("v_min", "V", "physical", "±10 V drive rails: a standard ±10 V DAC/amplifier input."),
    _P("v_max", "V", "physical", "±10 V drive rails: a standard ±10 V DAC/amplifier input."),
    _P("slew_v_per_s", "V/s", "choice", "No slew limit by default (inf)."),
    _P("dac_bits", "bit", "physical", "16-bit DAC, typical of a data-acquisition card."),
    _P("dac_range_v", "V", "physical", "DAC range ±10 V."),
)


@dataclass(frozen=True)
class SensorParams(CheckedFields):
    """The x position sensor: white noise of ``noise_nm`` rms (position-equivalent, over the
    loop's Nyquist band: 4 nm at 100 kHz ≈ 18 pm/√Hz), an ADC, and ``gain_ratio`` = true
    static gain / nominal (1/18.9 V/µm).

    The default noise is of the size the paper's INV errors imply: 0.26 % rms of 2.4 µm at
    5 Hz (Table 1) is ≈ 6 nm, measured through this kind of sensor."""

    _check_prefix = "sensor"  # errors name the fields "sensor.<field>"

    noise_nm: float = checked(4.0, check_nonnegative)
    adc_bits: int = checked(16, check_int, 0, 32)
    adc_range_v: float = checked(10.0, check_positive)
    gain_ratio: float = checked(1.0, check_positive)

    @property
    def adc_lsb_v(self) -> float:
        return quantum(self.adc_bits, self.adc_range_v)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


#: The converter defaults of every channel the loop reads (the position sensor here, the
#: deflection in :data:`afmcore.twin.profile.IMAGING_PROVENANCE`): one DAQ card's ADC.
ADC_PROVENANCE = (
    _P("adc_bits", "bit", "physical", "16-bit ADC, typical of a data-acquisition card."),
    _P("adc_range_v", "V", "physical", "ADC range ±10 V."),
)
#: Where each :class:`SensorParams` default comes from (:mod:`afmcore.twin.provenance`).
SENSOR_PROVENANCE = (
    _P(
        "noise_nm",
        "nm",
        "table",
        "Table 1, inversion-based e_rms 0.26 % of 2.4 µm at 5 Hz (≈ 6 nm): the noise floor "
        "those errors imply for a sensor-measured error.",
    ),
    *ADC_PROVENANCE,
    _P(
        "gain_ratio",
        "",
        "paper",
        "1: the sensor's 18.9 µm/V static gain (Eq. 4) is taken as exact.",
    ),
)


def saturation_dict(counts) -> dict:
    """Counter array (int, in :data:`SATURATION_KEYS` order) → dict."""
    c = np.asarray(counts)
    return {k: int(c[i]) for i, k in enumerate(SATURATION_KEYS)}
