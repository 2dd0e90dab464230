"""The optimal-inverse cutoff and weights (Eqs. 8–9, §4.2).

The paper inverts the model only "in the frequency range where the dynamics is known
accurately" (Remark 2): R = 0, Q = 1 up to 650 Hz and R = 1, Q = 0 above (§4.2). Its fit
is good to E_mag < 27 % up to 1 kHz (§2.3), and 650 Hz lies above the first resonance
(486 Hz, which the inverse must cancel: it is what limits open-loop scanning, Remark 1)
and below the lightly damped zero pair at 1059 Hz, where the model's inverse has a
resonant peak of its own and the model is no longer trusted; cutting there also smooths
the triangle (no high harmonics in u_ff).

Rules used here:

* with a measured FRF: the cutoff is the first frequency above the notched resonance at
  which the error envelope W (:mod:`afmcore.autotune.robust`) reaches
  :data:`ERROR_THRESHOLD` (the paper's 27 %), and never above the top of the measured
  data (nothing is known beyond it) nor above 0.9× the lowest lightly damped zero pair;
* on the paper's model without an FRF: the paper's reasoning, 650 Hz — written as the
  paper's ratio 650/486 to the first resonance, capped the same way by the zero pair
  (for the paper's model this gives exactly 650 Hz).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmcore.inversion import InversionWeights
from afmcore.models import ZpkModel
from afmcore.paper import INVERSION_CUTOFF_HZ, SECTION_3_1

__all__ = ["CutoffChoice", "choose_cutoff", "ERROR_THRESHOLD", "PAPER_CUTOFF_RATIO"]

ERROR_THRESHOLD = 0.27
#: 650 Hz / 486 Hz: the paper's cutoff over its first resonance.
PAPER_CUTOFF_RATIO = INVERSION_CUTOFF_HZ / SECTION_3_1["scanner"]["resonance_hz"]
_MIN_CUTOFF_HZ = 1.0  # the server's bound on cutoff_hz


@dataclass(frozen=True)
class CutoffChoice:
    cutoff_hz: float
    reason: str

    def weights(self) -> InversionWeights:
        """The paper's weights switched at the cutoff: (R, Q) = (0, 1) below, (1, 0) above."""
        return InversionWeights(cutoff_hz=self.cutoff_hz)

    def to_dict(self) -> dict:
        return {"cutoff_hz": self.cutoff_hz, "reason": self.reason}


def _zero_cap(model: ZpkModel) -> float | None:
    z = model.zeros_hz[(model.zeros_hz.imag > 0)]
    z = z[(-z.real / np.abs(z)) < 0.15] if z.size else z
    return float(0.9 * np.min(z.imag)) if z.size else None


def choose_cutoff(
    model: ZpkModel,
    resonance_hz: float,
    weight=None,
    data_top_hz: float | None = None,
    threshold: float = ERROR_THRESHOLD,
) -> CutoffChoice:
    """See the module docstring. ``weight``: an :class:`~afmcore.autotune.robust.ErrorWeight`
    from a measured FRF (None: the paper's rule); ``resonance_hz``: the notched resonance."""
    cap = _zero_cap(model)
    if weight is None:
        c = PAPER_CUTOFF_RATIO * resonance_hz
        reason = (
            f"no FRF: the paper's rule (§4.2) — {INVERSION_CUTOFF_HZ:g} Hz for its 486 Hz "
            f"resonance, i.e. {PAPER_CUTOFF_RATIO:.4f} × the first resonance "
            f"({resonance_hz:.4g} Hz): above the resonance the inverse must cancel, inside "
            "the band where the paper's fit error is < 27 % (≤ 1 kHz), below the "
            "lightly damped zero pair"
        )
        if cap is not None and c > cap:
            c = cap
            reason += f"; capped at 0.9 × the zero pair ({cap:.4g} Hz)"
        return CutoffChoice(float(max(c, _MIN_CUTOFF_HZ)), reason)
    f = np.asarray(weight.freq_hz, dtype=float)
    w = np.asarray(weight.w, dtype=float)
    top = float(f[-1] if data_top_hz is None else min(data_top_hz, f[-1]))
    above = (f > resonance_hz) & (f <= top)
    hit = np.flatnonzero(above & (w >= threshold))
    if hit.size:
        c = float(f[hit[0]])
        reason = (
            f"first frequency above the resonance ({resonance_hz:.4g} Hz) where the fit's "
            f"error envelope reaches {threshold:.0%} (the paper's 27 % bound, §2.3)"
        )
    else:
        c = top
        reason = (
            f"the fit's error envelope stays below {threshold:.0%} up to the top of the "
            f"measured data ({top:.4g} Hz); nothing is known beyond it"
        )
    if cap is not None and c > cap:
        c = cap
        reason += f"; capped at 0.9 × the lowest lightly damped zero pair ({cap:.4g} Hz)"
    if c <= resonance_hz:
        reason += "; note: at or below the resonance, the inverse cannot cancel it"
    return CutoffChoice(float(max(c, _MIN_CUTOFF_HZ)), reason)
