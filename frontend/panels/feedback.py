"""Feedback: K_C (log scale), the PID of Eq. 6 and the notch of Eq. 5; the margins, the stable
K_C range, DC gain and bandwidth; the unstable warning; the Fig. 4 Bode plots."""

from __future__ import annotations

import contextvars
import copy
import json
import math
import threading
import time

from frontend import fmt
from frontend.client import ApiError
from frontend.coalesce import Coalescer
from frontend.limits import Limits, apply_bounds, decade_marks, paper_hint
from frontend.modelinfo import model_row
from frontend.panels.autotune import suggestion_buttons
from frontend.panels.base import Panel, client_id, user_event
from frontend.plots import apply_spec, fig4_specs, gain_margin_curve_spec, kc_preview
from frontend.suggestion import suggestion_html
from frontend.viser_ext import set_slider_marks

#: the element id of the Feedback section's suggestion preview
SUGGESTION_ID = "afm-suggestion-feedback"
#: (path, label, hint, unit of the paper value, step) of the PID and notch number inputs;
#: their bounds, defaults and the paper's values come from ``GET /limits``
PID_FIELDS = (
    ("kp", "K_P (V/V)", "Proportional gain K_P of Eq. 6 (dimensionless, V/V).", "", 0.01),
    ("ki", "K_I (1/s)", "Integral gain K_I of Eq. 6, in 1/s.", "1/s", 1.0),
    ("kd", "K_D (s)", "Derivative gain K_D of Eq. 6, in seconds.", "s", 1e-5),
    (
        "pi_hz",
        "p_i (Hz)",
        "Integral filter pole p_i of Eq. 6, in Hz (K_I/(s + 2πp_i)).",
        "Hz",
        0.01,
    ),
    (
        "sigma_hz",
        "σ (Hz)",
        "Derivative filter pole σ of Eq. 6, in Hz ((2πσ)²/(s + 2πσ)²).",
        "Hz",
        1.0,
    ),
)
NOTCH_FIELDS = (
    ("gain", "k_D gain (V/V)", "Notch gain k_D of Eq. 5 (dimensionless).", "", 0.01),
    (
        "zero_freq_hz",
        "Zero freq (Hz)",
        "Notch zeros z₁,₂ = −d ± j·f: this is f, in Hz, placed near the scanner resonance.",
        "Hz",
        1.0,
    ),
    (
        "zero_damping_hz",
        "Zero damp. (Hz)",
        "Notch zeros z₁,₂ = −d ± j·f: this is d, in Hz (smaller = sharper notch).",
        "Hz",
        0.1,
    ),
    ("pole1_hz", "Pole p₁ (Hz)", "First notch pole, at −p₁ (Hz).", "Hz", 1.0),
    ("pole2_hz", "Pole p₂ (Hz)", "Second notch pole, at −p₂ (Hz).", "Hz", 1.0),
)
KC_HINT = (
    "Loop gain K_C of Eq. 6 (V/V) on a log scale: the slider value is log₁₀ K_C. "
    "Drags are coalesced: the latest value reaches the scanner at the next line. The K_C "
    "range that is stable, and the range the safety gate accepts (margin policy), for the "
    "active model are in the readout below."
)
KC_TEXT_HINT = (
    "Loop gain K_C of Eq. 6 (V/V, dimensionless), exact value (e.g. 0.5 or 1e-2); the "
    "same as the slider above. Invalid input (not a number, ≤ 0, outside the bounds) is "
    "shown as such and not sent."
)
#: typed K_C text is applied once typing pauses this long (s): "0.5" is not sent as "0", "0."
KC_TEXT_SETTLE_S = 0.35
PLOT_VIEWS = ("Open loop", "Closed loop", "GM vs K_C")
PLOT_KEYS = {
    "Open loop": ("open_loop_mag_db", "open_loop_phase_deg"),
    "Closed loop": ("closed_loop_mag_db", "closed_loop_phase_deg"),
    "GM vs K_C": ("gm_curve",),
}
POLICY_CODES = {"gain_margin": "gain margin", "phase_margin": "phase margin"}
CMP_HINT = "K_C (V/V) of the dashed comparison curve: the same PID with the notch toggled."


def paper_feedback(limits: Limits) -> dict | None:
    """The paper's K_C, notch switch, PID and notch (Eqs. 5–6), as the server reports them."""
    ctrl = limits.paper("controller")
    if not isinstance(ctrl, dict):
        return None
    return {k: copy.deepcopy(ctrl[k]) for k in ("kc", "notch_enabled", "pid", "notch") if k in ctrl}


def kc_to_slider(kc: float, log_bounds: tuple[float, float] | None = None) -> float:
    """log₁₀ K_C clipped to the slider's range (``log_bounds``, from the server's K_C bounds)."""
    lo, hi = log_bounds or (-math.inf, math.inf)
    if not (isinstance(kc, int | float) and kc > 0):
        return lo if math.isfinite(lo) else 0.0
    return round(min(hi, max(lo, math.log10(kc))), 2)


