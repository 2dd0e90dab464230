"""Figure builders: uPlot specifications for the Bode plots, error plots and traces.

Each builder returns a :class:`UplotSpec` (data arrays + series/scale/axis options) that
``server.gui.add_uplot(**spec.kwargs())`` takes, and that :func:`apply_spec` pushes into an
existing handle. Pure numpy: they only reshape what the API returned, never compute a
response. uPlot (not Plotly) everywhere: it is fast enough to redraw on every slider move
and every scan line, and ships no extra JavaScript.
"""

from __future__ import annotations

import hashlib
import json
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "Curve",
    "UplotSpec",
    "apply_spec",
    "data_digest",
    "bode_spec",
    "fig2_specs",
    "fig2_from_fit",
    "fig2_from_model",
    "fig2_from_measured",
    "add_fit_band",
    "fig4_specs",
    "gain_margin_curve_spec",
    "feedforward_spec",
    "trace_specs",
    "ilc_spec",
    "position_half_range",
    "frf_errors",
    "on_grid",
    "finite",
]

#: width of the y axis (tick labels + axis label), px
Y_AXIS_PX = 64

# colours: solid = current design / measurement, dashed = comparison / model
BLUE = "#1f77b4"
ORANGE = "#ff7f0e"
GREEN = "#2ca02c"
RED = "#d62728"
PURPLE = "#9467bd"
GRAY = "#7f7f7f"


@dataclass
class Curve:
    label: str
    values: Any
    color: str = BLUE
    dash: tuple[float, ...] | None = None
    width: float = 1.5
    #: draw a dot at every sample (the measured points of Fig. 2)
    points: bool = False
    #: fill under the line (uPlot's ``fill``, down to the axis)
    fill: str | None = None


@dataclass
class UplotSpec:
    data: tuple[np.ndarray, ...]
    series: tuple[dict, ...]
    scales: dict
    axes: tuple[dict, ...]
    title: str | None = None
    extra: dict = field(default_factory=dict)

    def kwargs(self) -> dict:
        kw = {
            "data": self.data,
            "series": self.series,
            "scales": self.scales,
            "axes": self.axes,
            "title": self.title,
            "legend": {"show": True},
        }
        kw.update(self.extra)
        return kw


def finite(a, fill: float = 0.0) -> np.ndarray:
    """float64 array with NaN/±Inf replaced (uPlot's auto-range chokes on them)."""
    a = np.asarray(a if a is not None else [], dtype=np.float64).ravel()
    if a.size and not np.all(np.isfinite(a)):
        good = np.isfinite(a)
        if good.any():
            idx = np.arange(a.size)
            a = np.interp(idx, idx[good], a[good])
        else:
            a = np.full(a.shape, fill)
    return a


def on_grid(freq_hz, src_freq_hz, values) -> np.ndarray:
    """``values`` given on ``src_freq_hz`` interpolated (in log f) onto ``freq_hz``."""
    f = np.asarray(freq_hz, dtype=float)
    sf = np.asarray(src_freq_hz, dtype=float)
    v = finite(values)
    if sf.shape == f.shape and np.allclose(sf, f):
        return v
    if sf.size < 2:
        return np.full(f.shape, v[0] if v.size else 0.0)
    lf = np.log10(np.maximum(f, 1e-12))
    lsf = np.log10(np.maximum(sf, 1e-12))
    order = np.argsort(lsf)
    return np.interp(lf, lsf[order], v[order])


def _series(c: Curve) -> dict:
    s: dict[str, Any] = {"label": c.label, "stroke": c.color, "width": c.width}
    if c.dash:
        s["dash"] = list(c.dash)
    if c.points:
        s["points"] = {"show": True, "size": 5, "stroke": c.color, "fill": c.color}
    if c.fill:
        s["fill"] = c.fill
    return s


