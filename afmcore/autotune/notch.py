"""Notch placement (Eq. 5) on the model's lightly damped pole pairs.

The paper (§3.1) cascades D(s) = k_D (s − 2πz₁)(s − 2πz₂)/((s − 2πp₁)(s − 2πp₂)) with the
scanner to remove the sharp resonant peak: its zeros z₁,₂ = −5 ± 475j Hz sit on the first
resonance (the pole pair −5 ± 486j Hz), its poles p₁ = −100 Hz and p₂ = −5000 Hz are real
(well damped), and k_D = 2.22 makes D(0) = k_D·|z|²/(p₁p₂) ≈ 1.

Here the zeros are put *on* the fitted pair (z = the pole pair, so the peak is cancelled
in the model), the poles at p₁ = a·f_r and p₂ = b·f_r (the paper's ratios are
a = 100/475 ≈ 0.21 and b = 5000/475 ≈ 10.5; the search in :mod:`afmcore.autotune.gain`
also tries other a) and k_D = p₁p₂/|z|², so that D(0) = 1 exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmcore.feedback import NotchParams
from afmcore.jsonout import fields_dict
from afmcore.models import ZpkModel

__all__ = [
    "Resonance",
    "lightly_damped_pairs",
    "place_notch",
    "PAPER_POLE1_RATIO",
    "PAPER_POLE2_RATIO",
    "MAX_DAMPING_RATIO",
]

#: p₁/f_z and p₂/f_z of the paper's notch (Eq. 5): 100/475 and 5000/475.
PAPER_POLE1_RATIO = 100.0 / 475.0
PAPER_POLE2_RATIO = 5000.0 / 475.0
#: A complex pole pair with damping ratio below this is "lightly damped" (a resonance).
MAX_DAMPING_RATIO = 0.15
# the server's bounds on the notch (server/schemas/controller.py): frequencies 1 Hz … 100 kHz
_F_LO, _F_HI = 1.0, 1e5


@dataclass(frozen=True)
class Resonance:
    """A lightly damped pole pair −σ ± jω_d (Hz) and how much it lifts |G| (``peak_db``:
    20·log10 |G(jω_d)| / |G(j·0.01ω_d)|, the resonant peak over the low-frequency gain)."""

    freq_hz: float  # ω_d, the imaginary part (Hz)
    damping_hz: float  # σ = −real part (Hz)
    damping_ratio: float
    peak_db: float

    def to_dict(self) -> dict:
        return fields_dict(self)


def lightly_damped_pairs(model: ZpkModel, max_damping_ratio: float = MAX_DAMPING_RATIO):
    """The model's complex pole pairs with damping ratio < ``max_damping_ratio``, highest
    resonant peak first (ties: lower frequency first)."""
    if not isinstance(model, ZpkModel):
        raise ValueError("model: expected a ZpkModel")
    out = []
    for p in model.poles_hz:
        if p.imag <= 0:
            continue
        wn = abs(p)
        zeta = -p.real / wn
        if not (0 < zeta < max_damping_ratio):
            continue
        fd = float(p.imag)
        ref = abs(model.freqresp(0.01 * fd))
        peak = abs(model.freqresp(fd))
        with np.errstate(divide="ignore"):
            peak_db = float(20 * np.log10(peak / ref)) if ref > 0 else float("inf")
        out.append(Resonance(fd, float(-p.real), float(zeta), peak_db))
    out.sort(key=lambda r: (-r.peak_db, r.freq_hz))
    return out


def place_notch(
    res: Resonance,
    pole1_ratio: float = PAPER_POLE1_RATIO,
    pole2_ratio: float = PAPER_POLE2_RATIO,
    zero_damping_ratio: float | None = None,
) -> NotchParams:
    """D(s) (Eq. 5) with zeros at the resonance's frequency and real poles at ratio·f_r,
    unit DC gain. The zeros' damping is the pair's own (``zero_damping_ratio`` None: the
    zeros cancel the pair exactly) or ζ_z·f_r (a broader, shallower notch)."""
    fz = float(np.clip(res.freq_hz, _F_LO, _F_HI))
    if zero_damping_ratio is None:
        dz = float(min(res.damping_hz, 1e4))
    else:
        dz = float(min(max(zero_damping_ratio * fz, res.damping_hz), 1e4))
    p1 = float(np.clip(pole1_ratio * fz, _F_LO, _F_HI))
    p2 = float(np.clip(pole2_ratio * fz, _F_LO, _F_HI))
    gain = p1 * p2 / (fz * fz + dz * dz)
    return NotchParams(gain=gain, zero_freq_hz=fz, zero_damping_hz=dz, pole1_hz=p1, pole2_hz=p2)