def _inward(x, up: bool, digits: int = 4) -> str:
    """``x`` to ``digits`` significant digits, rounded up (``up``) or down: the end of an
    accepted interval shown inside it."""
    if not (isinstance(x, int | float) and math.isfinite(x) and x > 0):
        return fmt.num(x, ".4g")
    e = math.floor(math.log10(x)) - (digits - 1)
    q = x / 10.0**e
    m = math.ceil(q - 1e-9) if up else math.floor(q + 1e-9)
    return f"{m * 10.0**e:.{digits}g}"


def accepted_text(a: dict | None) -> str:
    """The K_C interval the gate accepts, e.g. ``K_C ≤ 1.517 (GM ≥ 6 dB, PM ≥ 30°)``; with
    the piezo's large-signal allowance, ``K_C ≤ 1.47 (GM ≥ 6.28 dB = 6 + 0.28 dB
    large-signal, PM ≥ 30°)``."""
    a = a or {}
    pol = a.get("policy") or {}
    rng = a.get("kc_accepted_range")
    extra = pol.get("large_signal_allowance_db")
    gm = f"GM ≥ {fmt.num(pol.get('min_gain_margin_db'), 'g')} dB"
    if isinstance(extra, int | float) and extra > 0:
        gm = (
            f"GM ≥ {fmt.num(pol.get('min_gain_margin_db'), '.3g')} dB = "
            f"{fmt.num(pol.get('policy_gain_margin_db'), 'g')} + {extra:.2g} dB large-signal"
        )
    rule = f"{gm}, PM ≥ {fmt.num(pol.get('min_phase_margin_deg'), 'g')}°"
    if "kc_accepted_range" not in a:
        return "—"
    if not rng:
        return f"none ({rule})"
    lo, hi = (list(rng) + [None, None])[:2]
    # rounded inwards (a value shown is one the gate accepts: issue 18 item 5)
    lo_s = (
        "" if not isinstance(lo, int | float) or lo <= 1.0001e-6 else f"{_inward(lo, up=True)} ≤ "
    )
    hi_s = "∞" if hi is None else _inward(hi, up=False)
    return f"{lo_s}K_C ≤ {hi_s} ({rule})"


def _loop_rows(a: dict | None, kc) -> list[tuple[str, str]]:
    a = a or {}
    gm = a.get("gain_margin_db")
    headroom = (
        f" (K_C may rise ×{10 ** (gm / 20):.3g})" if isinstance(gm, int | float) and gm > 0 else ""
    )
    at = a.get("gain_margin_freq_hz")
    pm_at = a.get("phase_margin_freq_hz")
    return [
        ("K_C", fmt.num(kc, ".4g")),
        ("Gain margin", fmt.db(gm) + headroom + (f" at {fmt.hz(at)}" if at else "")),
        (
            "Phase margin",
            (fmt.num(a.get("phase_margin_deg"), ".1f") + " °")
            + (f" at {fmt.hz(pm_at)}" if pm_at else ""),
        ),
        ("Stable K_C range", fmt.kc_range_text(a.get("kc_range"))),
        ("Gate accepts", accepted_text(a)),
        ("Closed-loop DC gain", fmt.num(a.get("closed_loop_dc_gain"), ".4g")),
        ("Bandwidth (−3 dB)", fmt.hz(a.get("bandwidth_hz"))),
    ]


