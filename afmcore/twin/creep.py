"""Piezo creep: slow drift after a step, as a bank of Kelvin–Voigt (first-order) elements.

    v_c(t) = v_h(t) + Σⱼ zⱼ(t),    τⱼ·żⱼ = −zⱼ + cⱼ·v_h

The classic observation is a drift of about γ per decade of time after a voltage step,
x(t) ≈ x₀·(1 + γ·log₁₀(t/t₀)). Log-spaced τⱼ with equal gains cⱼ = γ reproduce that law
between the shortest and longest time constant. Defaults: γ = 1 % per decade over
0.3 s … 30 s. The elements are much slower than any scan rate used here (the fastest
corner is 0.5 Hz), so they leave the 5–150 Hz linear dynamics unchanged and act on
offsets and slow steps — which is what feedback is there to correct (§3).

Each element is discretized exactly for a sample period T: z ← a·z + (1 − a)·c·v_h with
a = exp(−T/τ).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from afmcore.twin.provenance import ParameterProvenance as _P
from afmcore.validation import check_nonnegative, check_positive

__all__ = ["CreepParams", "creep_coefficients", "apply_creep"]


@dataclass(frozen=True)
class CreepParams:
    enabled: bool = True
    gain_per_decade: float = 0.01
    time_constants_s: tuple[float, ...] = field(default_factory=lambda: (0.3, 3.0, 30.0))

    def __post_init__(self) -> None:
        check_nonnegative(self.gain_per_decade, "creep.gain_per_decade")
        object.__setattr__(self, "time_constants_s", tuple(float(t) for t in self.time_constants_s))
        for t in self.time_constants_s:
            check_positive(t, "creep.time_constants_s")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["time_constants_s"] = list(self.time_constants_s)
        return d


#: Where each :class:`CreepParams` default comes from (:mod:`afmcore.twin.provenance`).
PROVENANCE = (
    _P("enabled", "", "choice", "Creep on by default."),
    _P(
        "gain_per_decade",
        "1/decade",
        "physical",
        "≈ 1 % drift per decade of time after a step: the textbook figure for piezo stacks.",
    ),
    _P(
        "time_constants_s",
        "s",
        "physical",
        "0.3 / 3 / 30 s spans the log-drift law over the seconds-to-minutes range of a scan.",
    ),
)


def creep_coefficients(p: CreepParams, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) with z ← a·z + b·v_h for each element; empty when disabled."""
    if not p.enabled or p.gain_per_decade == 0 or not p.time_constants_s:
        return np.zeros(0), np.zeros(0)
    dt = 1.0 / check_positive(sample_rate_hz, "sample_rate_hz")
    tau = np.asarray(p.time_constants_s, float)
    a = np.exp(-dt / tau)
    b = (1.0 - a) * p.gain_per_decade
    return a, b


def apply_creep(v_h, p: CreepParams, sample_rate_hz: float, state=None):
    """Creep on the sequence ``v_h`` (vectorised with scipy.signal.lfilter); returns
    (v_c, state)."""
    from scipy.signal import lfilter

    v = np.asarray(v_h, dtype=float)
    a, b = creep_coefficients(p, sample_rate_hz)
    z = np.zeros(len(a)) if state is None else np.array(state, float)
    out = v.copy()
    for j in range(len(a)):
        # z[k+1] = a·z[k] + b·v[k]; the output at k uses z[k] (before the update)
        zj, zf = lfilter([0.0, b[j]], [1.0, -a[j]], v, zi=[z[j]])
        out += zj
        z[j] = zf[0]
    return out, z
