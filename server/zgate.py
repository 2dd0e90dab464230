"""The safety gate of the z loop (issue 21): may this z design reach the scanner?

In imaging "constant_force" (where the z loop runs; as the x loop's rules apply in the
feedback modes only), a controller whose ``z`` section (:class:`server.schemas.zaxis.ZIn`)
is refused, with the x gate's error shape (:func:`server.safety.evaluate` appends these
reasons), when

* ``z_unstable`` — the z loop L = C_z·D·P_z (:func:`afmcore.zaxis.loop.analyze_z_loop`,
  the x axis's pole-verified analysis on the active z model: the twin's nominal z plant,
  or the identified one made active, :func:`plant_of`, :mod:`server.zmodel`) has
  closed-loop poles in the right half-plane;
* ``z_gain_margin`` / ``z_phase_margin`` — it is stable but a margin is below the gate's
  policy (``AFM_MIN_GAIN_MARGIN_DB`` / ``AFM_MIN_PHASE_MARGIN_DEG``, the x gate's numbers;
  the x piezo's large-signal allowance does not apply to z);
* ``z_setpoint`` — the set point's force k·δ_set reaches the scanner's force limit (where
  the scanner has one: the twin's guard), so the guard would stop the first line.

Each reason names the z field to change: for a margin, the gain whose term dominates the
controller at the crossover that sets it (the phase crossover for the gain margin, the gain
crossover for the phase margin), and its hint the factor on every z gain that meets the
policy (the margin of K_C·L is the margin of L minus 20·log10 K_C).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from afmcore.units import db
from server.schemas.zaxis import ZIn

__all__ = [
    "z_params",
    "z_analysis",
    "z_reasons",
    "z_analysis_body",
    "z_limits",
    "plant_of",
    "BODE_POINTS",
]

#: points of the Bode arrays of GET /analysis/z (1 Hz … the loop's Nyquist frequency)
BODE_POINTS = 400


@lru_cache(maxsize=1)
def z_params():
    """The nominal z twin the gate analyses (:class:`afmcore.zaxis.physics.ZTwinParams`)."""
    from afmcore.zaxis.physics import ZTwinParams

    return ZTwinParams()


def plant_of(limits=None):
    """The z plant the gate analyses under ``limits``: its ``z_plant`` (the identified z
    model made active, :mod:`server.zmodel`) or the nominal twin (:func:`z_params`)."""
    p = getattr(limits, "z_plant", None)
    return p if p is not None else z_params()


#: the fields of a z design (what its analysis depends on)
DESIGN_FIELDS = {
    "kp",
    "ki",
    "kd",
    "notch_enabled",
    "notch_hz",
    "notch_damping_ratio",
    "notch_pole_ratio",
}


@lru_cache(maxsize=256)
def _analysis_of(key: str, params):
    from afmcore.zaxis.loop import analyze_z_loop
    from server.safety import Unanalysable

    z = ZIn.model_validate_json(key)
    try:
        with np.errstate(all="ignore"):
            return analyze_z_loop(params, z.design())
    except (ValueError, ArithmeticError) as exc:
        raise Unanalysable(f"the z loop analysis failed for this z design: {exc}") from exc


def z_analysis(z: ZIn, params=None):
    """The :class:`afmcore.loop_analysis.LoopAnalysis` of ``z`` on ``params`` (default the
    nominal twin), cached per design and plant."""
    return _analysis_of(z.model_dump_json(include=DESIGN_FIELDS), params or z_params())


def z_limits(backend, store=None) -> dict:
    """``SafetyLimits`` fields of the scanner's z axis: its guard's force limit where it
    has one (the in-process twin), and the active identified z plant stored in ``store``
    (:func:`server.zmodel.restore_plant`; none: the nominal twin), whose identified x→z
    coupling the z axis's feedforward is told (:func:`server.zmodel.push_coupling`)."""
    from server.capabilities import z_axis_device
    from server.zmodel import KEY, push_coupling, restore_plant

    device = z_axis_device(backend)
    limit = device.z_force_limit_nn if device is not None else None
    out = {} if limit is None else {"z_force_limit_nn": float(limit)}
    plant = restore_plant(store)
    if plant is not None:
        out["z_plant"] = plant
        # the restored model's identified coupling is the one the z feedforward uses
        push_coupling(backend, store.get_kv(KEY))
    return out


def _dominant_gain(z: ZIn, freq_hz: float | None) -> str:
    """The z gain whose term |K_P|, |K_I/jω|, |K_D·jω| is the largest at ``freq_hz``."""
    if freq_hz is None or not (freq_hz > 0):
        return "z.ki" if z.ki > 0 else ("z.kp" if z.kp > 0 else "z.kd")
    w = 2 * math.pi * freq_hz
    terms = {"z.kp": z.kp, "z.ki": z.ki / w, "z.kd": z.kd * w}
    return max(terms, key=terms.get)


def _scaled_gains(z: ZIn, factor: float) -> str:
    parts = [f"z.{k} = {getattr(z, k) * factor:.4g}" for k in ("kp", "ki", "kd") if getattr(z, k)]
    return ", ".join(parts)


def _scale_hint(z: ZIn, factor: float, why: str) -> str:
    f = math.floor(factor * 1000) / 1000  # rounded down: the hint never overshoots
    return f"scale the z gains by ×{f:.3g} or less ({why}): e.g. {_scaled_gains(z, f)}"