def readout_html(
    ev_analysis: dict | None,
    controller: dict | None,
    status: str,
    seq: int,
    server_ms: float | None = None,
    stats=None,
    *,
    active: dict | None = None,
    proposal: dict | None = None,
    version: int | None = None,
    model: dict | None = None,
) -> str:
    """The readout block, rendered from the server's state: the active model, then the loop
    of the *active* controller (``ev_analysis``, its K_C from ``active``): gain and phase
    margin, the stable K_C range, the range the gate accepts, DC gain, bandwidth. A refused
    ``proposal`` (its analysis) gets a second column marked as a preview, not applied.

    ``data-*`` attributes: ``kc`` (the K_C the controls hold), ``active-kc``, ``version``
    (the server state version shown), ``preview`` (1 while a refused proposal is shown),
    ``gm`` (the active gain margin), ``seq`` and the dashboard-side round trip in ms, for
    tests and the latency benchmark.
    """
    a = ev_analysis or {}
    kc = (controller or {}).get("kc")
    akc = (active or {}).get("kc", a.get("kc"))
    gm = a.get("gain_margin_db")
    rows_a = _loop_rows(a, akc)
    rows_p = _loop_rows(proposal, kc) if proposal is not None else None
    cell = "padding:1px 6px 1px 0;"
    head = ""
    if rows_p is not None:
        head = (
            f"<tr><td></td><td style='{cell}color:#2b8a3e;font-weight:700'>Active (server)</td>"
            f"<td style='{cell}color:#b00020;font-weight:700'>Proposal — refused, NOT applied"
            "</td></tr>"
        )
    body = []
    for i, (k, v) in enumerate(rows_a):
        pv = (
            f"<td style='{cell}color:#b00020;font-style:italic'>{fmt.esc(rows_p[i][1])}</td>"
            if rows_p is not None
            else ""
        )
        body.append(
            f"<tr><td style='{cell}color:#555;white-space:nowrap'>{fmt.esc(k)}</td>"
            f"<td style='{cell}font-weight:600'>{fmt.esc(v)}</td>{pv}</tr>"
        )
    span = 3 if rows_p is not None else 2
    if model is not None:
        body.insert(
            0,
            f"<tr><td style='{cell}color:#555'>Active model</td><td colspan='{span - 1}' "
            f"id='afm-model-row' style='{cell}font-weight:600'>{fmt.esc(model_row(model))}</td></tr>",
        )
    body.append(
        f"<tr><td style='{cell}color:#555'>Loop</td><td colspan='{span - 1}' "
        f"style='{cell}font-weight:600'>{fmt.esc(status)}</td></tr>"
    )
    return (
        f"<div id='afm-readout' data-seq='{seq}' data-kc='{fmt.num(kc, '.6g')}' "
        f"data-active-kc='{fmt.num(akc, '.6g')}' data-version='{'' if version is None else version}' "
        f"data-preview='{int(proposal is not None)}' "
        f"data-rt='{fmt.num(server_ms, '.1f')}' "
        + (f"data-submitted='{stats.submitted}' data-sent='{stats.sent}' " if stats else "")
        + f"data-gm='{fmt.num(gm, '.6g')}' style='font-size:0.8em;padding:2px 2px'>"
        f"<table style='border-collapse:collapse'>{head}{''.join(body)}</table></div>"
    )


def parse_kc(text: str, lo: float | None, hi: float | None) -> tuple[float | None, str | None]:
    """``text`` as a K_C, or (None, why it is invalid). Accepts 0.5, 5e-1, 1E3; refuses
    empty, non-numbers, NaN/∞, ≤ 0 and values outside [lo, hi] (the server's bounds)."""
    t = (text or "").strip().replace("−", "-").replace(",", ".")
    if not t:
        return None, "empty: type a positive number such as 0.5"
    try:
        v = float(t)
    except ValueError:
        return None, f"“{text.strip()}” is not a number"
    if not math.isfinite(v):
        return None, "must be a finite number"
    if v <= 0:
        return None, f"{t} is not allowed: K_C must be > 0"
    if isinstance(lo, int | float) and v < lo:
        return None, f"{t} is below the minimum {lo:g}"
    if isinstance(hi, int | float) and v > hi:
        return None, f"{t} is above the maximum {hi:g}"
    return v, None


def warning_html(title: str, message: str, extra: str = "", severity: str = "error") -> str:
    bg, border = ("#b00020", "#5c0010") if severity == "error" else ("#f59f00", "#8a5a00")
    return (
        f"<div id='afm-warning' data-severity='{severity}' style='background:{bg};color:#fff;"
        f"padding:5px 8px;border:3px solid {border};border-radius:6px;margin:2px 0'>"
        f"<div style='font-size:0.95em;font-weight:800;letter-spacing:0.02em'>⚠ {fmt.esc(title)}</div>"
        f"<div style='font-size:0.78em;margin-top:2px'>{fmt.esc(message)}</div>"
        + (
            f"<div style='font-size:0.74em;margin-top:2px;opacity:0.9'>{fmt.esc(extra)}</div>"
            if extra
            else ""
        )
        + "</div>"
    )