def xy_spec(
    x,
    curves: Sequence[Curve],
    *,
    title: str,
    x_label: str,
    y_label: str,
    log_x: bool = False,
    y_range: tuple[float | None, float | None] | None = None,
) -> UplotSpec:
    x = finite(x)
    if log_x:
        x = np.maximum(x, 1e-6)
    data = [x] + [finite(c.values) for c in curves]
    n = len(x)
    data = [d if len(d) == n else np.resize(d, n) for d in data]
    xs: dict[str, Any] = {"time": False}
    if log_x:
        xs.update({"distr": 3, "log": 10})
    scales: dict[str, Any] = {"x": xs}
    if y_range is not None:
        scales["y"] = {"auto": False, "range": list(y_range)}
    series = ({"label": x_label},) + tuple(_series(c) for c in curves)
    # a fixed, wide y axis: tick labels such as "−540" and the axis label fit (uPlot's
    # default 50 px clips them)
    axes = ({"label": x_label}, {"label": y_label, "size": Y_AXIS_PX, "labelSize": 18})
    return UplotSpec(tuple(data), series, scales, axes, title)


def bode_spec(freq_hz, curves: Sequence[Curve], *, title: str, phase: bool = False) -> UplotSpec:
    return xy_spec(
        freq_hz,
        curves,
        title=title,
        x_label="f (Hz)",
        y_label="phase (°)" if phase else "gain (dB)",
        log_x=True,
    )


def time_spec(
    t_ms, curves: Sequence[Curve], *, title: str, y_label: str, y_range=None
) -> UplotSpec:
    """An :func:`xy_spec` against time in ms (the feedforward and trace plots)."""
    return xy_spec(t_ms, curves, title=title, x_label="t (ms)", y_label=y_label, y_range=y_range)


#: the options and a digest of the data last sent to each uPlot handle, by id (viser's
#: handles are unhashable, so no WeakKeyDictionary; the weak reference tells a live handle
#: from a new one at its id)
_SENT_OPTS: dict[int, tuple[weakref.ref, str, bytes]] = {}


def _forget(key: int):
    return lambda _ref: _SENT_OPTS.pop(key, None)


def data_digest(data: Sequence) -> bytes:
    """A digest of a chart's data columns (dtype, shape and bytes of each): equal digests
    mean the browser already holds these very values."""
    h = hashlib.blake2b(digest_size=16)
    for col in data:
        a = np.ascontiguousarray(col)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.tobytes())
    return h.digest()


def apply_spec(handle, spec: UplotSpec, *, full: bool = False) -> bool:
    """Push ``spec`` into an existing uPlot handle; True when anything was sent.

    Only the data is sent when the series, scales, axes and title are unchanged since the
    last call for this handle (so the browser keeps its uPlot instance and just redraws),
    and nothing at all when the data are also the same (viser re-sends a tuple of arrays
    even when it is equal, and every browser would redraw the chart for nothing);
    ``full`` forces the options and the data.
    """
    opts = json.dumps([spec.series, spec.scales, spec.axes, spec.title], sort_keys=True)
    digest = data_digest(spec.data)
    sent = _SENT_OPTS.get(id(handle))
    known = sent is not None and sent[0]() is handle
    if full or not known or sent[1] != opts:
        handle.series = spec.series
        handle.scales = spec.scales
        handle.axes = spec.axes
        handle.title = spec.title
    elif sent[2] == digest:
        return False
    handle.data = spec.data
    _SENT_OPTS[id(handle)] = (weakref.ref(handle, _forget(id(handle))), opts, digest)
    return True


# --- Fig. 2: measured FRF against the model ----------------------------------------------


def _get(d: dict | None, *keys, default=None):
    if not isinstance(d, dict):
        return default
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return default


def frf_errors(meas_mag_db, meas_phase_deg, model_mag_db, model_phase_deg):
    """L(E_mag) in dB (Eq. 2) and E_pha (Eq. 3) from magnitudes in dB and phases in °."""
    gm = 10 ** (finite(meas_mag_db) / 20)
    gx = 10 ** (finite(model_mag_db) / 20)
    with np.errstate(divide="ignore", invalid="ignore"):
        e_mag = np.abs(gm - gx) / gm
        l_e_mag = 20 * np.log10(np.maximum(e_mag, 1e-12))
        pm = finite(meas_phase_deg)
        px = finite(model_phase_deg)
        e_pha = (pm - px) / np.where(np.abs(pm) > 1e-9, pm, np.nan)
    return finite(l_e_mag), finite(e_pha)


def fig2_from_model(model: dict) -> dict:
    """Fig. 2 data from ``GET /model``: the model's Bode (no measurement is stored)."""
    bode = _get(model, "bode", default={}) or {}
    name = _get(_get(model, "profile", default={}), "name", default="model")
    return {
        "name": name,
        "freq_hz": np.asarray(_get(bode, "freq_hz", default=[]), dtype=float),
        "model_mag_db": _get(bode, "mag_db", default=None),
        "model_phase_deg": _get(bode, "phase_deg", default=None),
        "measured": None,
    }


