"""/api/v1/model — the active scanner model (Eq. 1 form), FRF fitting and identification.

* ``GET``: the model with its Bode data; ``PUT``: make a given model active;
  ``POST /reset``: back to the paper's Eq. 1.
* ``POST /fit``: multipart upload of an FRF CSV (see :mod:`afmcore.frf_io`), fitted with
  :func:`afmcore.identify.fit_model`; a malformed file gives 422 with its line and column.
* ``POST /identify``: drive the live scanner open loop with a multisine or a sweep, estimate
  the FRF (periodic lines or Welch H1), fit it. Refused (409) while a scan runs.

A model only becomes active through the safety gate: if the active controller would be
unsafe with it, the request is refused (409) and the fit is returned for inspection.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, File, Form, HTTPException, UploadFile

from afmcore.models import ScannerProfile, ZpkModel, paper_scanner_profile
from server.deps import LiveDep, ScannerDep
from server.errors import Refused, unprocessable
from server.routers import COMMON_RESPONSES, PROTECTED
from server.safety import clean_json
from server.schemas.analysis import RefusalOut
from server.schemas.common import ResponseModel, clean_name
from server.schemas.model import IdentifyRequest, ModelOut, ProfileIn

router = APIRouter(
    prefix="/model", tags=["model"], dependencies=PROTECTED, responses=COMMON_RESPONSES
)

_409 = {409: {"model": RefusalOut, "description": "The active controller would be unsafe"}}


class FitOut(ResponseModel):
    fit: dict
    model: dict
    frf: dict
    errors: dict
    activated: bool


def _profile_from(body: ProfileIn) -> ScannerProfile:
    g = body.g_sensor
    try:
        model = ZpkModel(gain=g.gain, zeros_hz=g.zeros_hz or [], poles_hz=g.poles_hz)
    except ValueError as exc:
        field, _, msg = str(exc).partition(": ")
        raise unprocessable(f"g_sensor.{field}", msg or str(exc)) from None
    if not np.all(model.poles_hz.real < 0):
        i = int(np.flatnonzero(~(model.poles_hz.real < 0))[0])
        raise unprocessable(["g_sensor", "poles_hz", i], "poles must be stable (real part < 0 Hz)")
    try:
        return ScannerProfile(
            name=body.name,
            g_sensor=model,
            sensor_um_per_v=body.sensor_um_per_v,
            reference_scale=body.reference_scale,
        )
    except ValueError as exc:
        field, _, msg = str(exc).partition(": ")
        raise unprocessable(field, msg or str(exc)) from None


@router.get("", response_model=ModelOut, summary="The active model and its Bode data")
def get_model(live: LiveDep) -> dict:
    return live.model_info()


@router.put("", response_model=ModelOut, responses=_409, summary="Make a model active")
def put_model(body: ProfileIn, live: LiveDep) -> dict:
    live.apply(profile=_profile_from(body), profile_source="put")
    return live.model_info()


@router.post("/reset", response_model=ModelOut, responses=_409, summary="Back to Eq. 1")
def reset_model(live: LiveDep) -> dict:
    live.apply(profile=paper_scanner_profile(), profile_source="paper")
    return live.model_info()


def _fit_payload(frf, fit, base: ScannerProfile, name: str) -> tuple[dict, ScannerProfile]:
    profile = ScannerProfile(
        name=name,
        g_sensor=fit.model,
        sensor_um_per_v=base.sensor_um_per_v,
        reference_scale=base.reference_scale,
    )
    with np.errstate(divide="ignore"):
        e_mag_db = 20 * np.log10(fit.e_mag)
    body = clean_json(
        {
            "fit": fit.to_dict(),
            "model": profile.to_dict(),
            "frf": frf.to_dict(),
            "errors": {
                "freq_hz": fit.freq_hz,
                "e_mag": fit.e_mag,
                "e_mag_db": e_mag_db,
                "e_pha": fit.e_pha,
                "model_mag_db": 20 * np.log10(np.abs(fit.model_response)),
                "model_phase_deg": np.degrees(np.unwrap(np.angle(fit.model_response))),
            },
        }
    )
    return body, profile


MAX_FIT_POINTS = 1000


def _thin(frf, fmin_hz, fmax_hz):
    """The band [fmin, fmax], thinned to at most MAX_FIT_POINTS log-spaced points (a fit's
    cost grows with points × parameters²; an SR785 sweep has a few hundred)."""
    from afmcore.frf_io import Frf

    band = frf.band(fmin_hz, fmax_hz)
    n = len(band)
    if n <= MAX_FIT_POINTS:
        return band, None
    f = band.freq_hz
    idx = np.unique(np.searchsorted(f, np.geomspace(f[0], f[-1], MAX_FIT_POINTS)).clip(0, n - 1))
    thinned = Frf(
        f[idx], band.response[idx], None if band.coherence is None else band.coherence[idx]
    )
    return thinned, f"fitted on {len(idx)} of {n} points in the band (log-spaced)"


def _fit(frf, n_poles, n_zeros, fmin_hz, fmax_hz):
    from afmcore.identify import fit_model

    if fmin_hz is not None and fmax_hz is not None and not (fmin_hz < fmax_hz):
        raise unprocessable("fmax_hz", f"must be > fmin_hz ({fmin_hz})")
    if n_zeros > n_poles:
        raise unprocessable("n_zeros", f"must be ≤ n_poles ({n_poles})")
    try:
        lo, hi = float(frf.freq_hz[0]), float(frf.freq_hz[-1])
        if fmin_hz is not None and not (lo <= fmin_hz <= hi):
            raise ValueError(f"fmin_hz: {fmin_hz} Hz is outside the data [{lo}, {hi}] Hz")
        if fmax_hz is not None and not (lo <= fmax_hz <= hi):
            raise ValueError(f"fmax_hz: {fmax_hz} Hz is outside the data [{lo}, {hi}] Hz")
        data, note = _thin(frf, fmin_hz, fmax_hz)
        with np.errstate(all="ignore"):
            result = fit_model(data, n_poles, n_zeros)
        if note:
            result.notes.append(note)
        return result
    except (ValueError, ArithmeticError) as exc:
        field, _, msg = str(exc).partition(": ")
        if field in ("fmin_hz", "fmax_hz", "n_poles", "n_zeros"):
            raise unprocessable(field, msg) from None
        raise unprocessable("file", str(exc)) from None


def _activate(live, body: dict, profile: ScannerProfile, source: str, activate: bool) -> dict:
    body["activated"] = False
    if activate:
        try:
            live.apply(profile=profile, profile_source=source, fit=body["fit"])
        except Refused as exc:
            exc.body.update(body)
            raise
        body["activated"] = True
    return body


@router.post(
    "/fit",
    response_model=FitOut,
    responses=_409,
    summary="Fit a model to an uploaded FRF CSV (optionally make it active)",
)
def fit(
    live: LiveDep,
    file: Annotated[UploadFile, File(description="FRF CSV: freq_hz plus re/im or mag/phase")],
    n_poles: Annotated[int, Form(ge=1, le=12)] = 6,
    n_zeros: Annotated[int, Form(ge=0, le=12)] = 2,
    # omitted = the data's first / last frequency (a form cannot carry null)
    fmin_hz: Annotated[float, Form(gt=0, le=1e6, allow_inf_nan=False)] = None,  # type: ignore[assignment]
    fmax_hz: Annotated[float, Form(gt=0, le=1e6, allow_inf_nan=False)] = None,  # type: ignore[assignment]
    activate: Annotated[bool, Form()] = False,
) -> dict:
    from afmcore.frf_io import FrfFormatError, parse_frf_csv

    raw = file.file.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise HTTPException(
            422,
            [{"type": "value_error", "loc": ["body", "file"], "msg": f"not UTF-8 text: {exc}"}],
        ) from None
    name = file.filename or "upload.csv"
    try:
        frf = parse_frf_csv(text, source=name)
    except FrfFormatError as exc:
        raise HTTPException(
            422,
            [
                {
                    "type": "frf_format",
                    "loc": ["body", "file"],
                    "msg": str(exc),
                    "line": exc.line,
                    "column": exc.column,
                }
            ],
        ) from None
    except ValueError as exc:
        raise unprocessable("file", str(exc)) from None
    result = _fit(frf, n_poles, n_zeros, fmin_hz, fmax_hz)
    body, profile = _fit_payload(frf, result, live.profile, clean_name(f"fit:{name}"))
    return _activate(live, body, profile, "fit", activate)


@router.post(
    "/identify",
    response_model=FitOut,
    responses=_409,
    summary="Measure the live scanner's FRF and fit it (refused while scanning)",
)
def identify(body: IdentifyRequest, live: LiveDep, scanner: ScannerDep) -> dict:
    from afmcore.identify import estimate_frf_h1, frf_at_lines, multisine, swept_sine

    fs = live.sample_rate_hz
    if not (body.fmin_hz < body.fmax_hz):
        raise unprocessable("fmax_hz", f"must be > fmin_hz ({body.fmin_hz})")
    if not (body.fmax_hz < fs / 2):
        raise unprocessable("fmax_hz", f"must be below the Nyquist frequency {fs / 2:g} Hz")
    if body.n_zeros > body.n_poles:
        raise unprocessable("n_zeros", f"must be ≤ n_poles ({body.n_poles})")
    n_total = int(round(body.duration_s * fs))
    try:
        if body.method == "multisine":
            n_periods = 4
            period = n_total // n_periods
            exc_ = multisine(
                fs,
                period,
                body.fmin_hz,
                body.fmax_hz,
                n_periods=n_periods,
                amplitude=body.amplitude_v,
                n_lines=300,
                rng=body.seed,
            )
        else:
            exc_ = swept_sine(
                fs,
                body.duration_s,
                body.fmin_hz,
                body.fmax_hz,
                amplitude=body.amplitude_v,
                rng=body.seed,
            )
    except ValueError as exc:
        field, _, msg = str(exc).partition(": ")
        field = {"period_samples": "duration_s", "f1_hz": "fmax_hz", "f0_hz": "fmin_hz"}.get(
            field, field
        )
        raise unprocessable(field, msg or str(exc)) from None
    y = scanner.measure(exc_.u, fs, seed=body.seed)
    try:
        if body.method == "multisine":
            frf = frf_at_lines(
                exc_.u, y, fs, exc_.freq_hz, period_samples=exc_.period_samples, skip_periods=1
            )
        else:  # Welch's default segments (record/8), but no finer than needed for fmin
            n = exc_.u.size
            cap = 2 ** int(np.ceil(np.log2(4 * fs / body.fmin_hz)))
            nperseg = int(min(n, max(256, n // 8), cap))
            frf = estimate_frf_h1(exc_.u, y, fs, nperseg=nperseg)
            frf = frf.band(body.fmin_hz, body.fmax_hz)
    except ValueError as exc:  # e.g. a response drowned in noise or non-finite
        raise unprocessable([], f"identification failed: {exc}") from None
    result = _fit(frf, body.n_poles, body.n_zeros, None, None)  # frf spans the excited band
    out, profile = _fit_payload(frf, result, live.profile, f"identified:{body.method}")
    return _activate(live, out, profile, "identify", body.activate)
