"""GET /api/v1/controller/export/sos — the active controller as discrete second-order sections.

The math is :func:`afmcore.discretize.discretize_controller` (Tustin on K_C·C₀·D, Eqs. 5–6);
this router only reads the active controller and shapes the answer.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from afmcore.discretize import discretize_controller
from server.deps import LiveDep
from server.routers import protected_router
from server.schemas.export import PREWARP_BOUNDS_HZ, SAMPLE_RATE_BOUNDS_HZ, SosOut

router = protected_router("controller", "/controller/export")


def _pairs(roots) -> list[list[float]]:
    return [[float(r.real), float(r.imag)] for r in roots]


@router.get(
    "/sos",
    response_model=SosOut,
    summary="The active K_C·C₀·D (Eqs. 5–6) discretized by Tustin, as second-order sections",
)
def export_sos(
    live: LiveDep,
    sample_rate_hz: Annotated[
        float,
        Query(
            ge=SAMPLE_RATE_BOUNDS_HZ[0],
            le=SAMPLE_RATE_BOUNDS_HZ[1],
            allow_inf_nan=False,
            description="sample rate of the digital controller (Hz)",
        ),
    ],
    prewarp_hz: Annotated[
        float | None,
        Query(
            ge=PREWARP_BOUNDS_HZ[0],
            le=PREWARP_BOUNDS_HZ[1],
            allow_inf_nan=False,
            description="frequency (Hz) where the map is exact; default: the notch zero "
            "frequency when the notch is on (0 = plain bilinear)",
        ),
    ] = None,
) -> dict:
    ctrl = live.controller
    # e.g. a pre-warp at or above Nyquist: ParameterError("prewarp_hz") → 422 at the query
    d = discretize_controller(ctrl.design(), sample_rate_hz, prewarp_hz)
    return {
        "format": "afmtune-sos/1",
        "description": "K_C·C₀(s)·D(s) (Eqs. 5–6), bilinear (Tustin)"
        + (f" pre-warped at {d.prewarp_hz:g} Hz" if d.prewarp_hz else ""),
        "sample_rate_hz": d.sample_rate_hz,
        "prewarp_hz": d.prewarp_hz,
        "sos": d.sos.tolist(),
        "sos_columns": ["b0", "b1", "b2", "a0", "a1", "a2"],
        "continuous": {
            "gain": d.gain,
            "zeros_rad_s": _pairs(d.zeros_rad_s),
            "poles_rad_s": _pairs(d.poles_rad_s),
        },
        "check": d.check,
        "warnings": d.warnings,
        "controller": ctrl.model_dump(),
    }