def fig2_from_fit(out: dict) -> dict:
    """Fig. 2 data from ``POST /model/fit`` or ``/model/identify``: the measured FRF, the
    model on the same grid and the server's E_mag (dB) and E_pha (Eqs. 2–3)."""
    frf = _get(out, "frf", default={}) or {}
    err = _get(out, "errors", default={}) or {}
    name = _get(_get(out, "model", default={}), "name", default="fit")
    f_err = np.asarray(_get(err, "freq_hz", default=[]), dtype=float)
    d = {
        "name": name,
        "freq_hz": f_err,
        "model_mag_db": _get(err, "model_mag_db", default=None),
        "model_phase_deg": _get(err, "model_phase_deg", default=None),
        "measured": None,
        "e_mag_db": _get(err, "e_mag_db", default=None),
        "e_pha": _get(err, "e_pha", default=None),
        "band_hz": _get(_get(out, "fit", default={}), "band_hz", default=None),
    }
    if _get(frf, "mag_db") is not None and _get(frf, "phase_deg") is not None:
        d["measured"] = {
            "freq_hz": np.asarray(frf.get("freq_hz", []), dtype=float),
            "mag_db": np.asarray(frf["mag_db"], dtype=float),
            # a measured phase comes wrapped to ±180°: unwrap it for the plot
            "phase_deg": np.degrees(np.unwrap(np.radians(finite(frf["phase_deg"])))),
        }
    return d


def fig2_from_measured(model: dict, measured: dict) -> dict:
    """Fig. 2 data from ``GET /model`` and ``GET /model/frf``: the measured points the active
    model was fitted to, the model on the same frequencies (the server's) and the fit band;
    without measured points (the paper's Eq. 1, a raw PUT) the model's Bode alone."""
    m = measured or {}
    f = np.asarray(_get(m, "freq_hz", default=[]) or [], dtype=float)
    if f.size < 2:
        return fig2_from_model(model)
    name = _get(_get(model, "profile", default={}), "name", default="model")
    return {
        "name": name,
        "freq_hz": f,
        "model_mag_db": finite(m.get("model_mag_db")),
        "model_phase_deg": finite(m.get("model_phase_deg")),
        "measured": {
            "freq_hz": f,
            "mag_db": finite(m.get("mag_db")),
            "phase_deg": np.degrees(np.unwrap(np.radians(finite(m.get("phase_deg"))))),
        },
        "band_hz": m.get("band_hz"),
        "points": True,
    }


#: the fit band's shade (Fig. 2)
BAND_FILL = "rgba(44,160,44,0.12)"


def add_fit_band(spec: UplotSpec, band_hz) -> UplotSpec:
    """``spec`` with the fit band [f_min, f_max] marked: a shaded series that is the plot's
    top inside the band and its bottom outside. Each edge sits on the sample nearest to it
    (in log f), which is repeated once so that the edge is vertical: the other curves get a
    copy of their own value there (no invented point)."""
    if not (isinstance(band_hz, list | tuple) and len(band_hz) == 2):
        return spec
    if not all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in band_hz):
        return spec
    lo, hi = float(band_hz[0]), float(band_hz[1])
    f = np.asarray(spec.data[0], dtype=float)
    if f.size < 2 or not lo < hi or np.any(f <= 0):
        return spec
    lf = np.log10(f)
    i_lo = int(np.argmin(np.abs(lf - math.log10(lo))))
    i_hi = int(np.argmin(np.abs(lf - math.log10(hi))))
    if i_hi <= i_lo:
        return spec
    idx = np.concatenate([np.arange(i_hi + 1), [i_hi], np.arange(i_hi + 1, f.size)])
    idx = np.concatenate([idx[: i_lo + 1], [i_lo], idx[i_lo + 1 :]])
    cols = [np.asarray(d, dtype=float)[idx] for d in spec.data]
    rest = np.concatenate(cols[1:]) if len(cols) > 1 else np.zeros(1)
    bottom, top = float(np.min(rest)), float(np.max(rest))
    pad = 0.05 * (top - bottom or 1.0)
    band = np.full(idx.size, bottom - pad)
    band[i_lo + 1 : i_hi + 2] = top + pad  # from the repeated f_min sample to f_max's
    label = f"fit band {f[i_lo]:.4g}–{f[i_hi]:.4g} Hz"
    series = spec.series + (
        {"label": label, "stroke": GREEN, "width": 1.0, "dash": [3, 3], "fill": BAND_FILL},
    )
    return UplotSpec((*cols, band), series, spec.scales, spec.axes, spec.title, spec.extra)


