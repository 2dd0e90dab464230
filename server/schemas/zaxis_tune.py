"""Bodies of the z plant's identification and the z auto-tune on the live scanner (issue 21,
items 3–4): ``POST /zaxis/identify``, ``GET /zaxis/model``, ``POST /zaxis/tune``.

Every number is finite (NaN/inf are a 422 naming the field: the models' ``allow_inf_nan``
is off, :class:`server.schemas.common.StrictModel`).
"""

from __future__ import annotations

from pydantic import Field

from server.schemas.common import ResponseModel, StrictModel, bounded_int

__all__ = [
    "ZIdentifyRequest",
    "ZIdentifyOut",
    "ZModelOut",
    "ZTuneRequest",
    "ZTuneOut",
]


class ZIdentifyRequest(StrictModel):
    """A multisine on the z drive in contact (:func:`afmcore.zaxis.identify.identify_z_plant`),
    then (``coupling``, default on) the x→z coupling: a multisine on the x drive, open
    loop, with the z loop held in contact (:func:`afmcore.zaxis.coupling_id.identify_coupling`).
    With ``activate`` both become the z model; the "coupling" and "both" feedforward then
    predict the coupling with the identified ratio (``coupling_source: "identified"``)."""

    fmin_hz: float = Field(200.0, gt=0, le=1e6, description="lowest excited line (Hz)")
    fmax_hz: float = Field(
        20_000.0, gt=0, le=1e6, description="highest excited line (Hz), below Nyquist"
    )
    amplitude_v: float = Field(0.004, ge=1e-6, le=1.0, description="multisine peak on z (V)")
    setpoint_nm: float = Field(50.0, ge=1.0, le=1000.0, description="contact deflection (nm)")
    seed: bounded_int(0, 2**31 - 1) = Field(0, description="the multisine's phases and the noise")
    activate: bool = Field(
        False,
        description="make the identified plant the z model the gate, GET /analysis/z and the "
        "z tuner use (through the gate: refused if the active z loop would be refused on it), "
        "and the identified coupling the one the z feedforward uses",
    )
    coupling: bool = Field(
        True,
        description="also identify the x→z coupling (false: the z plant only; the coupling "
        "stays the nominal one)",
    )
    coupling_fmin_hz: float = Field(
        10.0, gt=0, le=1e6, description="the coupling test's lowest excited x line (Hz)"
    )
    coupling_fmax_hz: float = Field(
        1500.0,
        gt=0,
        le=1e6,
        description="the coupling test's highest x line (Hz): past the x resonance",
    )
    coupling_amplitude_v: float = Field(
        0.1,
        ge=1e-4,
        le=2.0,
        description="the x multisine's peak (V): 0.1 V moves the default twin's x ≈ ±0.55 µm; "
        "a test that loses contact or trips the z guard is refused (409)",
    )


class ZModelOut(ResponseModel):
    source: str = Field(..., description='"identified" or "nominal" (the twin\'s stated z piezo)')
    resonance_hz: float
    damping_ratio: float
    dc_gain_v_per_v: float = Field(..., description="static gain, z drive V → deflection V")
    coupling_source: str = Field(
        ...,
        description='the x→z coupling the "coupling"/"both" z feedforward uses: "identified" '
        '(POST /zaxis/identify with activate) or "nominal" (the twin\'s stated ratio)',
    )
    coupling_ratio: float = Field(
        ..., description="that coupling: nm of z per nm of x position (x→z)"
    )
    nominal: dict = Field(..., description="the nominal twin's resonance, damping and gain")
    identification: dict | None = Field(None, description="the stored identification record")


class ZIdentifyOut(ResponseModel):
    resonance_hz: float = Field(..., description="the fitted pole pair's natural frequency")
    damping_ratio: float
    dc_gain_v_per_v: float = Field(..., description="the fit's static gain (V/V)")
    fit_errors: dict = Field(
        ...,
        description="the fit's magnitude errors over the band: e_mag_median, e_mag_p90, "
        "e_mag_max (relative, as afmtune fit reports them)",
    )
    contact_lost_samples: int = Field(..., description="0: in contact throughout the test")
    delay_removed_s: float
    band_hz: list[float]
    frf: dict = Field(
        ..., description="the measured FRF (≤ 400 points): freq_hz, mag_db, phase_deg"
    )
    analysis: dict = Field(
        ..., description="the active z loop on the identified plant: margins, bandwidth, verdict"
    )
    coupling: dict | None = Field(
        None,
        description="the identified x→z coupling (null: not asked for): ratio (nm/nm), "
        "phase_deg, ratio_spread, resonance_hz and peak_nm_per_v (the x resonance as it "
        "shows in z), band_hz, amplitude_v, contact_lost_samples, stopped_samples, "
        "fit_errors, and frf (x drive V → deflection nm, ≤ 400 points)",
    )
    activated: bool
    model: ZModelOut = Field(..., description="the active z model after this request")


class ZTuneRequest(StrictModel):
    """Tune the z loop for a line rate and a sample (:func:`afmcore.zaxis.certify.tune_and_certify`
    on the active z model)."""

    line_rate_hz: float | None = Field(
        None,
        ge=0.5,
        le=500.0,
        description="the line rate to certify (Hz; default: the live scan's; the scan's bounds)",
    )
    roughness_nm: float | None = Field(
        None,
        gt=0,
        le=1000.0,
        description="a stated rms roughness (nm); omitted: the heights of the last "
        "constant-force frame (topography + error)",
    )
    corr_length_nm: float = Field(
        100.0, gt=0, le=1e5, description="correlation length of a stated roughness (nm)"
    )
    setpoint_nm: float | None = Field(
        None,
        ge=1.0,
        le=1000.0,
        description="the deflection set point (nm); omitted: 1.2 × the certified minimum",
    )
    notch: bool = Field(True, description="tune with a notch on the z resonance")
    apply: bool = Field(
        False,
        description="make the tuned z loop active (through the z gate: refused → nothing "
        "changes); false: a proposal only",
    )


class ZTuneOut(ResponseModel):
    z: dict = Field(..., description="the tuned z loop: a PATCH /controller z body")
    certificate: dict = Field(
        ...,
        description="margins, z bandwidth, force_error_bound_nN, min_setpoint_nm, "
        "contact_margin_nm, contact_rate_limit_hz (the highest certified line rate), "
        "true_plant (the twin's truth) …",
    )
    spectrum: dict = Field(..., description="the sample tuned for: source, run_id, frame_id …")
    candidates: int
    accepted: int
    analysis: dict = Field(..., description="the z gate's view of the tuned loop (no Bode)")
    applied: bool
    state_version: int | None = None
