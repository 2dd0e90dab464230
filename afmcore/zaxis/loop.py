"""The constant-force loop: PI/PID on the deflection error, optional notch on the z resonance.

The loop is the x axis's controller structure (:class:`afmcore.feedback.ControllerDesign`:
K_C·C₀(s)·D(s), C₀ = K_P + K_I/(s + 2πp_i) + K_D·s·(2πσ)²/(s + 2πσ)², D the notch of
Eq. 5) acting on e = δ_set − δ̂ (deflection-sensor volts) and driving the z piezo (V).
The plant is :func:`afmcore.zaxis.physics.z_loop_plant` (drive V → deflection V, the loop
delay as a first-order Padé), so the loop transfer function is L = K_C·C₀·D·P and its
margins and exact stable K_C set come from the same analysis as x
(:func:`afmcore.loop_analysis.analyze_loop`, not a re-implementation).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign, NotchParams, PidParams
from afmcore.loop_analysis import LoopAnalysis, analyze_loop
from afmcore.models import ZpkModel
from afmcore.zaxis.physics import ZTwinParams, z_loop_plant

__all__ = [
    "z_notch",
    "z_pi_design",
    "z_loop_transfer",
    "analyze_z_loop",
    "sensitivity",
    "ZLoopSettings",
]


def z_notch(resonance_hz: float, zero_damping_ratio: float = 0.02, pole_ratio: float = 1.0):
    """A notch D on the z resonance with unit DC gain: zeros −ζf ± jf·√(1−ζ²) (the plant's
    poles), two real poles at ``pole_ratio``·f (critically damped: no phase lead)."""
    f = float(resonance_hz)
    wz2 = f * f  # |zero|² in Hz² (ζ²f² + f²(1 − ζ²))
    p = pole_ratio * f
    return NotchParams(
        gain=(p * p) / wz2,
        zero_freq_hz=f * float(np.sqrt(1 - zero_damping_ratio**2)),
        zero_damping_hz=zero_damping_ratio * f,
        pole1_hz=p,
        pole2_hz=p,
    )


def z_pi_design(
    ki: float,
    kp: float = 0.0,
    kd: float = 0.0,
    notch_hz: float | None = None,
    notch_damping_ratio: float = 0.02,
    pi_hz: float = 0.01,
    sigma_hz: float = 50_000.0,
    notch_pole_ratio: float = 1.0,
) -> ControllerDesign:
    """A z-loop ControllerDesign (K_C = 1): PI(D) gains ``kp`` (V/V), ``ki`` (V/V/s),
    ``kd`` (V·s/V); a notch at ``notch_hz`` (None: no notch). ``pi_hz`` is the integrator's
    leak pole (≈ 0: a pure integrator), ``sigma_hz`` the derivative filter; the notch's
    zero damping ``notch_damping_ratio`` and poles at ``notch_pole_ratio``·``notch_hz``
    (:func:`z_notch`)."""
    pid = PidParams(kp=kp, ki=ki, kd=kd, pi_hz=pi_hz, sigma_hz=sigma_hz)
    if notch_hz is None:
        return ControllerDesign(kc=1.0, pid=pid, notch_enabled=False)
    return ControllerDesign(
        kc=1.0,
        pid=pid,
        notch=z_notch(notch_hz, notch_damping_ratio, notch_pole_ratio),
        notch_enabled=True,
    )


def z_loop_transfer(params: ZTwinParams, design: ControllerDesign, true: bool = False) -> ZpkModel:
    """L(s) = K_C·C₀·D·P (P: :func:`z_loop_plant`, nominal or ``true``)."""
    return design.model() * z_loop_plant(params, true=true)


def analyze_z_loop(
    params: ZTwinParams,
    design: ControllerDesign,
    true: bool = False,
    freq_hz: np.ndarray | None = None,
) -> LoopAnalysis:
    """Margins, exact stable K_C set, bandwidth, Bode of the z loop, by
    :func:`afmcore.loop_analysis.analyze_loop` on the z plant (nominal or ``true``).
    The default grid spans 1 Hz … the Nyquist frequency."""
    if not isinstance(design, ControllerDesign):
        raise ParameterError("design", "expected a ControllerDesign")
    try:
        plant, grid = _plant_and_grid(params, bool(true))
    except TypeError:  # params holding an unhashable value: built for this call
        plant, grid = _plant_and_grid.__wrapped__(params, bool(true))
    return analyze_loop(plant, design, freq_hz=grid if freq_hz is None else freq_hz)


@lru_cache(maxsize=32)
def _plant_and_grid(params: ZTwinParams, true: bool) -> tuple[ZpkModel, np.ndarray]:
    """The z plant (:func:`z_loop_plant`) and the default grid (1 Hz … Nyquist, 1500
    points, read-only) of ``params``, built once per value (a gain move re-analyses the
    same plant: building it again cost the z analysis ~0.1 ms a call, the x axis's
    callers pass theirs)."""
    grid = np.geomspace(1.0, params.sample_rate_hz / 2, 1500)
    grid.setflags(write=False)
    return z_loop_plant(params, true=true), grid


def sensitivity(params: ZTwinParams, design: ControllerDesign, freq_hz, true: bool = False):
    """S(jω) = 1/(1 + L): the deflection error per unit of surface (+ coupling) motion."""
    f = np.asarray(freq_hz, float)
    lf = design.model().freqresp(f) * z_loop_plant(params, true=true).freqresp(f)
    return 1.0 / (1.0 + lf)


@dataclass(frozen=True)
class ZLoopSettings:
    """The constant-force loop's settings: ``design`` (K_C·C₀·D on deflection volts),
    ``setpoint_nm`` (deflection set point; the force set point is k·δ_set nN),
    ``feedforward`` one of "none" | "coupling" | "previous_line" | "both"
    (:mod:`afmcore.zaxis.feedforward`)."""

    design: ControllerDesign
    setpoint_nm: float = 20.0
    feedforward: str = "none"

    def __post_init__(self) -> None:
        from afmcore.validation import check_range

        if not isinstance(self.design, ControllerDesign):
            raise ParameterError("z.design", "expected a ControllerDesign")
        check_range(self.setpoint_nm, "z.setpoint_nm", 0.0, 1e4)
        if self.feedforward not in FEEDFORWARD_MODES:
            raise ParameterError(
                "z.feedforward", f"one of {FEEDFORWARD_MODES}, got {self.feedforward!r}"
            )


FEEDFORWARD_MODES = ("none", "coupling", "previous_line", "both")