def _aligned_phase(phase, ref) -> np.ndarray:
    """``phase`` shifted by whole turns to sit closest to ``ref`` (both in °)."""
    p = finite(phase)
    r = finite(ref)
    if p.size == 0 or r.size == 0:
        return p
    k = np.round((np.median(r) - np.median(p)) / 360.0)
    return p + 360.0 * k


def _decades_x(*specs: UplotSpec) -> None:
    """Fix each chart's log f axis to the whole decades around its data. A browser whose
    Fig. 2 went from one set of frequencies to another was seen to keep an auto-ranged
    log axis of −100 … 10⁵ Hz (no ticks, errors on every redraw); a range that is part of
    the options comes with the data it belongs to."""
    for sp in specs:
        f = np.asarray(sp.data[0], dtype=float)
        f = f[np.isfinite(f) & (f > 0)]
        if f.size < 2:
            continue
        lo = 10.0 ** math.floor(math.log10(float(f.min())))
        hi = 10.0 ** math.ceil(math.log10(float(f.max())))
        sp.scales = {
            **sp.scales,
            "x": {**sp.scales["x"], "range": [lo, hi if hi > lo else 10 * lo]},
        }


def _flat_range(values, half: float) -> tuple[float, float] | None:
    """A fixed y range ±``half`` around data that are (all but) constant — a model equal to
    the measurement gives E_pha ≈ 1e-14 everywhere, a span uPlot cannot make ticks for —
    else None (the axis scales itself)."""
    v = finite(values)
    if v.size == 0:
        return None
    lo, hi = float(np.min(v)), float(np.max(v))
    if hi - lo > 1e-6 * max(1.0, abs(lo), abs(hi)):
        return None
    mid = 0.5 * (lo + hi)
    return (mid - half, mid + half)


def fig2_specs(c: dict) -> dict[str, UplotSpec]:
    """Fig. 2: magnitude and phase of measured (solid) vs model (dashed); L(E_mag), E_pha.

    ``c`` comes from :func:`fig2_from_model` or :func:`fig2_from_fit`.
    """
    c = c or {}
    meas = c.get("measured")
    f_mod = np.asarray(c.get("freq_hz", []), dtype=float)
    mod_mag, mod_pha = c.get("model_mag_db"), c.get("model_phase_deg")
    if meas is not None and meas["freq_hz"].size > 1:
        f = meas["freq_hz"]
        if f_mod.size > 1 and mod_mag is not None:
            mod_mag = on_grid(f, f_mod, mod_mag)
            mod_pha = on_grid(f, f_mod, mod_pha)
    else:
        f = f_mod
    name = c.get("name", "model")
    mag_curves, pha_curves = [], []
    if meas is not None:
        pts = bool(c.get("points"))
        label = f"G_mea: {meas['freq_hz'].size} measured points" if pts else "G_mea (measured)"
        width = 1.0 if pts else 1.5
        mag_curves.append(Curve(label, meas["mag_db"], BLUE, width=width, points=pts))
        pha_curves.append(Curve(label, meas["phase_deg"], BLUE, width=width, points=pts))
    if mod_mag is not None and f.size > 1:
        mp = finite(mod_pha)
        if meas is not None:
            mp = _aligned_phase(mp, meas["phase_deg"])
        mag_curves.append(Curve(f"G_x̂: {name}", mod_mag, ORANGE, dash=(6, 4)))
        pha_curves.append(Curve(f"G_x̂: {name}", mp, ORANGE, dash=(6, 4)))
    if not mag_curves or f.size < 2:
        f = np.array([1.0, 10.0])
        mag_curves = [Curve("no data", np.zeros(2), GRAY)]
        pha_curves = [Curve("no data", np.zeros(2), GRAY)]
    specs = {
        "mag": bode_spec(f, mag_curves, title="Fig. 2 — |G| (sensor V / drive V)"),
        "phase": bode_spec(f, pha_curves, title="Fig. 2 — ∠G", phase=True),
    }
    if meas is not None and c.get("band_hz") is not None:
        specs["mag"] = add_fit_band(specs["mag"], c["band_hz"])
        specs["phase"] = add_fit_band(specs["phase"], c["band_hz"])
    _decades_x(specs["mag"], specs["phase"])
    e_mag_db, e_pha = c.get("e_mag_db"), c.get("e_pha")
    f_err = f_mod
    if meas is not None and (e_mag_db is None or e_pha is None) and mod_mag is not None:
        e_mag_db, e_pha = frf_errors(meas["mag_db"], meas["phase_deg"], mod_mag, mod_pha)
        f_err = f
    if e_mag_db is not None and e_pha is not None and f_err.size > 1:
        specs["e_mag"] = xy_spec(
            f_err,
            [Curve("L(E_mag) (dB), Eq. 2", e_mag_db, RED)],
            title="Fig. 2 — L(E_mag) (dB)",
            x_label="f (Hz)",
            y_label="gain (dB)",
            log_x=True,
            y_range=_flat_range(e_mag_db, 10.0),
        )
        specs["e_pha"] = xy_spec(
            f_err,
            [Curve("E_pha, Eq. 3", e_pha, PURPLE)],
            title="Fig. 2 — E_pha (relative)",
            x_label="f (Hz)",
            y_label="E_pha",
            log_x=True,
            y_range=_flat_range(e_pha, 0.1),
        )
        _decades_x(specs["e_mag"], specs["e_pha"])
    return specs


