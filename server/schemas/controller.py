"""The controller of Fig. 3: notch D(s) (Eq. 5), PID K_C·C₀(s) (Eq. 6), optimal-inverse
feedforward weights (Eqs. 8-9) and the operating mode.

The bounds are :mod:`afmcore.bounds` (the server's safety bounds, tighter than the
physical ones the afmcore dataclasses check). Rules that span
fields are checked by building the afmcore objects, whose errors name the field.
``PUT`` takes the complete controller (every field required, as ``GET`` returns it);
``PATCH`` takes any subset, nested objects included.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, create_model, field_validator, model_validator

from afmcore.bounds import (
    INVERSION_BOUNDS,
    KC_BOUNDS,
    MIN_NONZERO_GAIN,
    MIN_NONZERO_PI_HZ,
    NOTCH_BOUNDS,
    PID_BOUNDS,
)
from afmcore.feedback import ControllerDesign, NotchParams, PidParams
from afmcore.ilc import SETTINGS_BOUNDS, IlcSettings
from afmcore.inversion import InversionWeights
from afmcore.scan_rules import MODES
from server.schemas.analysis import AnalysisOut
from server.schemas.common import StrictModel, bounded_int
from server.schemas.zaxis import ZIn, ZPatch

__all__ = [
    "Mode",
    "NotchIn",
    "PidIn",
    "InversionIn",
    "IlcIn",
    "ControllerConfig",
    "ControllerPatch",
    "ControllerApplied",
    "paper_controller",
]

#: the operating modes (:data:`afmcore.scan_rules.MODES`)
Mode = Literal[MODES]

# (ge, le, description) of each field, shared by the full and the partial models
_NOTCH, _PID, _INV = NOTCH_BOUNDS, PID_BOUNDS, INVERSION_BOUNDS
# the learning feedforward's settings: bounds from afmcore.ilc (IlcSettings checks the same)
_ILC_DESC = {
    "gain": "ρ, learning gain per line: 0 < ρ ≤ 1",
    "band_hz": "highest frequency learned (Hz); bins with too large a model uncertainty are "
    "not learned either",
    "diverge_lines": "lines of growing error that stop the learning (fallback to the best drive)",
    "limit_margin": "fraction of the amplifier's half range and slew the learned drive may use",
    "converge_pct": "learnable (in-band RMS) error counted as converged (% of A_x,opt)",
}
_ILC_DEFAULTS = IlcSettings()


#: an integer in its bounds that also accepts an integral JSON number (38.0)
DivergeLines = bounded_int(*SETTINGS_BOUNDS["diverge_lines"])


def _ilc_field(name: str, required_default: bool = True):
    lo, hi = SETTINGS_BOUNDS[name]
    default = getattr(_ILC_DEFAULTS, name) if required_default else None
    if isinstance(lo, int):  # the bounds live in the type (DivergeLines)
        return Field(default, description=_ILC_DESC[name])
    lower = {"gt": lo} if name == "gain" else {"ge": lo}
    return Field(default, le=hi, description=_ILC_DESC[name], **lower)


def _f(spec, required: bool = True):
    lo, hi, desc = spec
    return Field(... if required else None, ge=lo, le=hi, description=desc)


def _gain_floor(v, info):
    if v is not None and 0 < v < MIN_NONZERO_GAIN:
        raise ValueError(
            f"pid.{info.field_name}: {v:.3g} is below the smallest non-zero gain "
            f"{MIN_NONZERO_GAIN:g} (0 switches the term off)"
        )
    return v


def _pole_floor(v, info):
    if v is not None and 0 < v < MIN_NONZERO_PI_HZ:
        raise ValueError(
            f"pid.{info.field_name}: {v:.3g} Hz is below the smallest non-zero integral pole "
            f"{MIN_NONZERO_PI_HZ:g} Hz (0 makes a pure integrator, which a smaller leak "
            "cannot be told from over any scan)"
        )
    return v


class _Section(StrictModel):
    """A part of the controller; ``to_afmcore`` builds its afmcore object (``AFMCORE``)
    from the same fields."""

    AFMCORE: ClassVar[type]

    def to_afmcore(self):
        return self.AFMCORE(**self.model_dump())


class _CheckedSection(_Section):
    """A part whose rules across fields are checked as it is validated, by building the
    afmcore object: its ParameterError names the field (e.g. "pid: kp, ki and kd are all
    zero", "r_low, q_low: both zero makes R + G*QG = 0")."""

    @model_validator(mode="after")
    def _check(self):
        self.to_afmcore()
        return self


def _pid_floors() -> dict:
    """The validators of the PID gain and pole floors (for the full and the patch form)."""
    return {
        "_floor": field_validator("kp", "ki", "kd")(_gain_floor),
        "_pi_floor": field_validator("pi_hz")(_pole_floor),
    }


def _float_part(
    name: str,
    table: dict,
    afmcore: type | None = None,
    *,
    checked: bool = False,
    doc: str | None = None,
    **validators,
) -> type[StrictModel]:
    """A part of the controller whose fields are the rows of ``table`` (ge, le,
    description), all numbers. With ``afmcore``, the full part (as PUT takes it and GET
    returns it): every field required, and ``to_afmcore`` builds that object (on
    validation too if ``checked``). Without, the PATCH form: each field may be omitted or
    null (keep the active value), with the same bounds."""
    required = afmcore is not None
    kind = float if required else float | None
    fields: dict = {key: (kind, _f(spec, required)) for key, spec in table.items()}
    base = StrictModel
    if required:
        base = _CheckedSection if checked else _Section
        fields["AFMCORE"] = (ClassVar[type], afmcore)
    return create_model(name, __base__=base, __doc__=doc, __validators__=validators, **fields)


NotchIn = _float_part(
    "NotchIn",
    _NOTCH,
    NotchParams,
    doc="D(s) = gain·(s − 2πz)(s − 2πz*)/((s + 2π·pole1)(s + 2π·pole2)), z = −damping + j·freq.",
)
PidIn = _float_part(
    "PidIn",
    _PID,
    PidParams,
    checked=True,
    doc="C₀(s) = K_P + K_I/(s + 2πp_i) + K_D·s·(2πσ)²/(s + 2πσ)² (Eq. 6, without K_C).",
    **_pid_floors(),
)
InversionIn = _float_part(
    "InversionIn",
    _INV,
    InversionWeights,
    checked=True,
    doc="Weights of the optimal inverse (Eq. 8): (R, Q) = (r_low, q_low) below ``cutoff_hz``\n"
    "and (r_high, q_high) above. The paper: R = 0, Q = 1 up to 650 Hz, R = 1, Q = 0 above.",
)


class IlcIn(_Section):
    """Settings of the learning feedforward of mode "ilc" (:class:`afmcore.ilc.IlcSettings`,
    the same fields and bounds): u_{k+1} = u_k + ρ·P̂⁻¹·e_k on the learned band, seeded
    with u_opt (Eq. 9)."""

    gain: float = _ilc_field("gain")
    band_hz: float = _ilc_field("band_hz")
    diverge_lines: DivergeLines = _ilc_field("diverge_lines")
    limit_margin: float = _ilc_field("limit_margin")
    converge_pct: float = _ilc_field("converge_pct")
    transient_model: bool = Field(
        _ILC_DEFAULTS.transient_model,
        description="remove the model-predicted transient of a drive change before the update",
    )

    AFMCORE = IlcSettings


class ControllerConfig(StrictModel):
    """The complete controller. ``mode``: "dc" (DC-gain open loop, Eq. 11), "fb" (notch + PID
    feedback only), "inv" (feedback + optimal-inverse feedforward, Eq. 12) or "ilc" (as
    "inv", with the feedforward learned line by line from u_opt; settings in ``ilc``, which
    may be omitted: the defaults)."""

    kc: float = Field(..., ge=KC_BOUNDS[0], le=KC_BOUNDS[1], description="K_C, loop gain (Eq. 6)")
    mode: Mode = Field(..., description="dc | fb | inv | ilc")
    notch_enabled: bool = Field(..., description="cascade the notch D(s) with the PID")
    notch: NotchIn
    pid: PidIn
    inversion: InversionIn
    ilc: IlcIn = Field(default_factory=IlcIn, description='learning settings (mode "ilc")')
    z: ZIn = Field(
        default_factory=ZIn,
        description="the z loop of constant-force imaging. May be omitted: PUT /controller "
        "without z keeps the active z loop (GET → PUT still round-trips, z included), and a "
        "stored design saved without z (or before z existed) keeps the active z loop when "
        "applied; a body WITH z sets it (through the z gate either way)",
    )

    def design(self) -> ControllerDesign:
        return ControllerDesign(
            kc=self.kc,
            pid=self.pid.to_afmcore(),
            notch=self.notch.to_afmcore(),
            notch_enabled=self.notch_enabled,
        )

    def weights(self) -> InversionWeights:
        return self.inversion.to_afmcore()

    def ilc_settings(self) -> IlcSettings:
        return self.ilc.to_afmcore()


class ControllerApplied(ControllerConfig):
    """The answer of PUT/PATCH /controller: the controller now active (the fields of GET
    /controller) and ``analysis``, the verdict the safety gate computed for it — the body
    of GET /analysis for the state this change committed — so a client needs no second
    request. Drop ``analysis`` to PUT it back."""

    analysis: AnalysisOut = Field(
        ..., description="GET /analysis of the state this change committed (state_version)"
    )


NotchPatch = _float_part("NotchPatch", _NOTCH)
PidPatch = _float_part("PidPatch", _PID, **_pid_floors())
InversionPatch = _float_part("InversionPatch", _INV)


class IlcPatch(StrictModel):
    gain: float | None = _ilc_field("gain", False)
    band_hz: float | None = _ilc_field("band_hz", False)
    diverge_lines: DivergeLines | None = _ilc_field("diverge_lines", False)
    limit_margin: float | None = _ilc_field("limit_margin", False)
    converge_pct: float | None = _ilc_field("converge_pct", False)
    transient_model: bool | None = None


class ControllerPatch(StrictModel):
    """Any subset of the controller; omitted (or null) fields keep their active values."""

    kc: float | None = Field(None, ge=KC_BOUNDS[0], le=KC_BOUNDS[1])
    mode: Mode | None = None
    notch_enabled: bool | None = None
    notch: NotchPatch | None = None
    pid: PidPatch | None = None
    inversion: InversionPatch | None = None
    ilc: IlcPatch | None = None
    z: ZPatch | None = None

    def apply_to(self, current: ControllerConfig) -> ControllerConfig:
        """The merged controller (raises pydantic.ValidationError if the merge is invalid)."""
        data = current.model_dump()
        for key, value in self.model_dump(exclude_none=True).items():
            if isinstance(value, dict):
                data[key].update(value)
            else:
                data[key] = value
        return ControllerConfig.model_validate(data)


def paper_controller() -> ControllerConfig:
    """The paper's controller: notch (Eq. 5), PID (Eq. 6) with K_C = 1, 650 Hz inversion."""
    from dataclasses import asdict

    from afmcore.feedback import paper_design

    d = paper_design()
    w = InversionWeights()
    return ControllerConfig.model_validate(
        {
            "kc": d.kc,
            "mode": "inv",
            "notch_enabled": d.notch_enabled,
            "notch": asdict(d.notch),
            "pid": asdict(d.pid),
            "inversion": {k: getattr(w, k) for k in _INV},
        }
    )