def z_reasons(z: ZIn, limits) -> list[dict]:
    """The gate's reasons to refuse ``z`` under ``limits``
    (:class:`server.safety.SafetyLimits`); empty when it may run."""
    a = z_analysis(z, plant_of(limits))
    out: list[dict] = []
    hi = a.kc_range[1] if a.kc_range else None
    if not a.stable:
        field = _dominant_gain(z, a.gain_margin_freq_hz)
        hint = (
            _scale_hint(z, 0.9 * hi, "0.9 × the largest stable factor")
            if hi is not None and math.isfinite(hi) and hi > 0
            else "lower z.ki, or enable the notch on the z resonance (z.notch_enabled)"
        )
        out.append(
            {
                "code": "z_unstable",
                "field": field,
                "message": f"the z loop is unstable ({field} = {getattr(z, field[2:]):.4g})",
                "hint": hint,
            }
        )
    else:
        gm, pm = a.gain_margin_db, a.phase_margin_deg
        need_gm, need_pm = limits.min_gain_margin_db, limits.min_phase_margin_deg
        if need_gm > 0 and not (gm >= need_gm):
            field = _dominant_gain(z, a.gain_margin_freq_hz)
            factor = 10.0 ** ((gm - need_gm) / 20.0)
            out.append(
                {
                    "code": "z_gain_margin",
                    "field": field,
                    "message": f"z loop: gain margin {gm:.3g} dB is below the required "
                    f"{need_gm:g} dB ({field} = {getattr(z, field[2:]):.4g})",
                    "hint": _scale_hint(z, factor, f"gain margin ≥ {need_gm:g} dB"),
                }
            )
        if need_pm > 0 and not (abs(pm) >= need_pm):
            field = _dominant_gain(z, a.phase_margin_freq_hz)
            out.append(
                {
                    "code": "z_phase_margin",
                    "field": field,
                    "message": f"z loop: phase margin {pm:.3g}° is below the required "
                    f"{need_pm:g}° ({field} = {getattr(z, field[2:]):.4g})",
                    "hint": "lower z.ki (the crossover moves down, where the z piezo and "
                    "the delay lag less) or add z.kp (phase lead)",
                }
            )
    limit_nn = getattr(limits, "z_force_limit_nn", None)
    if limit_nn is not None:
        k = plant_of(limits).cantilever.spring_constant_n_per_m
        force = k * z.setpoint_nm
        if not (force < limit_nn):
            sp_max = limit_nn / k
            out.append(
                {
                    "code": "z_setpoint",
                    "field": "z.setpoint_nm",
                    "message": f"the set point's force {force:.3g} nN (z.setpoint_nm = "
                    f"{z.setpoint_nm:g} nm × {k:g} N/m) reaches the force limit "
                    f"{limit_nn:g} nN: the guard would stop the first line",
                    "hint": f"lower z.setpoint_nm below {sp_max:.4g} nm",
                }
            )
    return out


def _bode(z: ZIn, n_points: int, p) -> dict:
    from afmcore.zaxis.loop import z_loop_transfer

    f = np.geomspace(1.0, p.sample_rate_hz / 2, n_points)
    with np.errstate(all="ignore"):
        lf = z_loop_transfer(p, z.design()).freqresp(f)
    return {
        "freq_hz": f.tolist(),
        "mag_db": db(lf).tolist(),
        "phase_deg": np.degrees(np.unwrap(np.angle(lf))).tolist(),
    }


def _finite(v):
    return float(v) if v is not None and math.isfinite(v) else None


def z_analysis_body(
    z: ZIn,
    limits,
    bode: bool = True,
    version: int | None = None,
    n_points: int = BODE_POINTS,
    imaging: str = "constant_height",
) -> dict:
    """The body of GET/POST /analysis/z (:class:`server.schemas.zaxis.ZAnalysisOut`):
    ``verdict`` is the gate's on ``z`` for constant-force imaging; ``applies`` whether
    the active scan's ``imaging`` runs the z loop (else the gate does not check it)."""
    p = plant_of(limits)
    a = z_analysis(z, p)
    reasons = z_reasons(z, limits)
    hi = a.kc_range[1] if a.kc_range else None
    return {
        "gain_margin_db": _finite(a.gain_margin_db),
        "phase_margin_deg": _finite(a.phase_margin_deg),
        "gain_margin_freq_hz": _finite(a.gain_margin_freq_hz),
        "phase_margin_freq_hz": _finite(a.phase_margin_freq_hz),
        "bandwidth_hz": _finite(a.bandwidth_hz),
        "stable": bool(a.stable),
        "kc_stable_max": _finite(hi),
        "policy": {
            "gain_margin_db": float(limits.min_gain_margin_db),
            "phase_margin_deg": float(limits.min_phase_margin_deg),
        },
        "verdict": "refused" if reasons else "ok",
        "applies": imaging == "constant_force",
        "reasons": reasons,
        "bode": _bode(z, n_points, p) if bode else None,
        "plant": {
            "resonance_hz": p.piezo.resonance_hz,
            "damping_ratio": p.piezo.damping_ratio,
            "dc_gain_v_per_v": p.piezo.sensitivity_nm_per_v * p.cantilever.deflection_v_per_nm,
            "source": "identified" if getattr(limits, "z_plant", None) is not None else "nominal",
        },
        "z": z.model_dump(),
        "state_version": version,
    }