# --- Fig. 4: open and closed loop with and without the notch ------------------------------


def _bode_arrays(analysis: dict) -> dict[str, np.ndarray]:
    b = _get(analysis, "bode", default={}) or {}
    return {
        k: np.asarray(b.get(k, []), dtype=float)
        for k in (
            "freq_hz",
            "open_loop_mag_db",
            "open_loop_phase_deg",
            "closed_loop_mag_db",
            "closed_loop_phase_deg",
        )
    }


def kc_preview(analysis: dict | None, kc: float) -> dict | None:
    """The Fig. 4 curves of the analysed loop with K_C set to ``kc``, from ``analysis``
    (the server's, with its Bode arrays) alone: L = K_C·C₀·D·G_x̂ is linear in K_C, so
    L' = L·kc/K_C exactly, and T' = L'/(1 + L') as the server forms T
    (:func:`afmcore.loop_analysis.analyze_open_loop`). Only the curves: the margins, their
    markers and the verdict are the gate's (None here, ``preview`` True) until the server
    answers for ``kc``. None when ``analysis`` has no Bode arrays or no positive K_C."""
    if not isinstance(analysis, dict):
        return None
    kc0 = analysis.get("kc")
    if kc0 is None:
        kc0 = (analysis.get("controller") or {}).get("kc")
    a = _bode_arrays(analysis)
    f = a["freq_hz"]
    if not (
        isinstance(kc0, int | float)
        and isinstance(kc, int | float)
        and math.isfinite(kc0)
        and math.isfinite(kc)
        and kc0 > 0
        and kc > 0
        and f.size >= 2
        and a["open_loop_mag_db"].size == f.size == a["open_loop_phase_deg"].size
    ):
        return None
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        lw = 10.0 ** (a["open_loop_mag_db"] / 20.0) * np.exp(
            1j * np.radians(a["open_loop_phase_deg"])
        )
        lw = lw * (float(kc) / float(kc0))
        tw = lw / (1.0 + lw)
        bode = {
            "freq_hz": f,
            "open_loop_mag_db": 20.0 * np.log10(np.abs(lw)),
            "open_loop_phase_deg": a["open_loop_phase_deg"],  # K_C > 0 leaves ∠L as it is
            "closed_loop_mag_db": 20.0 * np.log10(np.abs(tw)),
            "closed_loop_phase_deg": np.degrees(np.unwrap(np.angle(tw))),
        }
    return {
        "kc": float(kc),
        "preview": True,
        "bode": bode,
        "gain_margin_db": None,
        "gain_margin_freq_hz": None,
        "phase_margin_deg": None,
        "phase_margin_freq_hz": None,
        "gain_margin_curve": analysis.get("gain_margin_curve"),  # a function of the shape
        "policy": analysis.get("policy"),
    }


