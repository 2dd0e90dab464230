"""Feedback: K_C (log scale), the PID of Eq. 6 and the notch of Eq. 5; the margins, the stable
K_C range, DC gain and bandwidth; the unstable warning; the Fig. 4 Bode plots."""

from __future__ import annotations

import copy
import json
import math
import time

from frontend import fmt
from frontend.client import ApiError
from frontend.coalesce import Coalescer
from frontend.limits import Limits, apply_bounds, decade_marks, paper_hint, set_marks
from frontend.panels.base import Panel, client_id, user_event
from frontend.plots import apply_spec, fig4_specs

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
    "Drags are coalesced: the latest value reaches the scanner at the next line."
)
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


def readout_html(
    ev_analysis: dict | None,
    controller: dict | None,
    status: str,
    seq: int,
    server_ms: float | None = None,
    stats=None,
) -> str:
    """The readout block: gain margin, phase margin, stable K_C range, DC gain, bandwidth.

    ``data-*`` attributes (K_C, gain margin, sequence number and the dashboard-side round
    trip in ms) let tests and the latency benchmark see an update arrive.
    """
    a = ev_analysis or {}
    kc = (controller or {}).get("kc")
    gm = a.get("gain_margin_db")
    headroom = (
        f" (K_C may rise ×{10 ** (gm / 20):.3g})" if isinstance(gm, int | float) and gm > 0 else ""
    )
    at = a.get("gain_margin_freq_hz")
    pm_at = a.get("phase_margin_freq_hz")
    rows = [
        ("Gain margin", fmt.db(gm) + headroom + (f" at {fmt.hz(at)}" if at else "")),
        (
            "Phase margin",
            (fmt.num(a.get("phase_margin_deg"), ".1f") + " °")
            + (f" at {fmt.hz(pm_at)}" if pm_at else ""),
        ),
        ("Stable K_C range", fmt.kc_range_text(a.get("kc_range"))),
        ("Closed-loop DC gain", fmt.num(a.get("closed_loop_dc_gain"), ".4g")),
        ("Bandwidth (−3 dB)", fmt.hz(a.get("bandwidth_hz"))),
        ("Loop", status),
    ]
    body = "".join(
        f"<tr><td style='padding:1px 8px 1px 0;color:#555;white-space:nowrap'>{fmt.esc(k)}</td>"
        f"<td style='padding:1px 0;font-weight:600'>{fmt.esc(v)}</td></tr>"
        for k, v in rows
    )
    return (
        f"<div id='afm-readout' data-seq='{seq}' data-kc='{fmt.num(kc, '.6g')}' "
        f"data-rt='{fmt.num(server_ms, '.1f')}' "
        + (f"data-submitted='{stats.submitted}' data-sent='{stats.sent}' " if stats else "")
        + f"data-gm='{fmt.num(gm, '.6g')}' style='font-size:0.85em;padding:2px 4px'>"
        f"<table style='border-collapse:collapse'>{body}</table></div>"
    )