class FeedbackPanel(Panel):
    title = "Feedback"

    def __init__(self, app) -> None:
        super().__init__(app)
        self.fields: dict[tuple[str, ...], object] = {}
        self._cmp_key: str | None = None
        self._comparison: dict | None = None
        self._last_analysis: dict | None = None  # of the active state
        self._last_controller: dict | None = None  # as shown in the controls
        self._last_active: dict | None = None
        self._last_ev = None
        self._proposal: dict | None = None  # analysis of a refused proposal (preview)
        # Fig. 4 at the K_C of a slider/text change the server has not answered yet
        # (plots.kc_preview): its curves at once, the margins and verdict with the answer
        self._preview: dict | None = None
        self._warned_msg: str | None = None
        self._invalid: dict[str, str] = {}  # control label -> why its input is invalid
        self._kc_bounds: tuple[float | None, float | None] = (None, None)
        self._kc_timer: threading.Timer | None = None
        self._view = PLOT_VIEWS[0]
        self._cmp = Coalescer(self._fetch_comparison, executor=app.pool, name="fig4-comparison")

    # --- the tuning panel: K_C, readouts, loop plots (always in view) --------------------

    def build_summary(self) -> None:
        gui = self.gui
        # ranges, marks and the paper's values arrive with GET /limits (apply_limits)
        self._kc_log: tuple[float, float] | None = None
        self.kc_slider = gui.add_slider(
            "K_C (log₁₀)",
            min=-1.0,
            max=1.0,
            step=0.01,
            initial_value=0.0,
            hint=KC_HINT,
        )
        # a text box, not a number box: "1e9" must not become 19, and "−1" must say why
        self.kc_number = gui.add_text("K_C (V/V)", "1", hint=KC_TEXT_HINT)
        self.invalid = gui.add_html("", visible=False)
        self.banner = gui.add_html("", visible=False)
        self.revert = gui.add_button(
            "Revert to active",
            hint="Put every control back to the controller that is active on the server "
            "(drops the refused or invalid input).",
            color="red",
            visible=False,
        )
        self.suggest = gui.add_button(
            "Suggest a safe design",
            hint="Preview an auto-tune of the active model for the margins the gate requires: "
            "what it would change, field by field; nothing changes until you accept it (the "
            "tune's result is then a proposal you apply or discard).",
            visible=False,
        )
        # the suggestion is a preview (Auto-tune panel): nothing changes until Accept
        self.suggestion = gui.add_html(suggestion_html(None, SUGGESTION_ID), visible=False)
        self.accept_suggestion, self.dismiss_suggestion = suggestion_buttons(gui, self.app)
        self.app.autotune.add_suggestion_view(self._show_suggestion)
        self.readout = gui.add_html(readout_html(None, None, "waiting for the API…", 0))
        gui.add_markdown("**Fig. 4 — open and closed loop** (solid: active; see legend)")
        self.view = gui.add_button_group(
            "Plots",
            PLOT_VIEWS,
            hint="Which loop plots to show: open loop L (Bode, with the margins marked), "
            "closed loop T, or the gain margin against K_C with the gate's threshold. "
            "Only the plots shown are redrawn. While K_C moves, |L| and T redraw at once from "
            "the active loop (L = K_C·C₀·D·G_x̂ is linear in K_C); the margin marks and the "
            "verdict come with the safety gate's answer.",
        )
        self.plots = {}
        empty = fig4_specs({})
        for key in (
            "open_loop_mag_db",
            "open_loop_phase_deg",
            "closed_loop_mag_db",
            "closed_loop_phase_deg",
        ):
            self.plots[key] = gui.add_uplot(
                **empty[key].kwargs(), aspect=3.0, visible=key in PLOT_KEYS[self._view]
            )
        self.plots["gm_curve"] = gui.add_uplot(
            **gain_margin_curve_spec(None, None).kwargs(),
            aspect=2.2,
            visible="gm_curve" in PLOT_KEYS[self._view],
        )

        @self.view.on_click
        def _(event) -> None:
            self._view = self.view.value
            with self.server.atomic():
                for key, h in self.plots.items():
                    h.visible = key in PLOT_KEYS[self._view]
            self._draw_bode()  # hidden plots were not redrawn: bring the shown ones up to date

        @self.kc_slider.on_update
        def _(event) -> None:
            if not user_event(event):
                return
            kc = float(10**self.kc_slider.value)
            kc = float(f"{kc:.4g}")
            self._set_invalid("K_C (V/V)", None)
            self.kc_number.value = f"{kc:g}"
            self.app.hold_live(self)
            self._show_preview(kc)  # before the write: the chart does not wait for it
            self.app.controller.propose({"kc": kc}, client_id(event))

        @self.kc_number.on_update
        def _(event) -> None:
            if not user_event(event):
                return
            # typing sends every keystroke: apply once it pauses
            if self._kc_timer is not None:
                self._kc_timer.cancel()
            # the timer's thread runs in this callback's context, so the change goes out as
            # the browser's user (frontend.acting); a bare Timer has no acting user and,
            # with login on, the change was refused locally ("log in to change anything")
            ctx = contextvars.copy_context()
            self._kc_timer = threading.Timer(
                KC_TEXT_SETTLE_S, ctx.run, args=(self._apply_kc_text, client_id(event))
            )
            self._kc_timer.daemon = True
            self._kc_timer.start()

        @self.suggest.on_click
        def _(event) -> None:
            ev = self._last_ev
            refusal = ev.refusal if ev is not None else None
            self.app.pool.submit(self.app.autotune.suggest_safe_design, refusal)

        @self.revert.on_click
        def _(event) -> None:
            self._invalid.clear()
            self._show_invalid()
            self.app.controller.revert(client_id(event))

    def _show_suggestion(self, s) -> None:
        """The Auto-tune panel's previewed suggestion (None: accepted or dismissed)."""
        with self.server.atomic():
            self.suggestion.content = suggestion_html(s, SUGGESTION_ID)
            self.suggestion.visible = s is not None
            self.accept_suggestion.visible = self.dismiss_suggestion.visible = s is not None

    def _apply_kc_text(self, cid) -> None:
        text = str(self.kc_number.value)
        kc, why = parse_kc(text, *self._kc_bounds)
        if kc is None:
            self._set_invalid("K_C (V/V)", f"K_C: {why}. Not sent; the scanner keeps K_C = "
                              f"{fmt.num((self._last_active or {}).get('kc'), '.4g')}.")  # fmt: skip
            return
        self._set_invalid("K_C (V/V)", None)
        self.kc_slider.value = kc_to_slider(kc, self._kc_log)
        self.app.hold_live(self)
        self._show_preview(kc)
        self.app.controller.propose({"kc": kc}, cid)

    def _set_invalid(self, label: str, why: str | None) -> None:
        if why is None:
            if self._invalid.pop(label, None) is None:
                return
        else:
            self._invalid[label] = why
        self._show_invalid()

    def _show_invalid(self) -> None:
        with self.server.atomic():
            if self._invalid:
                items = "".join(
                    f"<div data-field='{fmt.esc(k)}'>{fmt.esc(v)}</div>"
                    for k, v in self._invalid.items()
                )
                self.invalid.content = (
                    "<div id='afm-invalid' style='color:#b00020;border:2px solid #b00020;"
                    "border-radius:4px;padding:4px 6px;font-size:0.8em;font-weight:600'>"
                    f"⚠ INVALID INPUT — NOT SENT{items}</div>"
                )
            self.invalid.visible = bool(self._invalid)
            self.revert.visible = (
                bool(self._invalid)
                or self._proposal is not None
                or bool(self._last_ev is not None and self._last_ev.pending)
            )

    # --- the section -------------------------------------------------------------------

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "Feedback path of Fig. 3: **K_C·C₀(s)·D(s)** — PID C₀ (Eq. 6) with the notch D "
            "(Eq. 5) that flattens the scanner resonance so K_C can be high. The margins come "
            "from the closed-loop poles (server analysis)."
        )
        with gui.add_folder("PID C₀(s), Eq. 6"):
            for key, label, hint, _unit, step in PID_FIELDS:
                self._number(("pid", key), label, hint, step)
        with gui.add_folder("Notch D(s), Eq. 5"):
            cb = gui.add_checkbox(
                "Notch on",
                True,
                hint="Cascade the notch filter D(s) with the PID (on/off).",
            )
            self.fields[("notch_enabled",)] = cb

            @cb.on_update
            def _(event) -> None:
                if user_event(event):
                    self.app.controller.propose({"notch_enabled": bool(cb.value)}, client_id(event))

            for key, label, hint, _unit, step in NOTCH_FIELDS:
                self._number(("notch", key), label, hint, step)
        with gui.add_folder("Fig. 4 comparison"):
            self.cmp_kc = gui.add_number("Compare K_C (V/V)", 1.0, step=1e-5, hint=CMP_HINT)
            self.cmp_kc.on_update(lambda e: self._refresh_comparison(force=True))
            reset = gui.add_button(
                "Paper values (Eqs. 5–6)",
                hint="Set K_C = 1, the paper's PID and notch (does not change mode or feedforward).",
            )

            @reset.on_click
            def _(event) -> None:
                paper = paper_feedback(self.app.limits)
                if paper is None:
                    self.app.notify(
                        "No paper values", "The server has not sent /limits yet.",
                        color="yellow", client_id=client_id(event),
                    )  # fmt: skip
                    return
                self.app.controller.propose(paper, client_id(event))

        with gui.add_folder("Saved designs", expand_by_default=False):
            self.design_name = gui.add_text(
                "Name",
                "",
                hint="Name under which the active controller is saved (text, unique).",
            )
            save = gui.add_button(
                "Save active controller", hint="POST /designs: store the active controller."
            )
            self.design_list = gui.add_dropdown(
                "Design", ("—",), hint="A saved design (newest first) to re-apply."
            )
            apply = gui.add_button(
                "Apply design",
                hint="POST /designs/{id}/apply: make it active (safety-checked, 409 if unsafe).",
            )
            self.design_activate_btn = gui.add_button(
                "Make that model active, then apply",
                visible=False,
                color="orange",
                hint="The design was made for another model: POST /designs/{id}/apply?"
                "activate_model=true makes that model active with it (one safety-gate check).",
            )
        save.on_click(lambda e: self.app.pool.submit(self._save_design, client_id(e)))
        apply.on_click(lambda e: self.app.pool.submit(self._apply_design, client_id(e)))
        self.design_activate_btn.on_click(
            lambda e: self.app.pool.submit(self._apply_design, client_id(e), True)
        )
        self._designs: list[dict] = []

    # --- saved designs --------------------------------------------------------------------

    def refresh_designs(self) -> None:
        try:
            designs = sorted(self.api.list_designs(), key=lambda d: -d.get("id", 0))
        except Exception:
            return
        self._designs = designs
        labels = tuple(
            f"#{d['id']} {d['name']} (K_C {fmt.num((d.get('controller') or {}).get('kc'), '.4g')})"
            for d in designs
        ) or ("—",)
        self.design_list.options = labels
        self.design_list.value = labels[0]

    def _save_design(self, cid) -> None:
        name = self.design_name.value.strip()
        if not name:
            self.app.notify("No name", "Type a name for the design first.", color="yellow",
                            client_id=cid)  # fmt: skip
            return
        try:
            d = self.api.save_design(name)
        except ApiError as exc:
            self.app.notify(f"Not saved ({exc.status})", exc.message, color="red", client_id=cid)
            return
        self.app.notify("Design saved", f"#{d.get('id')} {name}", color="green", client_id=cid)
        self.refresh_designs()

    def _apply_design(self, cid, activate_model: bool = False) -> None:
        label = self.design_list.value
        d = next((x for x in self._designs if label.startswith(f"#{x['id']} ")), None)
        if d is None:
            return
        try:
            if activate_model:
                self.api.call(
                    "POST", f"/designs/{int(d['id'])}/apply", params={"activate_model": "true"}
                )
            else:
                self.api.apply_design(int(d["id"]))
        except ApiError as exc:
            body = exc.body if isinstance(exc.body, dict) else {}
            codes = [r.get("code") for r in body.get("reasons") or [] if isinstance(r, dict)]
            # another plant than the active model: offer to make that model active with it
            self.design_activate_btn.visible = "other_plant" in codes and not activate_model
            self.app.notify(f"Not applied ({exc.status})", exc.message, color="red", client_id=cid)
            return
        self.design_activate_btn.visible = False
        # the stream's controller message brings every control (in every browser) along
        self.app.notify("Design applied", label, color="green", client_id=cid, seconds=3.0)

    def on_event(self, kind: str, payload) -> None:
        if kind == "initial":
            self.refresh_designs()
        elif kind == "limits":
            self.apply_limits(payload)
        elif kind == "model":
            self.on_model()

    def apply_limits(self, limits: Limits) -> None:
        """Ranges, defaults and the "Paper: …" hints from ``GET /limits``."""
        paper = paper_feedback(limits) or {}
        kc_log = limits.log_bounds("controller", "kc")
        with self.server.atomic():
            if kc_log is not None:
                self._kc_log = kc_log
                self.kc_slider.min, self.kc_slider.max = kc_log
                set_slider_marks(self.kc_slider, decade_marks(*kc_log))
                self._kc_bounds = limits.bounds("controller", "kc")
                apply_bounds(self.cmp_kc, *limits.bounds("controller", "kc"))
            kc_paper = paper.get("kc")
            if isinstance(kc_paper, int | float) and self._last_controller is None:
                self.kc_number.value = f"{float(kc_paper):g}"
                self.kc_slider.value = kc_to_slider(float(kc_paper), self._kc_log)
            kc0 = limits.paper("kc_without_notch")
            kc0_max = limits.paper("kc_max_without_notch")
            if kc_paper is not None:
                # no stability figure here: the paper's limits hold for the paper's model
                # only, the readout gives the active model's (one truth about K_C limits)
                self.kc_slider.hint = (
                    f"{KC_HINT} Paper's design: K_C = {fmt.num(kc_paper, '.4g')} with the "
                    f"notch, {fmt.num(kc0, '.4g')} without."
                )
            if kc0 is not None:
                self.cmp_kc.hint = (
                    f"{CMP_HINT} Paper Fig. 4: {fmt.num(kc0, '.4g')} without the notch."
                )
                self.cmp_kc.value = float(kc0)
            if "notch_enabled" in paper:
                self.fields[("notch_enabled",)].hint = (
                    "Cascade the notch filter D(s) with the PID (on/off). Paper: "
                    f"{'on' if paper['notch_enabled'] else 'off'}; on the paper's model, "
                    f"without it K_C must stay below {fmt.num(kc0_max, '.2g')}."
                )
            for group, spec in (("pid", PID_FIELDS), ("notch", NOTCH_FIELDS)):
                for key, _label, hint, unit, _step in spec:
                    h = self.fields[(group, key)]
                    apply_bounds(h, *limits.bounds("controller", group, key))
                    value = (paper.get(group) or {}).get(key)
                    h.hint = paper_hint(hint, value, unit)
                    if value is not None and self._last_controller is None:
                        h.value = float(value)  # default until the active controller arrives

    def _number(self, path, label, hint, step) -> None:
        h = self.gui.add_number(label, 0.0, step=step, hint=hint)
        self.fields[path] = h

        def cb(event, path=path, h=h, label=label) -> None:
            if not user_event(event):
                return
            v = float(h.value)
            lo, hi = h.min, h.max
            if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
                self._set_invalid(
                    label, f"{label}: {v:g} is outside [{fmt.num(lo, 'g')}, {fmt.num(hi, 'g')}]"
                )
                return
            self._set_invalid(label, None)
            patch: dict = {}
            node = patch
            for p in path[:-1]:
                node = node.setdefault(p, {})
            node[path[-1]] = v
            self.app.controller.propose(patch, client_id(event))

        h.on_update(cb)

    # --- updates ------------------------------------------------------------------------

    def on_controller(self, ev) -> None:
        ctrl = ev.controller or {}
        self._last_ev = ev
        self._last_controller = ctrl
        self._last_active = ev.active or self._last_active
        if ev.analysis is not None:
            self._last_analysis = ev.analysis
        self._proposal = ev.proposal if ev.refusal is not None else None
        self._settle_preview(ev)
        # the controls follow the server after a remote change or a revert; after a local
        # edit they hold what the user set (a refused value stays, marked as a preview)
        if ev.source != "local":
            self._set_controls(ctrl)
        status, banner = self._status(ev)
        with self.server.atomic():
            if banner is None:
                self.banner.visible = False
            else:
                self.banner.content = banner
                self.banner.visible = True
            # a gate refusal (409) offers a design that meets the gate
            self.suggest.visible = bool(ev.refusal is not None and ev.refusal.status == 409)
            self._render_readout(status, ev)
            self._draw_bode()
        self.server.flush()  # send now rather than at the next 1/60 s message window
        self.app.release_live(self)
        self._show_invalid()
        if not ev.pending:
            self.app.clear_notification("refusal")
        self._refresh_comparison()

    def _render_readout(self, status: str, ev=None) -> None:
        ev = ev or self._last_ev
        rt = (time.monotonic() - ev.t_submit) * 1e3 if ev is not None and ev.t_submit else None
        self.readout.content = readout_html(
            self._last_analysis,
            self._last_controller,
            status,
            ev.seq if ev is not None else 0,
            rt,
            self.app.controller.put_stats,
            active=self._last_active,
            proposal=self._proposal,
            version=ev.version if ev is not None else None,
            model=self.app.model,
        )

    def _set_controls(self, ctrl: dict) -> None:
        kc = ctrl.get("kc")
        if isinstance(kc, int | float):
            self.kc_number.value = f"{float(kc):g}"
            self.kc_slider.value = kc_to_slider(float(kc), self._kc_log)
            self._invalid.pop("K_C (V/V)", None)
        for path, h in self.fields.items():
            node = ctrl
            for p in path:
                node = node.get(p) if isinstance(node, dict) else None
            if node is None:
                continue
            try:
                h.value = bool(node) if path == ("notch_enabled",) else float(node)
                self._invalid.pop(h.label, None)
            except Exception:  # value outside the input's bounds: leave it
                pass

    def _status(self, ev) -> tuple[str, str | None]:
        a = ev.analysis or self._last_analysis or {}
        ctrl = ev.controller or {}
        active = ev.active or {}
        mode = active.get("mode", ctrl.get("mode"))
        if ev.error:
            return "unknown (API error)", warning_html(
                "API ERROR — NOT APPLIED", ev.error, "The scanner keeps its last controller."
            )
        if ev.refusal is not None:
            r: ApiError = ev.refusal
            keep = (
                f"The scanner keeps the active controller (K_C = {fmt.num(active.get('kc'), '.4g')})."
                if active
                else "The scanner keeps its active controller."
            )
            reasons = r.body.get("reasons") if isinstance(r.body, dict) else None
            codes = [x.get("code") for x in reasons or [] if isinstance(x, dict)]
            prop = ev.proposal or {}
            if r.status == 422:
                title = "INVALID INPUT — NOT APPLIED"
                label = "invalid input, refused by the server"
            elif "unstable" in codes or prop.get("stable") is False:
                title = "UNSTABLE — NOT APPLIED"
                label = "UNSTABLE — refused by the server"
            elif any(c in POLICY_CODES for c in codes):
                which = " and ".join(POLICY_CODES[c] for c in codes if c in POLICY_CODES)
                title = f"MARGIN POLICY — NOT APPLIED ({which} below the minimum)"
                label = f"stable, but refused: {which} below the policy"
            else:
                title = "REFUSED — NOT APPLIED"
                label = "refused by the server" + (f" ({', '.join(codes)})" if codes else "")
            msg = f"Server said ({r.status}): {r.message}"
            hints = [x["hint"] for x in reasons or [] if isinstance(x, dict) and x.get("hint")]
            if hints:
                msg = msg.rstrip(". ") + ". Next step: " + "; ".join(dict.fromkeys(hints)) + "."
            extra = keep
            if "kc_accepted_range" in a:
                extra += f" The gate accepts {accepted_text(a)}."
            extra += " Press “Revert to active” to drop the proposal."
            self._notify_refusal(title, msg, ev.client_id)
            return label, warning_html(title, msg, extra)
        self._warned_msg = None
        if a.get("stable") is False:
            if mode == "dc":
                return "unstable if closed (DC-gain mode: feedback off)", warning_html(
                    "LOOP WOULD BE UNSTABLE",
                    f"At K_C = {fmt.num(active.get('kc'), '.4g')} the closed loop is unstable "
                    f"(stable range {fmt.kc_range_text(a.get('kc_range'))}).",
                    "Harmless in DC-gain mode, where the feedback loop is open; switching to "
                    "feedback will be refused.",
                    severity="warn",
                )
            return "UNSTABLE", warning_html(
                "UNSTABLE", "The closed loop has right-half-plane poles."
            )
        label = {
            "initial": "stable (active)",
            "remote": "stable, active (changed elsewhere or new model)",
            "revert": "stable, active (reverted)",
        }
        return label.get(ev.source, "stable, applied"), None

    def _notify_refusal(self, title: str, msg: str, cid: int | None) -> None:
        if msg == self._warned_msg:
            return  # one toast per distinct refusal, not one per drag step
        self._warned_msg = msg
        # at most one live refusal toast per browser: a new refusal replaces the old one
        self.app.notify(title, msg, color="red", client_id=cid, seconds=8.0, key="refusal")

    def on_model(self) -> None:
        """The active model changed (GET /model answered): its row in the readout."""
        if self._last_ev is not None:
            status, _banner = self._status(self._last_ev)
            self._render_readout(status)

    # --- the K_C preview ------------------------------------------------------------------

    def _kc_only(self) -> bool:
        """True when the controls differ from the analysed controller in K_C alone (else a
        curve scaled from the analysis would not be the loop's)."""
        ctrl = (self._last_analysis or {}).get("controller")
        shown = self.app.controller.snapshot()
        if not isinstance(ctrl, dict) or not isinstance(shown, dict):
            return False
        return {**ctrl, "kc": None} == {**shown, "kc": None}

    def _previewable(self, kc: float) -> dict | None:
        """The preview of K_C = ``kc`` (:func:`frontend.plots.kc_preview`), when
        :meth:`_kc_only`."""
        return kc_preview(self._last_analysis, kc) if self._kc_only() else None

    def _show_preview(self, kc: float) -> None:
        """Draw Fig. 4 at the new K_C now (the write is on its way to the gate)."""
        preview = self._previewable(kc)
        if preview is None:
            return
        self._preview = preview
        with self.server.atomic():
            self._draw_bode()
        self.server.flush()

    def _settle_preview(self, ev) -> None:
        """After an answer: the server's figure replaces the preview once it is for the
        previewed K_C (applied or refused), or when the state changed otherwise; an answer
        for an older K_C (a newer one is still on its way) keeps the newer preview."""
        if self._preview is None:
            return
        kc = self._preview["kc"]
        answered = (ev.controller or {}).get("kc")
        if ev.source == "local" and answered != kc and self.app.controller.busy:
            # scaled again from the analysis this answer brought
            self._preview = self._previewable(kc)
            if self._preview is not None:
                return
        self._preview = None

    def _draw_bode(self) -> None:
        if self._last_analysis is None:
            return
        shown = PLOT_KEYS[self._view]
        active = self._last_active or self._last_controller or {}
        preview = self._preview if self._preview is not None and self._kc_only() else None
        if "gm_curve" in shown:
            apply_spec(
                self.plots["gm_curve"],
                gain_margin_curve_spec(
                    self._last_analysis, active.get("kc") if preview is None else preview["kc"]
                ),
            )
            return
        on = bool(active.get("notch_enabled", True))
        # static labels: a changing label would make every browser rebuild its chart
        label = f"active: {'with' if on else 'without'} notch (solid)"
        cmp_label = f"{'without' if on else 'with'} notch, K_C = {fmt.num(self.cmp_kc.value, '.4g')} (dashed)"
        if preview is not None:  # K_C > 0 leaves ∠L as it is: that plot waits for its mark
            shown = [k for k in shown if k != "open_loop_phase_deg"]
        specs = fig4_specs(
            self._last_analysis if preview is None else preview,
            self._comparison,
            label=label,
            comparison_label=cmp_label,
            proposal=self._proposal,
            keys=shown,
        )
        for key in shown:
            apply_spec(self.plots[key], specs[key])

    # --- Fig. 4 comparison curve ----------------------------------------------------------

    def _comparison_request(self) -> dict | None:
        ctrl = self._last_active or self._last_controller
        if not ctrl:
            return None
        c = copy.deepcopy(ctrl)
        c["notch_enabled"] = not bool(ctrl.get("notch_enabled", True))
        c["kc"] = float(self.cmp_kc.value)
        c["mode"] = "fb"
        return c

    def _refresh_comparison(self, force: bool = False) -> None:
        req = self._comparison_request()
        if req is None:
            return
        key = json.dumps(
            {k: req.get(k) for k in ("kc", "notch_enabled", "pid", "notch")}, sort_keys=True
        )
        if key == self._cmp_key and not force:
            return
        self._cmp_key = key
        self._cmp.submit(req)

    def _fetch_comparison(self, req: dict) -> None:
        t0 = time.monotonic()
        try:
            self._comparison = self.api.analyze(req)
        except ApiError as exc:
            self._comparison = exc.analysis
        if self._comparison is not None:
            self._draw_bode()
        self.app.log_timing("comparison", time.monotonic() - t0)
