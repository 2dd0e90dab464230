"""The feedback path of Fig. 3: notch filter D(s) (Eq. 5) and PID controller C(s) (Eq. 6).

All parameters are in the paper's units: filter zeros and poles in Hz, the integral and
derivative filter poles ``pi_hz`` (p_i) and ``sigma_hz`` (σ) in Hz, gains as printed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from afmcore.errors import ParameterError
from afmcore.models import ZpkModel
from afmcore.units import TWO_PI
from afmcore.validation import CheckedFields, check_finite_scalar, check_range, checked

__all__ = [
    "NotchParams",
    "PidParams",
    "ControllerDesign",
    "paper_notch",
    "paper_pid",
    "paper_design",
]

# Bounds that keep a design physically meaningful; the server adds tighter safety bounds.
MAX_FREQ_HZ = 1e6


@dataclass(frozen=True)
class NotchParams(CheckedFields):
    """D(s) = k_D (s − 2πz₁)(s − 2πz₂) / ((s − 2πp₁)(s − 2πp₂))   (Eq. 5).

    The zeros are the conjugate pair ``-zero_damping_hz ± j·zero_freq_hz``; the poles are
    the real poles ``-pole1_hz`` and ``-pole2_hz``. The paper: k_D = 2.22,
    z = −5 ± 475j Hz, p₁ = −100 Hz, p₂ = −5000 Hz.
    """

    _check_prefix = "notch"  # errors name the fields "notch.<field>"

    gain: float = checked(2.22, check_range, 1e-6, 1e6)
    zero_freq_hz: float = checked(475.0, check_range, 1e-3, MAX_FREQ_HZ)
    zero_damping_hz: float = checked(5.0, check_range, 0.0, MAX_FREQ_HZ)
    pole1_hz: float = checked(100.0, check_range, 1e-3, MAX_FREQ_HZ)
    pole2_hz: float = checked(5000.0, check_range, 1e-3, MAX_FREQ_HZ)

    def model(self) -> ZpkModel:
        z = complex(-self.zero_damping_hz, self.zero_freq_hz)
        return ZpkModel(self.gain, [z, z.conjugate()], [-self.pole1_hz, -self.pole2_hz])


@dataclass(frozen=True)
class PidParams(CheckedFields):
    """C₀(s) = K_P + K_I/(s + 2πp_i) + K_D·s·(2πσ)²/(s + 2πσ)²   (Eq. 6, without K_C).

    The paper: K_P = 20, K_I = 1000, p_i = 0.1 Hz, K_D = 6.56e−3, σ = 5000 Hz.
    """

    _check_prefix = "pid"  # errors name the fields "pid.<field>"

    kp: float = checked(20.0, check_range, 0.0, 1e6)
    ki: float = checked(1000.0, check_range, 0.0, 1e9)
    kd: float = checked(6.56e-3, check_range, 0.0, 1e3)
    pi_hz: float = checked(0.1, check_range, 0.0, MAX_FREQ_HZ)
    sigma_hz: float = checked(5000.0, check_range, 1e-3, MAX_FREQ_HZ)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kp == 0 and self.ki == 0 and self.kd == 0:
            raise ParameterError("pid", "kp, ki and kd are all zero")

    def tf_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator of C₀(s) in rad/s (highest power first)."""
        a = TWO_PI * self.pi_hz
        w = TWO_PI * self.sigma_hz
        i_den = np.array([1.0, a])
        d_den = np.convolve([1.0, w], [1.0, w])  # np.convolve: np.polymul without poly1d
        den = np.convolve(i_den, d_den)
        num = self.kp * den
        num = np.polyadd(num, self.ki * d_den)
        num = np.polyadd(num, np.convolve([self.kd * w * w, 0.0], i_den))
        return num, den

    def model(self) -> ZpkModel:
        num, den = self.tf_coefficients()
        num = np.trim_zeros(num, "f")
        # poles are known in closed form: −2πp_i and a double pole at −2πσ
        return ZpkModel(
            gain=num[0] / den[0],
            zeros_hz=np.roots(num) / TWO_PI if len(num) > 1 else [],
            poles_hz=[-self.pi_hz, -self.sigma_hz, -self.sigma_hz],
        )

    def freqresp(self, freq_hz) -> np.ndarray:
        """C₀(j2πf) evaluated term by term (exactly as Eq. 6 is written)."""
        s = 1j * TWO_PI * np.asarray(freq_hz, dtype=float)
        a = TWO_PI * self.pi_hz
        w = TWO_PI * self.sigma_hz
        return self.kp + self.ki / (s + a) + self.kd * s * w * w / (s + w) ** 2


@dataclass(frozen=True)
class ControllerDesign:
    """K_C·C₀(s)·D(s): the complete feedback path of Fig. 3.

    ``notch_enabled = False`` drops D(s) (D = 1), as in the paper's "without notch" case.
    """

    kc: float = 1.0
    pid: PidParams = field(default_factory=PidParams)
    notch: NotchParams = field(default_factory=NotchParams)
    notch_enabled: bool = True

    def __post_init__(self) -> None:
        check_range(self.kc, "kc", 0.0, 1e6)
        if not isinstance(self.notch_enabled, bool):
            raise ParameterError("notch_enabled", "expected true or false")

    def shape_model(self) -> ZpkModel:
        """C₀(s)·D(s) (or C₀ alone without the notch): the loop shape with K_C = 1."""
        c0 = self.pid.model()
        return c0 * self.notch.model() if self.notch_enabled else c0

    def model(self) -> ZpkModel:
        """K_C·C₀(s)·D(s) as a :class:`ZpkModel`; raises if K_C = 0."""
        check_finite_scalar(self.kc, "kc")
        if self.kc == 0:
            raise ParameterError("kc", "zero gain has no zpk form")
        return self.shape_model().scaled(self.kc)

    def to_control(self):
        """K_C·C₀·D as a python-control transfer function (rad/s)."""
        return self.model().to_control()

    def with_kc(self, kc: float) -> ControllerDesign:
        return replace(self, kc=kc)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ControllerDesign:
        return cls(
            kc=d.get("kc", 1.0),
            pid=PidParams(**d.get("pid", {})),
            notch=NotchParams(**d.get("notch", {})),
            notch_enabled=d.get("notch_enabled", True),
        )


def paper_notch() -> NotchParams:
    """D(s) of Eq. 5 with the paper's values."""
    return NotchParams()


def paper_pid() -> PidParams:
    """C₀(s) of Eq. 6 with the paper's values."""
    return PidParams()


def paper_design(kc: float = 1.0, notch_enabled: bool = True) -> ControllerDesign:
    """The paper's controller: K_C = 1 with the notch, or K_C = 0.00685 without."""
    return ControllerDesign(
        kc=kc, pid=paper_pid(), notch=paper_notch(), notch_enabled=notch_enabled
    )