def _wrap_phase(p: np.ndarray) -> np.ndarray:
    """Shift an unwrapped phase by whole turns so that it starts in (−360°, 0°]."""
    p = finite(p)
    if p.size == 0:
        return p
    k = np.ceil(p[0] / 360.0)
    return p - 360.0 * k


def _with_marker(f: np.ndarray, at_hz, columns: list[np.ndarray], base: np.ndarray, tip):
    """Insert a vertical marker at ``at_hz``: three samples at that frequency on every
    column (interpolated in log f), where the ``base`` line goes base → ``tip`` → base.

    uPlot draws a series as one path over shared x values, so a marker is a spike of a
    reference line (0 dB, −180°): no gaps or NaNs needed. Returns (f, columns, base)."""
    if not (isinstance(at_hz, int | float) and np.isfinite(at_hz) and tip is not None):
        return f, columns, base
    if not (f[0] < at_hz < f[-1]) or not np.isfinite(tip):
        return f, columns, base
    i = int(np.searchsorted(f, at_hz))
    lf = np.log10(f)
    la = np.log10(at_hz)
    new_cols = []
    for c in columns:
        v = float(np.interp(la, lf, c))
        new_cols.append(np.concatenate([c[:i], [v, v, v], c[i:]]))
    b0 = float(np.interp(la, lf, base))
    new_base = np.concatenate([base[:i], [b0, float(tip), b0], base[i:]])
    return np.concatenate([f[:i], [at_hz] * 3, f[i:]]), new_cols, new_base


def fig4_specs(
    analysis: dict,
    comparison: dict | None = None,
    *,
    label: str = "current",
    comparison_label: str = "comparison",
    proposal: dict | None = None,
    proposal_label: str = "refused proposal (not applied)",
    keys: Sequence[str] | None = None,
) -> dict[str, UplotSpec]:
    """Fig. 4: open-loop L = K_C·C₀·D·G_x̂ and closed-loop T; the active design solid, the
    comparison (the notch toggled) dashed, a refused ``proposal`` dotted red.

    The open-loop magnitude carries the 0 dB line with a spike down to |L| at the phase
    crossover that sets the gain margin (its length is the gain margin); the open-loop
    phase carries the −180° line (the odd multiple of 180° nearest the phase at the gain
    crossover) with a spike up to ∠L at the gain crossover (its length is the phase
    margin). ``keys`` limits which plots are built (hidden plots are not redrawn)."""
    a = _bode_arrays(analysis)
    f = a["freq_hz"]
    if f.size < 2:
        f = np.array([1.0, 10.0])
        a = {k: np.zeros(2) for k in a}
        a["freq_hz"] = f
    b = _bode_arrays(comparison) if comparison is not None else None
    p = _bode_arrays(proposal) if proposal is not None else None
    specs: dict[str, UplotSpec] = {}
    for key, title, phase in (
        ("open_loop_mag_db", "Open loop |L(jω)| (dB), L = K_C·C₀·D·G_x̂", False),
        ("open_loop_phase_deg", "Open loop ∠L(jω) (°)", True),
        ("closed_loop_mag_db", "Closed loop |T(jω)| (dB)", False),
        ("closed_loop_phase_deg", "Closed loop ∠T(jω) (°)", True),
    ):
        if keys is not None and key not in keys:
            continue
        values = _wrap_phase(a[key]) if phase else a[key]
        cols = [values]
        styles = [(label, BLUE, None, 2.0)]
        if b is not None and b["freq_hz"].size > 1:
            v = on_grid(f, b["freq_hz"], b[key])
            cols.append(_wrap_phase(v) if phase else v)
            styles.append((comparison_label, ORANGE, (6, 4), 1.5))
        if p is not None and p["freq_hz"].size > 1:
            v = on_grid(f, p["freq_hz"], p[key])
            cols.append(_wrap_phase(v) if phase else v)
            styles.append((proposal_label, RED, (2, 2), 2.0))
        ff = f
        if key == "open_loop_mag_db":
            base = np.zeros(len(f))
            gm = analysis.get("gain_margin_db") if isinstance(analysis, dict) else None
            tip = -gm if isinstance(gm, int | float) else None
            ff, cols, base = _with_marker(
                f, (analysis or {}).get("gain_margin_freq_hz"), cols, base, tip
            )
            cols.append(base)
            styles.append(("0 dB · spike = gain margin", GRAY, (2, 3), 1.2))
        elif key == "open_loop_phase_deg":
            at = (analysis or {}).get("phase_margin_freq_hz")
            ref = -180.0
            tip = None
            if isinstance(at, int | float) and f[0] < at < f[-1]:
                ph = float(np.interp(np.log10(at), np.log10(f), values))
                pm = (ph + 360.0) % 360.0 - 180.0  # ∠L + 180°, wrapped to [−180°, 180°)
                ref = ph - pm
                tip = ph
            base = np.full(len(f), ref)
            ff, cols, base = _with_marker(f, at, cols, base, tip)
            cols.append(base)
            styles.append(("−180° · spike = phase margin", GRAY, (2, 3), 1.2))
        curves = [
            Curve(lab, c, col, dash, w) for (lab, col, dash, w), c in zip(styles, cols, strict=True)
        ]
        specs[key] = bode_spec(ff, curves, title=title, phase=phase)
    return specs


