"""/api/v1/zaxis — the z plant identified on the live scanner and the z loop tuned for it
(issue 21, items 3–4).

* ``POST /zaxis/identify``: a multisine on the z drive in contact
  (:func:`afmcore.zaxis.identify.identify_z_plant` on the live twin's z axis: its true z
  plant, hysteresis, creep, noise and converters); the fitted resonance, damping, static
  gain and the fit's errors, the FRF, and the active z loop analysed on that plant. Then,
  unless ``coupling`` is false, the x→z coupling
  (:func:`afmcore.zaxis.coupling_id.identify_coupling` on the live twin's x profile — its
  true x plant — and z twin: an x multisine open loop, the z loop held in contact): its
  ratio, the x resonance as it shows in z, the FRF; a test that lost contact or tripped the
  z guard is refused (409, nothing changes). With ``activate`` the plant becomes the z model
  (:mod:`server.zmodel`) the z gate, ``GET /analysis/z`` and the z tuner analyse, and the
  identified coupling the one the "coupling"/"both" feedforward predicts with
  (``coupling_source: "identified"`` in ``GET /zaxis/model``) — through the gate: in
  constant-force imaging, an active z loop the gate would refuse on the identified plant
  refuses the activation (409, its reasons; nothing changes). Refused (409) while a scan
  runs or the scanner is busy, and on a backend without a z channel (a bridged scanner: 409
  naming the missing z channel).
* ``GET /zaxis/model``: the active z model and the coupling in use (``coupling_source``);
  ``DELETE /zaxis/model``: back to the nominal twin and its stated coupling (through the
  gate likewise).
* ``POST /zaxis/tune``: :func:`afmcore.zaxis.certify.tune_and_certify` on the active z model
  for the live line rate (or ``line_rate_hz``) and the heights of the last constant-force
  frame (:mod:`server.zspectrum`), or a stated ``roughness_nm``; the certificate (margins, z
  bandwidth, force-error bound, minimum set point, contact margin, highest certified rate
  ``contact_rate_limit_hz``; on the twin ``true_plant``: the margins on its true z plant)
  and the tuned z loop as a ``PATCH /controller`` ``z`` body. A **proposal** unless
  ``apply``: then the z loop (keeping the active feedforward) goes through the gate as a
  PATCH /controller would (refused: 409, nothing changes).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Annotated

import numpy as np
from fastapi import Body

from afmcore.errors import ParameterError
from server.capabilities import z_axis_device
from server.deps import LiveDep, ScannerDep, StoreDep
from server.errors import Refused, unprocessable
from server.routers import protected_router
from server.schemas.analysis import RefusalOut
from server.schemas.zaxis import ZIn
from server.schemas.zaxis_tune import (
    ZIdentifyOut,
    ZIdentifyRequest,
    ZModelOut,
    ZTuneOut,
    ZTuneRequest,
)
from server.zgate import plant_of, z_analysis_body, z_reasons
from server.zmodel import (
    identified_params,
    plant_body,
    plant_record,
    push_coupling,
    save_record,
)

__all__ = ["router", "z_in_of", "NO_Z_CHANNEL"]

router = protected_router("zaxis", "/zaxis")

_409 = {409: {"model": RefusalOut, "description": "Scanning, busy, no z channel, or unsafe"}}
#: the refusal on a backend without a z axis
NO_Z_CHANNEL = (
    "this scanner has no z channel (z drive and deflection): the z plant can be identified "
    "on the in-process twin only, until a bridge z channel exists"
)
#: points of the FRF in the identification's answer
FRF_POINTS = 400

#: the request examples (Swagger's "Try it out"; tests/test_openapi_examples.py posts each)
IDENTIFY_EXAMPLES = {
    "multisine": {
        "summary": "The z plant (200 Hz – 20 kHz on z) and the x→z coupling (10 Hz – 1.5 kHz "
        "on x, z held) at 50 nm; make both the z model",
        "description": "409 while a scan runs, or on a scanner without a z channel. The "
        '"coupling"/"both" z feedforward then uses the identified coupling '
        '(GET /zaxis/model: coupling_source "identified"). `"coupling": false` identifies '
        "the z plant only (the coupling stays the nominal one).",
        "value": {
            "fmin_hz": 200.0,
            "fmax_hz": 20000.0,
            "setpoint_nm": 50.0,
            "coupling": True,
            "coupling_fmin_hz": 10.0,
            "coupling_fmax_hz": 1500.0,
            "coupling_amplitude_v": 0.1,
            "activate": True,
        },
    },
}
TUNE_EXAMPLES = {
    "roughness": {
        "summary": "Tune for a stated 2 nm rms roughness at 150 Hz lines (a proposal)",
        "value": {"roughness_nm": 2.0, "line_rate_hz": 150.0, "apply": False},
    },
    "last_frame": {
        "summary": "Tune for the last constant-force frame at the live line rate, and apply",
        "description": "409 when there is no constant-force frame yet, or the gate refuses.",
        "value": {"apply": True},
    },
}


def _x_profile(scanner):
    """The live twin's x profile (its true x plant included), or 409 naming the missing z
    channel (a device with a z axis but no x twin profile)."""
    from afmcore.twin.profile import TwinProfile

    profile = getattr(z_axis_device(scanner.backend), "profile", None)
    if not isinstance(profile, TwinProfile):
        raise Refused(NO_Z_CHANNEL, field="z channel")
    return profile


def _z_engine_params(scanner):
    """The live twin's z parameters (its truth), or 409 naming the missing z channel."""
    device = z_axis_device(scanner.backend)
    z_axis = getattr(device, "z_axis", None) if device is not None else None
    params = getattr(z_axis, "params", None)
    if params is None:
        raise Refused(NO_Z_CHANNEL, field="z channel")
    return params, z_axis