def warning_html(title: str, message: str, extra: str = "", severity: str = "error") -> str:
    bg, border = ("#b00020", "#5c0010") if severity == "error" else ("#f59f00", "#8a5a00")
    return (
        f"<div id='afm-warning' data-severity='{severity}' style='background:{bg};color:#fff;"
        f"padding:10px 12px;border:3px solid {border};border-radius:6px;margin:4px 0'>"
        f"<div style='font-size:1.05em;font-weight:800;letter-spacing:0.02em'>⚠ {fmt.esc(title)}</div>"
        f"<div style='font-size:0.85em;margin-top:4px'>{fmt.esc(message)}</div>"
        + (
            f"<div style='font-size:0.8em;margin-top:4px;opacity:0.9'>{fmt.esc(extra)}</div>"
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
        self._last_analysis: dict | None = None
        self._last_controller: dict | None = None
        self._warned_msg: str | None = None
        self._cmp = Coalescer(self._fetch_comparison, executor=app.pool, name="fig4-comparison")

    # --- the always-visible summary (above the tabs) ------------------------------------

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
        self.kc_number = gui.add_number(
            "K_C (V/V)",
            1.0,
            step=1e-5,
            hint="Loop gain K_C of Eq. 6 (dimensionless), exact value; same as the slider above.",
        )
        self.banner = gui.add_html("", visible=False)
        self.readout = gui.add_html(readout_html(None, None, "waiting for the API…", 0))

        @self.kc_slider.on_update
        def _(event) -> None:
            if not user_event(event):
                return
            kc = float(10**self.kc_slider.value)
            kc = float(f"{kc:.4g}")
            self.kc_number.value = kc
            self.app.controller.propose({"kc": kc}, client_id(event))

        @self.kc_number.on_update
        def _(event) -> None:
            if not user_event(event):
                return
            kc = float(self.kc_number.value)
            if not kc > 0:
                return
            self.kc_slider.value = kc_to_slider(kc, self._kc_log)
            self.app.controller.propose({"kc": kc}, client_id(event))

    # --- the tab ------------------------------------------------------------------------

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
        save.on_click(lambda e: self.app.pool.submit(self._save_design, client_id(e)))
        apply.on_click(lambda e: self.app.pool.submit(self._apply_design, client_id(e)))
        self._designs: list[dict] = []

        self.plots = {}
        with gui.add_folder("Fig. 4 — open and closed loop"):
            empty = fig4_specs({})
            for key in (
                "open_loop_mag_db",
                "open_loop_phase_deg",
                "closed_loop_mag_db",
                "closed_loop_phase_deg",
            ):
                self.plots[key] = gui.add_uplot(**empty[key].kwargs(), aspect=1.9)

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

    def _apply_design(self, cid) -> None:
        label = self.design_list.value
        d = next((x for x in self._designs if label.startswith(f"#{x['id']} ")), None)
        if d is None:
            return
        try:
            self.api.apply_design(int(d["id"]))
        except ApiError as exc:
            self.app.notify(f"Not applied ({exc.status})", exc.message, color="red", client_id=cid)
            return
        # the stream's controller message brings every control (in every browser) along
        self.app.notify("Design applied", label, color="green", client_id=cid, seconds=3.0)

    def on_event(self, kind: str, payload) -> None:
        if kind == "initial":
            self.refresh_designs()
        elif kind == "limits":
            self.apply_limits(payload)

    def apply_limits(self, limits: Limits) -> None:
        """Ranges, defaults and the "Paper: …" hints from ``GET /limits``."""
        paper = paper_feedback(limits) or {}
        kc_log = limits.log_bounds("controller", "kc")
        with self.server.atomic():
            if kc_log is not None:
                self._kc_log = kc_log
                self.kc_slider.min, self.kc_slider.max = kc_log
                set_marks(self.kc_slider, decade_marks(*kc_log))
                apply_bounds(self.kc_number, *limits.bounds("controller", "kc"))
                apply_bounds(self.cmp_kc, *limits.bounds("controller", "kc"))
            kc_paper = paper.get("kc")
            if isinstance(kc_paper, int | float) and self._last_controller is None:
                self.kc_number.value = float(kc_paper)
                self.kc_slider.value = kc_to_slider(float(kc_paper), self._kc_log)
            kc_max, kc0 = limits.paper("kc_max_with_notch"), limits.paper("kc_without_notch")
            kc0_max = limits.paper("kc_max_without_notch")
            if kc_paper is not None:
                self.kc_slider.hint = (
                    f"{KC_HINT} Paper: K_C = {fmt.num(kc_paper, '.4g')} with the notch "
                    f"(stable up to {fmt.num(kc_max, '.3g')}), {fmt.num(kc0, '.4g')} without "
                    f"(up to {fmt.num(kc0_max, '.2g')})."
                )
            if kc0 is not None:
                self.cmp_kc.hint = (
                    f"{CMP_HINT} Paper Fig. 4: {fmt.num(kc0, '.4g')} without the notch."
                )
                self.cmp_kc.value = float(kc0)
            if "notch_enabled" in paper:
                self.fields[("notch_enabled",)].hint = (
                    "Cascade the notch filter D(s) with the PID (on/off). Paper: "
                    f"{'on' if paper['notch_enabled'] else 'off'}; without it K_C must stay "
                    f"below {fmt.num(kc0_max, '.2g')}."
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

        def cb(event, path=path, h=h) -> None:
            if not user_event(event):
                return
            v = float(h.value)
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
        self._last_controller = ctrl
        if ev.analysis is not None:
            self._last_analysis = ev.analysis
        # the controls follow the controller shown (remote changes; after a local edit
        # they already hold these values, so nothing is sent back)
        if ev.source != "local":
            self._set_controls(ctrl)
        status, banner = self._status(ev)
        with self.server.atomic():
            if banner is None:
                self.banner.visible = False
            else:
                self.banner.content = banner
                self.banner.visible = True
            rt = (time.monotonic() - ev.t_submit) * 1e3 if ev.t_submit else None
            self.readout.content = readout_html(
                self._last_analysis, ctrl, status, ev.seq, rt, self.app.controller.put_stats
            )
            self._draw_bode()
        self.server.flush()  # send now rather than at the next 1/60 s message window
        self._refresh_comparison()

    def _set_controls(self, ctrl: dict) -> None:
        kc = ctrl.get("kc")
        if isinstance(kc, int | float):
            self.kc_number.value = float(kc)
            self.kc_slider.value = kc_to_slider(float(kc), self._kc_log)
        for path, h in self.fields.items():
            node = ctrl
            for p in path:
                node = node.get(p) if isinstance(node, dict) else None
            if node is None:
                continue
            try:
                h.value = bool(node) if path == ("notch_enabled",) else float(node)
            except Exception:  # value outside the input's bounds: leave it
                pass

    def _status(self, ev) -> tuple[str, str | None]:
        a = ev.analysis or self._last_analysis or {}
        ctrl = ev.controller or {}
        mode = ctrl.get("mode")
        if ev.error:
            return "unknown (API error)", warning_html(
                "API ERROR — NOT APPLIED", ev.error, "The scanner keeps its last controller."
            )
        if ev.refusal is not None:
            r: ApiError = ev.refusal
            active = ev.active or {}
            keep = (
                f"The scanner keeps the active controller (K_C = {fmt.num(active.get('kc'), '.4g')})."
                if active
                else "The scanner keeps its active controller."
            )
            unstable = a.get("stable") is False or any(
                isinstance(x, dict) and x.get("code") == "unstable"
                for x in (r.body.get("reasons") or [] if isinstance(r.body, dict) else [])
            )
            title = "UNSTABLE — NOT APPLIED" if unstable else "REFUSED — NOT APPLIED"
            msg = f"Server said ({r.status}): {r.message}"
            self._notify_refusal(title, msg, ev.client_id)
            return ("UNSTABLE — refused by the server" if unstable else "refused by the server"), (
                warning_html(title, msg, keep)
            )
        self._warned_msg = None
        if a.get("stable") is False:
            if mode == "dc":
                return "unstable if closed (DC-gain mode: feedback off)", warning_html(
                    "LOOP WOULD BE UNSTABLE",
                    f"At K_C = {fmt.num(ctrl.get('kc'), '.4g')} the closed loop is unstable "
                    f"(stable range {fmt.kc_range_text(a.get('kc_range'))}).",
                    "Harmless in DC-gain mode, where the feedback loop is open; switching to "
                    "feedback will be refused.",
                    severity="warn",
                )
            return "UNSTABLE", warning_html(
                "UNSTABLE", "The closed loop has right-half-plane poles."
            )
        label = {"initial": "stable (active)", "remote": "stable, applied (changed elsewhere)"}
        return label.get(ev.source, "stable, applied"), None

    def _notify_refusal(self, title: str, msg: str, cid: int | None) -> None:
        if msg == self._warned_msg:
            return  # one toast per distinct refusal, not one per drag step
        self._warned_msg = msg
        self.app.notify(title, msg, color="red", client_id=cid, seconds=8.0)

    def _draw_bode(self) -> None:
        if self._last_analysis is None:
            return
        ctrl = self._last_controller or {}
        on = bool(ctrl.get("notch_enabled", True))
        # static labels: a changing label would make every browser rebuild its chart
        label = f"{'with' if on else 'without'} notch, K_C as set (solid)"
        cmp_label = f"{'without' if on else 'with'} notch, K_C = {fmt.num(self.cmp_kc.value, '.4g')} (dashed)"
        specs = fig4_specs(
            self._last_analysis, self._comparison, label=label, comparison_label=cmp_label
        )
        for key, h in self.plots.items():
            apply_spec(h, specs[key])

    # --- Fig. 4 comparison curve ----------------------------------------------------------

    def _comparison_request(self) -> dict | None:
        ctrl = self._last_controller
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
