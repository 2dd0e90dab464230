"""The active z model (issue 21, item 3): the z plant the z gate, GET /analysis/z and the z
tuner analyse — the twin's stated (nominal) z piezo, or an identified one.

An identification (:func:`afmcore.zaxis.identify.identify_z_plant`, ``POST
/zaxis/identify``) gives the in-contact plant's resonance, damping ratio and static gain
(drive V → deflection V). Made active, it replaces the nominal z piezo's resonance and
damping, and its static gain sets the piezo's nm/V (gain / the deflection sensor's V/nm);
everything the identification does not measure (the sensor, the cantilever, the rails, the
loop delay) stays the nominal twin's. The model is the identification, so its
``true_resonance_shift_frac`` is 0 (no stated mismatch on top of a measurement).

The x→z coupling (:func:`afmcore.zaxis.coupling_id.identify_coupling`, identified by the
same request unless ``coupling`` is false) is kept in the record (``"coupling"``); made
active with the plant, its ratio is the model's coupling and the one the z axis's
"coupling"/"both" feedforward predicts with (:func:`push_coupling`:
:meth:`afmcore.zaxis.device.TwinZAxis.set_feedforward_coupling`), at start-up too. A record
without one (identified before the coupling was, or with ``coupling: false``) keeps the
nominal coupling: ``coupling_source`` says which is in use (:func:`plant_body`).

The record is persisted in the store's key-value table under :data:`KEY` (written before
the gate's limits change, like the live settings, so a restart keeps it:
:func:`restore_plant`, read by :func:`server.zgate.z_limits` at start-up). The active plant
lives in :attr:`server.safety.SafetyLimits.z_plant`; changing it drops the cached verdicts
(:meth:`server.live.Live.set_limits`).
"""

from __future__ import annotations

import math
from dataclasses import replace

from afmcore.errors import ParameterError

__all__ = [
    "KEY",
    "identified_params",
    "plant_record",
    "restore_plant",
    "save_record",
    "plant_body",
    "coupling_ratio_of",
    "push_coupling",
]

#: the store key of the active z model's record (absent or null: the nominal twin)
KEY = "z_model"


def identified_params(
    base,
    resonance_hz: float,
    damping_ratio: float,
    dc_gain_v_per_v: float,
    coupling_ratio: float | None = None,
):
    """``base`` (:class:`afmcore.zaxis.physics.ZTwinParams`) with the identified z plant
    (module docstring) and, when given, the identified ``coupling_ratio`` (nm/nm). Raises
    :class:`ParameterError` naming the field for a value the z piezo or the coupling cannot
    have (NaN/inf, ≤ 0, out of its bounds)."""
    for name, v in (
        ("resonance_hz", resonance_hz),
        ("damping_ratio", damping_ratio),
        ("dc_gain_v_per_v", dc_gain_v_per_v),
    ):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ParameterError(name, f"must be a finite number > 0, got {v!r}")
    sens = float(dc_gain_v_per_v) / base.cantilever.deflection_v_per_nm
    piezo = replace(
        base.piezo,
        resonance_hz=float(resonance_hz),
        damping_ratio=float(damping_ratio),
        sensitivity_nm_per_v=sens,
        true_resonance_shift_frac=0.0,
    )
    out = replace(base, piezo=piezo)
    if coupling_ratio is not None:
        r = coupling_ratio
        if isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r):
            raise ParameterError("coupling.ratio", f"must be a finite number, got {r!r}")
        out = replace(out, coupling=replace(base.coupling, enabled=True, ratio=float(r)))
    return out


def plant_record(ident, seed: int, band_hz: tuple[float, float], coupling=None) -> dict:
    """The JSON record of an identification (:class:`afmcore.zaxis.identify.ZIdentification`)
    and of the coupling's (:class:`afmcore.zaxis.coupling_id.CouplingIdentification`, or
    None: none identified)."""
    fit = ident.fit.to_dict()
    return {
        "coupling": None if coupling is None else coupling.to_dict(),
        "resonance_hz": float(ident.resonance_hz),
        "damping_ratio": float(ident.damping_ratio),
        "dc_gain_v_per_v": float(ident.dc_gain_v_per_v),
        "band_hz": [float(band_hz[0]), float(band_hz[1])],
        "seed": int(seed),
        "fit_errors": {k: fit.get(k) for k in ("e_mag_median", "e_mag_p90", "e_mag_max")},
    }


def _base():
    from server.zgate import z_params

    return z_params()


def restore_plant(store):
    """The stored active z plant (a ``ZTwinParams``), or None (none stored, or a record
    that does not parse: the nominal twin, a broken record must not stop the server)."""
    if store is None:
        return None
    try:
        rec = store.get_kv(KEY)
        if not rec:
            return None
        return identified_params(
            _base(),
            rec["resonance_hz"],
            rec["damping_ratio"],
            rec["dc_gain_v_per_v"],
            coupling_ratio_of(rec),
        )
    except Exception:  # noqa: BLE001 - anything invalid falls back to the nominal plant
        return None


def coupling_ratio_of(record: dict | None) -> float | None:
    """The identified coupling ratio of a stored record (None: none identified)."""
    c = (record or {}).get("coupling")
    return float(c["ratio"]) if isinstance(c, dict) and c.get("ratio") is not None else None


def push_coupling(backend, record: dict | None) -> None:
    """Tell the scanner's z axis the coupling its feedforward predicts with: the record's
    identified ratio, or (None, a record without one) its stated coupling. A backend
    without a z axis (a bridge) has nothing to tell."""
    from server.capabilities import z_axis_device

    z_axis = getattr(z_axis_device(backend), "z_axis", None)
    setter = getattr(z_axis, "set_feedforward_coupling", None)
    if setter is not None:
        setter(coupling_ratio_of(record))


def save_record(store, record: dict | None) -> None:
    """Persist ``record`` as the active z model (None: back to the nominal twin)."""
    if store is not None:
        store.put_kv(KEY, record)


def plant_body(limits, store=None) -> dict:
    """GET /zaxis/model: the active z plant (``source`` "identified" or "nominal"), its
    numbers, the coupling the z feedforward uses (``coupling_source``, ``coupling_ratio``),
    the nominal twin's for comparison, and the stored identification record."""
    from server.zgate import plant_of, z_params

    p, nominal = plant_of(limits), z_params()
    identified = getattr(limits, "z_plant", None) is not None

    def numbers(q) -> dict:
        return {
            "resonance_hz": q.piezo.resonance_hz,
            "damping_ratio": q.piezo.damping_ratio,
            "dc_gain_v_per_v": q.piezo.sensitivity_nm_per_v * q.cantilever.deflection_v_per_nm,
        }

    rec = None
    if identified and store is not None:
        try:
            rec = store.get_kv(KEY)
        except Exception:  # noqa: BLE001 - the numbers above are the active ones
            rec = None
    coupled = identified and coupling_ratio_of(rec) is not None
    return {
        "source": "identified" if identified else "nominal",
        **numbers(p),
        "coupling_source": "identified" if coupled else "nominal",
        "coupling_ratio": float(p.coupling.ratio if coupled else nominal.coupling.ratio),
        "nominal": {**numbers(nominal), "coupling_ratio": float(nominal.coupling.ratio)},
        "identification": rec or None,
    }