def _activate_plant(live, store, plant, record: dict | None, backend=None) -> None:
    """Make ``plant`` (None: the nominal twin) the gate's z model: refused (409) if the
    active z loop runs (constant force) and the gate would refuse it there; persisted,
    then the limits change (the cached verdicts go) and ``backend``'s z axis is told the
    coupling its feedforward uses (the record's identified one, else its stated one)."""
    new_limits = replace(live.limits, z_plant=plant)
    snap = live.snapshot()
    if snap.scan.imaging == "constant_force":
        reasons = z_reasons(snap.controller.z, new_limits)
        if reasons:
            msg = "; ".join(r["message"] for r in reasons)
            raise Refused(
                f"refused: the active z loop would be refused on this z plant: {msg}",
                reasons=reasons,
            )
    save_record(store, record)
    live.set_limits(new_limits)
    if backend is not None:
        push_coupling(backend, record)


def _frf_body(frf) -> dict:
    f = np.asarray(frf.freq_hz, float)
    idx = np.unique(np.linspace(0, len(f) - 1, min(FRF_POINTS, len(f))).astype(int))
    g = np.asarray(frf.response)[idx]
    return {
        "freq_hz": f[idx].tolist(),
        "mag_db": (20 * np.log10(np.abs(g))).tolist(),
        "phase_deg": np.degrees(np.angle(g)).tolist(),
    }


@router.post(
    "/identify",
    response_model=ZIdentifyOut,
    responses=_409,
    summary="Identify the z plant in contact on the live scanner (refused while scanning)",
)
def identify_z(
    body: Annotated[ZIdentifyRequest, Body(openapi_examples=IDENTIFY_EXAMPLES)],
    live: LiveDep,
    scanner: ScannerDep,
    store: StoreDep,
) -> dict:
    from afmcore.zaxis.identify import identify_z_plant

    params, _ = _z_engine_params(scanner)
    if not body.fmin_hz < body.fmax_hz:
        raise unprocessable("fmax_hz", f"must be > fmin_hz ({body.fmin_hz:g})")
    nyq = params.sample_rate_hz / 2
    if not body.fmax_hz < nyq:
        raise unprocessable("fmax_hz", f"must be below the Nyquist frequency {nyq:g} Hz")
    x_profile = _x_profile(scanner) if body.coupling else None
    if body.coupling:
        if not body.coupling_fmin_hz < body.coupling_fmax_hz:
            raise unprocessable(
                "coupling_fmax_hz", f"must be > coupling_fmin_hz ({body.coupling_fmin_hz:g})"
            )
        if not body.coupling_fmax_hz < nyq:
            raise unprocessable(
                "coupling_fmax_hz", f"must be below the Nyquist frequency {nyq:g} Hz"
            )
    with scanner.idle_change("z identification", "stop the scan before identifying the z plant"):
        ident = identify_z_plant(
            params,
            fmin_hz=body.fmin_hz,
            fmax_hz=body.fmax_hz,
            amplitude_v=body.amplitude_v,
            setpoint_nm=body.setpoint_nm,
            rng=np.random.default_rng(body.seed),
        )
        coupling = _identify_coupling(body, x_profile, params, scanner) if body.coupling else None
    record = plant_record(ident, body.seed, (body.fmin_hz, body.fmax_hz), coupling)
    try:
        plant = identified_params(
            plant_of(None),
            ident.resonance_hz,
            ident.damping_ratio,
            ident.dc_gain_v_per_v,
            None if coupling is None else coupling.ratio,
        )
    except ParameterError as exc:
        raise Refused(f"the identification is not a z plant: {exc}", field=exc.field) from None
    snap = live.snapshot()
    analysis = z_analysis_body(
        snap.controller.z,
        replace(live.limits, z_plant=plant),
        bode=False,
        imaging=snap.scan.imaging,
    )
    if body.activate:
        _activate_plant(live, store, plant, record, scanner.backend)
    return {
        **record,
        "coupling": None
        if coupling is None
        else {**coupling.to_dict(), "frf": _frf_body(coupling.frf)},
        "contact_lost_samples": ident.contact_lost_samples,
        "delay_removed_s": ident.delay_removed_s,
        "frf": _frf_body(ident.frf),
        "analysis": analysis,
        "activated": bool(body.activate),
        "model": plant_body(live.limits, store),
    }


