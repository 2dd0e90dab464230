"""The safety boundary: may this controller, with these scan settings, reach the scanner?

A configuration is refused when

* ``unstable`` — in mode "fb" or "inv" the closed loop K_C·C₀·D·G_x̂ has poles in the
  right half-plane (afmcore's pole-verified analysis), or its gain/phase margin is below the
  configured minimum;
* ``feedforward_range`` — the feedforward u_ff (u_opt of Eq. 9 in "inv", u_DC of Eq. 11 in
  "dc") would exceed the amplifier range ±``amp_limit_v``;
* ``drive_range`` — the total steady-state drive u = u_ff + u_fb would exceed that range;
* ``reference_zero`` — the reference x_opt (Eq. 10) vanishes, e.g. the inversion cutoff is
  below the scan rate, so there is nothing to track.

Drives are predicted with the linear model over one scan period
(:func:`afmcore.tracking.predict_tracking`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from afmcore.errors import ParameterError
from afmcore.jsonout import jsonable
from afmcore.loop_analysis import LoopAnalysis, analyze_loop
from afmcore.models import ScannerProfile
from afmcore.tracking import predict_tracking
from server.schemas.controller import ControllerConfig
from server.schemas.scan import ScanSettings

__all__ = ["SafetyLimits", "Verdict", "evaluate", "clean_json", "Unanalysable"]


class Unanalysable(ValueError):
    """The loop analysis or the drive prediction failed numerically for this input
    (e.g. gains so small that the polynomials underflow): reported as 422."""


SAMPLES_PER_PERIOD = 4096


@dataclass(frozen=True)
class SafetyLimits:
    amp_limit_v: float = 10.0
    min_gain_margin_db: float = 0.0
    min_phase_margin_deg: float = 0.0


@dataclass
class Verdict:
    """The outcome of a safety evaluation; ``reasons`` is empty when it is safe."""

    analysis: LoopAnalysis
    drive: dict
    reasons: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.reasons

    def message(self) -> str:
        return "; ".join(r["message"] for r in self.reasons) or "ok"

    def to_dict(self, bode: bool = True) -> dict:
        return {
            "safe": self.ok,
            "reasons": self.reasons,
            "message": self.message(),
            "drive": self.drive,
            "analysis": self.analysis.to_dict(include_arrays=bode),
        }


#: the one encoder's plain-JSON form (kept for callers that still convert before publishing;
#: responses and stream messages are encoded by afmcore.jsonout and need no cleaning)
clean_json = jsonable


def analyze(profile: ScannerProfile, controller: ControllerConfig, n_points: int = 400):
    try:
        with np.errstate(all="ignore"):
            return analyze_loop(profile.g_sensor, controller.design(), n_points=n_points)
    except (ValueError, ArithmeticError) as exc:
        raise Unanalysable(
            f"the loop analysis failed for this controller and model: {exc}"
        ) from exc


def evaluate(
    profile: ScannerProfile,
    controller: ControllerConfig,
    scan: ScanSettings,
    limits: SafetyLimits,
    analysis: LoopAnalysis | None = None,
    n_points: int = 400,
) -> Verdict:
    """Check ``controller`` with ``scan`` on ``profile`` against ``limits``."""
    if analysis is None:
        analysis = analyze(profile, controller, n_points)
    reasons: list[dict] = []
    feedback = controller.mode in ("fb", "inv")
    if feedback and not analysis.stable:
        lo_hi = analysis.kc_range
        rng = f" (stable K_C range {lo_hi[0]:.4g}…{lo_hi[1]:.4g})" if lo_hi else ""
        reasons.append(
            {
                "code": "unstable",
                "field": "kc",
                "message": f"closed loop is unstable at K_C = {controller.kc:.4g}{rng}",
            }
        )
    elif feedback:
        gm, pm = analysis.gain_margin_db, analysis.phase_margin_deg
        if limits.min_gain_margin_db > 0 and not (gm >= limits.min_gain_margin_db):
            reasons.append(
                {
                    "code": "unstable",
                    "field": "kc",
                    "message": f"gain margin {gm:.3g} dB is below the required "
                    f"{limits.min_gain_margin_db:g} dB",
                }
            )
        if limits.min_phase_margin_deg > 0 and not (abs(pm) >= limits.min_phase_margin_deg):
            reasons.append(
                {
                    "code": "unstable",
                    "field": "kc",
                    "message": f"phase margin {pm:.3g}° is below the required "
                    f"{limits.min_phase_margin_deg:g}°",
                }
            )
    drive = {
        "limit_v": limits.amp_limit_v,
        "mode": controller.mode,
        "scan_rate_hz": scan.scan_rate_hz,
        "scan_size_um": scan.scan_size_um,
        "peak_u_ff_v": None,
        "peak_u_v": None,
        "predicted_metrics": None,
    }
    if not reasons:  # a steady state exists only for a stable loop (or open loop)
        try:
            with np.errstate(all="ignore"):
                pt = predict_tracking(
                    profile,
                    controller.design(),
                    controller.mode,
                    scan.scan_size_um,
                    scan.scan_rate_hz,
                    controller.weights(),
                    samples_per_period=SAMPLES_PER_PERIOD,
                )
            if not (np.all(np.isfinite(pt.u_v)) and np.all(np.isfinite(pt.error_um))):
                raise ValueError("predicted drive is not finite")
        except (ValueError, ArithmeticError) as exc:
            msg = str(exc)
            if isinstance(exc, ParameterError) and exc.field == "x_opt_um":  # A_x,opt = 0
                reasons.append(
                    {
                        "code": "reference_zero",
                        "field": "inversion.cutoff_hz",
                        "message": "the reference x_opt is zero: the inversion cutoff "
                        f"({controller.inversion.cutoff_hz:g} Hz) is below the scan rate "
                        f"({scan.scan_rate_hz:g} Hz)",
                    }
                )
            else:
                reasons.append({"code": "prediction_failed", "field": None, "message": msg})
        else:
            peak_ff = float(np.max(np.abs(pt.u_ff_v)))
            peak_u = float(np.max(np.abs(pt.u_v)))
            drive.update(
                peak_u_ff_v=peak_ff,
                peak_u_v=peak_u,
                predicted_metrics=pt.metrics.to_dict(),
            )
            lim = limits.amp_limit_v
            if not (peak_ff <= lim):
                reasons.append(
                    {
                        "code": "feedforward_range",
                        "field": "inversion" if controller.mode == "inv" else "mode",
                        "message": f"feedforward peak {peak_ff:.3g} V exceeds the amplifier "
                        f"range ±{lim:g} V",
                    }
                )
            elif not (peak_u <= lim):
                reasons.append(
                    {
                        "code": "drive_range",
                        "field": "kc",
                        "message": f"drive peak {peak_u:.3g} V exceeds the amplifier range "
                        f"±{lim:g} V",
                    }
                )
    return Verdict(analysis=analysis, drive=drive, reasons=reasons)