def gain_margin_curve_spec(
    analysis: dict | None, kc: float | None, y_range: tuple[float, float] = (-20.0, 40.0)
) -> UplotSpec:
    """Gain margin (dB) against K_C (log) from the server's ``gain_margin_curve``, with the
    gate's threshold (``policy.min_gain_margin_db``) and the K_C as set (a vertical spike).

    GM(K_C) = 20·log₁₀(K_C,max/K_C) inside the stable interval (the analysis' definition);
    values beyond ``y_range`` are clipped to it (∞ for an unbounded interval)."""
    a = analysis or {}
    curve = a.get("gain_margin_curve") or {}
    ks = np.asarray(curve.get("kc") or [], dtype=float)
    lo, hi = y_range
    if ks.size < 2:
        ks = np.array([0.1, 10.0])
        gm = np.zeros(2)
    else:
        raw = np.array(
            [np.inf if v is None else float(v) for v in curve.get("gain_margin_db")], dtype=float
        )
        gm = np.clip(np.where(np.isnan(raw), lo, raw), lo, hi)
    thr = float(((a.get("policy") or {}).get("min_gain_margin_db")) or 0.0)
    cols = [gm, np.full(ks.size, thr)]
    floor = np.full(ks.size, lo)
    if isinstance(kc, int | float) and kc > 0:
        ks, cols, floor = _with_marker(ks, float(kc), cols, floor, hi)
    curves = [
        Curve("gain margin (dB)", cols[0], BLUE, width=2.0),
        Curve(f"gate: GM ≥ {thr:.3g} dB", cols[1], RED, (6, 4), 1.5),
        Curve("K_C as set", floor, GRAY, (2, 3), 1.2),
    ]
    return xy_spec(
        ks,
        curves,
        title="Gain margin against K_C",
        x_label="K_C (V/V)",
        y_label="GM (dB)",
        log_x=True,
        y_range=y_range,
    )


# --- Feedforward (Eqs. 8-10) --------------------------------------------------------------


def feedforward_spec(ff: dict) -> dict[str, UplotSpec]:
    """x_d and x_opt (µm) and u_ff (V) over one scan period, t in ms."""
    t = np.asarray(_get(ff, "t_s", "t", default=[]), dtype=float)
    x_d = _get(ff, "x_d_um", "x_d", default=None)
    x_opt = _get(ff, "x_opt_um", "x_opt", default=None)
    u_ff = _get(ff, "u_ff_v", "u_ff", "u_opt_v", default=None)
    n = len(x_opt if x_opt is not None else (x_d if x_d is not None else []))
    if t.size != n:
        period = float(_get(ff, "period_s", default=1.0) or 1.0)
        t = np.linspace(0.0, period, n, endpoint=False)
    t_ms = t * 1e3
    pos = []
    if x_opt is not None:
        pos.append(Curve("x_opt (µm), Eq. 10", x_opt, BLUE, width=2.5))
    if x_d is not None:  # drawn on top: at low rates x_opt ≈ x_d
        pos.append(Curve("x_d (µm), desired triangle", x_d, "#222222", (5, 5), 1.2))
    specs = {}
    if pos:
        specs["position"] = time_spec(
            t_ms, pos, title="Reference over one period", y_label="x (µm)"
        )
    if u_ff is not None:
        u_curves = [Curve("u_ff (V), Eq. 9/12", u_ff, RED)]
        specs["u_ff"] = time_spec(
            t_ms, u_curves, title="Feedforward input over one period", y_label="u_ff (V)"
        )
    return specs