def _identify_coupling(body: ZIdentifyRequest, x_profile, params, scanner):
    """The x→z coupling test on the live twin (its x profile, its z twin and guard); 409
    when the test was not valid (contact lost, the z guard tripped), naming the way out."""
    from afmcore.zaxis.coupling_id import identify_coupling

    _, z_axis = _z_engine_params(scanner)
    try:
        c = identify_coupling(
            x_profile,
            params,
            fmin_hz=body.coupling_fmin_hz,
            fmax_hz=body.coupling_fmax_hz,
            amplitude_v=body.coupling_amplitude_v,
            setpoint_nm=body.setpoint_nm,
            seed=body.seed,
            safety=getattr(z_axis, "safety", None),
        )
    except ParameterError as exc:
        name = {"amplitude_v": "coupling_amplitude_v", "fmin_hz": "coupling_fmin_hz",
                "fmax_hz": "coupling_fmax_hz"}.get(exc.field, exc.field)  # fmt: skip
        raise unprocessable(name, exc.reason) from None
    if not c.valid:
        raise Refused(
            f"the coupling test was not valid: {c.contact_lost_samples} samples lost contact, "
            f"{c.stopped_samples} stopped by the z guard (deflection "
            f"{c.deflection_range_nm[0]:.1f}…{c.deflection_range_nm[1]:.1f} nm); lower "
            "coupling_amplitude_v or raise setpoint_nm; nothing was changed",
            field="coupling_amplitude_v",
        )
    return c


@router.get("/model", response_model=ZModelOut, summary="The z model the z gate analyses")
def get_z_model(live: LiveDep, store: StoreDep) -> dict:
    return plant_body(live.limits, store)


@router.delete(
    "/model", response_model=ZModelOut, responses=_409, summary="Back to the nominal z model"
)
def reset_z_model(live: LiveDep, store: StoreDep, scanner: ScannerDep) -> dict:
    _activate_plant(live, store, None, None, scanner.backend)
    return plant_body(live.limits, store)


def z_in_of(design, setpoint_nm: float, feedforward: str) -> ZIn:
    """The ``ZIn`` of a z :class:`~afmcore.feedback.ControllerDesign` (K_C = 1, the
    :func:`afmcore.zaxis.loop.z_pi_design` form the tuner builds): the notch's centre, zero
    damping ratio and pole ratio recovered from its zeros and poles."""
    pid = design.pid
    if design.kc != 1.0:
        raise ParameterError("z.kc", "the z loop has no K_C (expected 1)")
    notch = {"notch_enabled": bool(design.notch_enabled)}
    if design.notch_enabled:
        n = design.notch
        f = math.hypot(n.zero_freq_hz, n.zero_damping_hz)  # |zero| = the centre
        notch.update(
            notch_hz=f,
            notch_damping_ratio=n.zero_damping_hz / f,
            notch_pole_ratio=n.pole1_hz / f,
        )
    return ZIn(
        kp=float(pid.kp),
        ki=float(pid.ki),
        kd=float(pid.kd),
        setpoint_nm=float(setpoint_nm),
        feedforward=feedforward,
        **notch,
    )


