"""What the Z axis section shows of the z plant's identification and the z auto-tune
(issue 21, items 3–4): pure functions from the API's answers to HTML (no GUI, no server).

* :func:`identification_html` — ``POST /zaxis/identify``'s answer: the identified
  resonance, damping and static gain beside the z model's nominal ones, the fit's errors,
  the active z loop's margins on the identified plant, and whether it is the z model now;
* :func:`certificate_html` — ``POST /zaxis/tune``'s answer: the certificate as a table
  (margins, z bandwidth, force-error bound, minimum set point, contact margin, highest
  certified line rate, margins on the twin's true plant) and the tuned gains; its ``state``
  says whether it is a proposal, applied or refused.

Each carries its figures as ``data-`` attributes (``afm-z-ident``, ``afm-z-cert``) so a
browser test reads the numbers the dashboard shows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from frontend import fmt

__all__ = [
    "identification_html",
    "certificate_html",
    "tuned_change",
    "RATE_SEARCH_CAP_HZ",
    "CERT_STATES",
]

#: the contact-rate search's upper end (afmcore.zaxis.tune): a limit there means "at least"
RATE_SEARCH_CAP_HZ = 1e4
#: the certificate box's states
CERT_STATES = ("none", "proposal", "sent", "applied", "refused")
_STATE_TEXT = {
    "proposal": "PROPOSAL — nothing applied until Apply",
    "sent": "sent to the gate…",
    "applied": "APPLIED — the scanner runs this z loop",
    "refused": "REFUSED by the gate — nothing changed",
}
_STATE_COLOUR = {"applied": "#1b5e20", "refused": "#b00020"}


def _n(v, spec: str = ".4g") -> str:
    return fmt.num(v, spec)


def _attr(v) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, int | float) and math.isfinite(v):
        return repr(float(v))
    return ""


def identification_html(ident: Mapping | None, note: str | None = None) -> str:
    """The identification box (``note``: an error to show instead)."""
    if not isinstance(ident, Mapping):
        text = (
            fmt.esc(note)
            if note
            else "Not identified yet (the nominal z model and x→z coupling are used)."
        )
        return (
            f"<div id='afm-z-ident' data-have='0' data-coupling-source='nominal' "
            f"style='font-size:0.8em'>{text}</div>"
        )
    model = ident.get("model") or {}
    nominal = model.get("nominal") or {}
    errs = ident.get("fit_errors") or {}
    a = ident.get("analysis") or {}
    rows = [
        ("Resonance", f"{_n(ident.get('resonance_hz'), '.5g')} Hz",
         f"{_n(nominal.get('resonance_hz'), '.5g')} Hz"),
        ("Damping ratio", _n(ident.get("damping_ratio"), ".3g"),
         _n(nominal.get("damping_ratio"), ".3g")),
        ("Static gain", f"{_n(ident.get('dc_gain_v_per_v'), '.4g')} V/V",
         f"{_n(nominal.get('dc_gain_v_per_v'), '.4g')} V/V"),
    ]  # fmt: skip
    coupling = ident.get("coupling") or {}
    if coupling:
        rows.append(("x→z coupling", f"{_n(_pct(coupling.get('ratio')), '.5g')} %",
                     f"{_n(_pct(nominal.get('coupling_ratio')), '.4g')} %"))  # fmt: skip
    table = fmt.html_table(("", "identified", "nominal"), rows)
    active = model.get("source") == "identified" and bool(ident.get("activated"))
    source = "identified" if model.get("coupling_source") == "identified" else "nominal"
    status = (
        "<b style='color:#1b5e20'>the z model now</b> (the gate and the z tuner use it)"
        if active
        else "<b>not the z model</b> — “Use identified z model” makes it so"
    )
    return (
        f"<div id='afm-z-ident' data-have='1' data-active='{int(active)}' "
        f"data-resonance-hz='{_attr(ident.get('resonance_hz'))}' "
        f"data-damping-ratio='{_attr(ident.get('damping_ratio'))}' "
        f"data-dc-gain='{_attr(ident.get('dc_gain_v_per_v'))}' "
        f"data-coupling-source='{source}' style='font-size:0.8em'>"
        f"{table}<div>Fit error |ΔG|/|G|: median {_n(errs.get('e_mag_median'), '.2g')}, "
        f"90 % {_n(errs.get('e_mag_p90'), '.2g')}, max {_n(errs.get('e_mag_max'), '.2g')}; "
        f"contact lost: {fmt.esc(ident.get('contact_lost_samples'))} samples.</div>"
        f"<div>Active z loop on it: gain margin {fmt.db(a.get('gain_margin_db'))}, phase "
        f"margin {_n(a.get('phase_margin_deg'), '.3g')}°, verdict "
        f"{fmt.esc(a.get('verdict', '—'))}.</div><div>{status}</div>"
        f"<div id='afm-z-coupling-source'>{coupling_label(model, coupling)}</div></div>"
    )


def _pct(ratio):
    return ratio * 100.0 if isinstance(ratio, int | float) else None


def coupling_label(model: Mapping, coupling: Mapping | None = None) -> str:
    """Which x→z coupling the "coupling"/"both" z feedforward uses (``GET /zaxis/model``'s
    ``coupling_source``), with the x resonance as the identification saw it in z."""
    ratio = _n(_pct(model.get("coupling_ratio")), ".5g")
    if model.get("coupling_source") == "identified":
        seen = ""
        if coupling and coupling.get("resonance_hz") is not None:
            seen = f"; the x resonance shows in z at {_n(coupling['resonance_hz'], '.4g')} Hz"
        return f"Coupling feedforward uses: <b>identified</b> coupling ({ratio} %{seen})."
    return f"Coupling feedforward uses: <b>nominal</b> coupling ({ratio} %, the twin's stated)."


def _rate_text(v) -> str:
    if isinstance(v, int | float) and v >= RATE_SEARCH_CAP_HZ:
        return f"≥ {RATE_SEARCH_CAP_HZ:g} Hz (the search cap)"
    return f"{_n(v, '.4g')} Hz"


def certificate_html(out: Mapping | None, state: str = "proposal", note: str | None = None) -> str:
    """The certificate box for ``POST /zaxis/tune``'s answer ``out`` in ``state``
    (:data:`CERT_STATES`); ``note`` a message beside it (an error, the gate's refusal)."""
    if not isinstance(out, Mapping) or not isinstance(out.get("certificate"), Mapping):
        text = fmt.esc(note) if note else "Not tuned yet."
        return f"<div id='afm-z-cert' data-state='none' style='font-size:0.8em'>{text}</div>"
    c = out["certificate"]
    z = out.get("z") or {}
    req = c.get("required") or {}
    true = c.get("true_plant") or {}
    spec = out.get("spectrum") or {}
    if spec.get("source") == "frame":
        sample = (
            f"run #{spec.get('run_id')} frame {spec.get('frame_id')} (topography + error, "
            f"{_n(spec.get('pixel_nm'), '.3g')} nm pixels)"
        )
    else:
        sample = f"stated roughness {_n(spec.get('roughness_nm'), '.3g')} nm rms"
    bw, fz = c.get("z_bandwidth_hz"), c.get("z_resonance_hz")
    failures = [str(f) for f in (c.get("failures") or [])]
    verdict = "yes" if c.get("certified") else "NO — " + "; ".join(failures) if failures else "—"
    rows = [
        ("Certified", verdict),
        ("Line rate", f"{_n(c.get('line_rate_hz'), '.4g')} Hz"),
        ("Sample", sample),
        ("z model", f"{c.get('plant', '—')} ({_n(fz, '.5g')} Hz)"),
        ("Gain margin", f"{fmt.db(c.get('gain_margin_db'))} (≥ {_n(req.get('gain_margin_db'))} dB)"),
        ("Phase margin", f"{_n(c.get('phase_margin_deg'), '.3g')}° (≥ "
         f"{_n(req.get('phase_margin_deg'))}°)"),
        ("z bandwidth", f"{_n(bw, '.4g')} Hz = {_n(c.get('bandwidth_over_resonance'), '.2f')} f_z"),
        ("Force-error bound", f"{_n(c.get('force_error_bound_nN'), '.3g')} nN"),
        ("Min set point", f"{_n(c.get('min_setpoint_nm'), '.3g')} nm"),
        ("Set point", f"{_n(c.get('setpoint_nm'), '.4g')} nm ({c.get('setpoint_source', '')})"),
        ("Contact margin", f"{_n(c.get('contact_margin_nm'), '.3g')} nm = "
         f"{_n(c.get('contact_margin_nN'), '.3g')} nN"),
        ("Peak force bound", f"{_n(c.get('peak_force_bound_nN'), '.3g')} nN (limit "
         f"{_n(c.get('force_limit_nN'), '.3g')} nN)"),
        ("Highest certified rate", _rate_text(c.get("contact_rate_limit_hz"))),
        ("On the true plant", f"{'stable' if true.get('stable') else 'UNSTABLE'}, "
         f"{fmt.db(true.get('gain_margin_db'))}, {_n(true.get('phase_margin_deg'), '.3g')}°"
         if true else "—"),
        ("Tuned z loop", f"K_I {_n(z.get('ki'))}, K_P {_n(z.get('kp'))}, notch "
         f"{_n(z.get('notch_hz'), '.5g') + ' Hz' if z.get('notch_enabled') else 'off'}"),
    ]  # fmt: skip
    table = fmt.html_table(("Certificate", ""), rows)
    state = state if state in CERT_STATES else "proposal"
    colour = _STATE_COLOUR.get(state, "#333")
    notes = [n for n in (c.get("warning"), note) if n]
    extra = "".join(f"<div style='color:#b00020'>⚠ {fmt.esc(n)}</div>" for n in notes)
    return (
        f"<div id='afm-z-cert' data-state='{state}' "
        f"data-bound-nn='{_attr(c.get('force_error_bound_nN'))}' "
        f"data-setpoint-nm='{_attr(c.get('setpoint_nm'))}' data-ki='{_attr(z.get('ki'))}' "
        f"data-rate-limit-hz='{_attr(c.get('contact_rate_limit_hz'))}' "
        f"data-gm='{_attr(c.get('gain_margin_db'))}' "
        f"data-resolved='{int(c.get('sample_resolved', True) is not False)}' "
        f"data-certified='{int(bool(c.get('certified')))}' "
        "style='font-size:0.8em'>"
        f"<div style='font-weight:700;color:{colour}'>{_STATE_TEXT.get(state, '')}</div>"
        f"{table}{extra}</div>"
    )


def tuned_change(out: Mapping | None) -> dict | None:
    """The z change that applies the tuned loop (every field of ``out["z"]``), or None."""
    z = (out or {}).get("z") if isinstance(out, Mapping) else None
    return dict(z) if isinstance(z, Mapping) and z else None