# --- Figs. 7-8: tracking traces ------------------------------------------------------------


def position_half_range(scan_size_um: float, values=()) -> float:
    """Half the y range of the position plot: 0.6 × the scan size, widened in steps of a
    quarter of it when the data go beyond (so the axis is a function of the scan size, and
    changes — re-creating the chart — only when the size changes or the data overshoot)."""
    a = float(scan_size_um) if scan_size_um and np.isfinite(scan_size_um) else 1.0
    half = 0.6 * a
    v = finite(values)
    peak = float(np.max(np.abs(v))) if v.size else 0.0
    if peak > half:
        step = 0.25 * a
        half = step * np.ceil(peak / step)
    return float(half)


def trace_specs(
    t_s,
    x_um,
    x_opt_um,
    error_um,
    *,
    title_suffix: str = "",
    period_s: float | None = None,
    scan_size_um: float | None = None,
) -> dict[str, UplotSpec]:
    """x (solid) against x_opt (dashed), and e_x = x_opt − x, against t in ms.

    With ``period_s`` the time axis is fixed to [0, period] ms (the whole line, whatever
    the browser's chart held before); with ``scan_size_um`` the position axis is fixed to
    ±:func:`position_half_range`. Both are options of the chart: they change — and the
    browser re-creates the chart with the new axes — exactly when the line period or the
    scan size changes."""
    t_ms = finite(t_s) * 1e3
    position = [
        Curve("x (µm), measured", x_um, BLUE, width=2.0),
        Curve("x_opt (µm), desired", x_opt_um, ORANGE, (6, 4)),
    ]
    error = [Curve("e_x = x_opt − x (µm)", error_um, RED)]
    pos_y = None
    if scan_size_um is not None:
        half = position_half_range(scan_size_um, np.concatenate([finite(x_um), finite(x_opt_um)]))
        pos_y = (-half, half)
    specs = {
        "position": time_spec(
            t_ms, position, title=f"Position x vs x_opt{title_suffix}", y_label="x (µm)",
            y_range=pos_y,
        ),
        "error": time_spec(
            t_ms, error, title=f"Tracking error e_x{title_suffix}", y_label="e_x (µm)"
        ),
    }  # fmt: skip
    if period_s is not None and period_s > 0:
        x_range = [0.0, round(float(period_s) * 1e3, 9)]
        for sp in specs.values():
            sp.scales["x"]["range"] = list(x_range)
    return specs


def ilc_spec(
    lines,
    e_max_pct,
    *,
    goal_pct: float | None = None,
    reseeds: Sequence[float] = (),
    x_label: str = "line since seed",
) -> UplotSpec:
    """e_max (Eq. 14) of each line against the line number (mode ilc), with the goal as a
    dashed line and every re-seed in ``reseeds`` (x values) as a vertical spike of the
    "re-seed" series (0 → the plot's top → 0 at that x). The options never depend on the
    data (the y axis scales itself): :func:`apply_spec` then sends only the data, and the
    browser keeps its uPlot (changing options on every push left the plot stuck at its
    first points)."""
    x = finite(lines)
    e = finite(e_max_pct)
    n = min(len(x), len(e))
    x, e = x[:n], e[:n]
    marker = np.zeros(n)
    top = float(max(np.max(e) if n else 0.0, goal_pct or 0.0)) * 1.05 or 1.0
    for at in sorted(reseeds):
        i = int(np.searchsorted(x, at))
        v = float(e[min(i, n - 1)]) if n else 0.0
        x = np.concatenate([x[:i], [at] * 3, x[i:]])
        e = np.concatenate([e[:i], [v] * 3, e[i:]])
        marker = np.concatenate([marker[:i], [0.0, top, 0.0], marker[i:]])
    curves = [Curve("e_max (%), this line", e, PURPLE, width=2.0)]
    if goal_pct is not None:
        curves.append(Curve(f"goal {goal_pct:g} %", np.full(len(x), goal_pct), GRAY, (6, 4)))
    curves.append(Curve("re-seed", marker, "#e8590c", (2, 2), 1.5))
    return xy_spec(
        x,
        curves,
        title="Learning (ILC): e_max per line",
        x_label=x_label,
        y_label="e_max (%)",
    )