def _spectrum(body: ZTuneRequest, params, rate_hz: float, scanner, store, scan):
    from afmcore.zaxis.certify import stated_roughness_spectrum
    from server.zspectrum import frame_heights, image_spectrum, resolution

    if body.roughness_nm is not None:
        with np.errstate(all="ignore"):  # an underflowed PSD is checked below
            spec = stated_roughness_spectrum(
                params,
                rate_hz,
                body.roughness_nm,
                body.corr_length_nm,
                scan_size_um=scan.scan_size_um,
                pixels=scan.pixels,
            )
        a = spec.amplitude_nm
        if not (np.isfinite(a).all() and a.sum() > 0):  # the Gaussian PSD underflowed
            raise unprocessable(
                "corr_length_nm",
                f"{body.corr_length_nm:g} nm is too long for a {scan.scan_size_um:g} µm line: "
                "no height is left at the line's harmonics; state a shorter one",
            )
        return spec, {
            "source": "roughness",
            "roughness_nm": body.roughness_nm,
            "corr_length_nm": body.corr_length_nm,
            "scan_size_um": scan.scan_size_um,
        }
    fr = frame_heights(scanner, store)
    spec = image_spectrum(fr["heights_nm"], fr["scan_size_um"], rate_hz, params.sample_rate_hz)
    info = {k: fr[k] for k in ("run_id", "frame_id", "scan_size_um", "scan_rate_hz")}
    res = resolution(fr["heights_nm"], fr["scan_size_um"])
    return spec, {"source": "frame", "pixels": int(fr["heights_nm"].shape[0]), **info, **res}


@router.post(
    "/tune",
    response_model=ZTuneOut,
    responses={**_409, 422: {"description": "Bad input, or no z loop meets the margins"}},
    summary="Tune and certify the z loop for the line rate and the last frame's sample",
)
def tune_z(
    body: Annotated[ZTuneRequest, Body(openapi_examples=TUNE_EXAMPLES)],
    live: LiveDep,
    scanner: ScannerDep,
    store: StoreDep,
) -> dict:
    from afmcore.zaxis.certify import (
        certificate_failures,
        true_plant_margins,
        tune_and_certify,
    )

    snap = live.snapshot()
    limits = live.limits
    params = plant_of(limits)
    rate = body.line_rate_hz if body.line_rate_hz is not None else snap.scan.scan_rate_hz
    spec, spec_info = _spectrum(body, params, float(rate), scanner, store, snap.scan)
    device = z_axis_device(scanner.backend)
    z_axis = getattr(device, "z_axis", None) if device is not None else None
    safety = getattr(z_axis, "safety", None)
    tuned = tune_and_certify(
        params,
        spec,
        setpoint_nm=body.setpoint_nm,
        min_gm_db=max(5.0, limits.min_gain_margin_db),
        min_pm_deg=max(30.0, limits.min_phase_margin_deg),
        notch=body.notch,
        safety=safety,
    )
    cert = dict(tuned.certificate)
    truth = getattr(z_axis, "params", None)
    cert["true_plant"] = true_plant_margins(truth, tuned.design) if truth is not None else None
    cert["plant"] = "identified" if limits.z_plant is not None else "nominal"
    cert["sample_resolved"] = spec_info.get("resolved", True)  # a stated roughness: yes
    if "warning" in spec_info:
        cert["warning"] = spec_info["warning"]
    # the CLI's verdict (afmcore.zaxis.certify.certificate_failures); a frame too coarse to
    # hold the sample's height content is a failure too: the twin exceeded such bounds
    # (64 px over 2.4 µm: 2.14 nN measured against 2.05 nN)
    failures = certificate_failures(cert)
    if not cert["sample_resolved"]:
        failures.append(cert.get("warning") or "the frame does not resolve the sample")
    cert["certified"], cert["failures"] = not failures, failures
    try:
        z = z_in_of(tuned.design, tuned.setpoint_nm, snap.controller.z.feedforward)
    except (ParameterError, ValueError) as exc:
        raise unprocessable(
            "setpoint_nm", f"the tuned z loop is outside the bounds: {exc}"
        ) from None
    analysis = z_analysis_body(
        z, limits, bode=False, version=snap.version, imaging="constant_force"
    )
    applied, version = False, snap.version
    if body.apply:
        out = live.apply_controller(snap.controller.model_copy(update={"z": z}), bode=False)
        applied, version = True, out.get("state_version", live.version)
    return {
        "z": z.model_dump(),
        "certificate": cert,
        "spectrum": spec_info,
        "candidates": tuned.candidates,
        "accepted": tuned.accepted,
        "analysis": analysis,
        "applied": applied,
        "state_version": version,
    }
