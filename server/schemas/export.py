"""``GET /api/v1/controller/export/sos``: the active K_C·C₀·D (Eqs. 5–6) as discrete
second-order sections (Tustin), for a digital controller."""

from __future__ import annotations

from pydantic import Field

from server.schemas.common import ResponseModel

__all__ = ["SAMPLE_RATE_BOUNDS_HZ", "PREWARP_BOUNDS_HZ", "DEFAULT_SAMPLE_RATE_HZ", "SosOut"]

#: (min, max) of ``sample_rate_hz`` (Hz)
SAMPLE_RATE_BOUNDS_HZ = (1.0, 1e9)
#: (min, max) of ``prewarp_hz`` (Hz); it must also be below the Nyquist frequency
PREWARP_BOUNDS_HZ = (0.0, 1e8)
#: what a client offers first: a 100 kHz digital controller
DEFAULT_SAMPLE_RATE_HZ = 100_000.0


class SosCheck(ResponseModel):
    """|H| at one frequency; null where it is not finite (e.g. a zero at that frequency)."""

    freq_hz: float
    continuous_db: float | None = None
    discrete_db: float | None = None


class SosOut(ResponseModel):
    format: str = Field("afmtune-sos/1")
    description: str
    sample_rate_hz: float
    prewarp_hz: float | None = Field(None, description="where the Tustin map is exact (Hz)")
    sos: list[list[float]] = Field(..., description="rows [b0, b1, b2, a0, a1, a2], a0 = 1")
    sos_columns: list[str]
    continuous: dict = Field(..., description="gain, zeros_rad_s, poles_rad_s as [re, im]")
    check: list[SosCheck] = Field(..., description="|H| continuous vs discrete (dB)")
    warnings: list[str]
    controller: dict = Field(..., description="the controller that was discretized")
