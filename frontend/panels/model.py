"""Model: Bode of the measured response against the model, E_mag/E_pha (Fig. 2); upload an
FRF CSV and fit it, identify from the live scanner, make a model active.

The sensor's sign: *Flip sensor sign* fits with ``sensor_sign = −1`` (the loop sees −G, for
an FRF whose low-frequency phase is ≈ 180°, like the CubeSpec example). A fit whose gain is
negative and not flipped says so and offers *Flip sign and fit again*. Every fit is stored
on the server (its ``model_id``): the Auto-tune section can tune any of them."""

from __future__ import annotations

import threading

from frontend import fmt
from frontend.client import ApiError
from frontend.client_extra import example_frf, with_hints
from frontend.client_fit import FitApi, fit_form, run_job
from frontend.limits import Limits, apply_bounds, paper_hint
from frontend.modelinfo import dc_gain as zpk_dc_gain
from frontend.modelinfo import model_figures, source_of
from frontend.panels.base import Panel, client_id
from frontend.plots import (
    apply_spec,
    fig2_from_fit,
    fig2_from_measured,
    fig2_from_model,
    fig2_specs,
)

POLES_HINT = "Model order: number of poles of G_x̂ (Eq. 1), when the order is not chosen."
ZEROS_HINT = "Number of zeros of G_x̂ (Eq. 1), when the order is not chosen."
FMIN_HINT = "Lowest frequency used in the fit (Hz); 0 = from the file's first point."
FMAX_HINT = "Highest frequency used in the fit (Hz); 0 = up to the file's last point."
AUTO_HINT = (
    "Choose the model order from the data (order selection: interleaved validation, the "
    "fewest parameters within 25 % of the best, no heavily damped pole pair in the band); "
    "untick to use the counts below."
)


def fit_settings(auto: bool, n_poles, n_zeros, fmin_hz, fmax_hz, activate) -> dict[str, str]:
    """The fit form for the panel's values (0 Hz = the file's own end; ``auto``: no order,
    so the server chooses it) — what the panel sends, whoever reads it."""
    return fit_form(
        None if auto else int(n_poles),
        None if auto else int(n_zeros),
        float(fmin_hz) or None,
        float(fmax_hz) or None,
        bool(activate),
    )


def progress_html(st: dict | None) -> str:
    """The job's progress box (``#afm-fit-progress``; data-state idle|running|done|failed|
    cancelled, data-stage, data-done, data-total)."""
    st = st or {"state": "idle"}
    state = str(st.get("state", "idle"))
    stage = str(st.get("stage", ""))
    done, total = int(st.get("done") or 0), int(st.get("total") or 0)
    frac = float(st.get("fraction") or 0.0)
    if state == "running":
        text = (
            f"Fitting: {fmt.esc(stage)} {done}/{total} ({100 * frac:.0f} %, "
            f"{float(st.get('elapsed_s') or 0):.1f} s)"
        )
    elif state == "idle":
        text = ""
    else:
        text = f"Fit job {fmt.esc(state)}" + (
            f": {fmt.esc(st.get('error'))}" if st.get("error") else ""
        )
    bar = (
        f"<progress max='1' value='{frac:.3f}' style='width:100%'></progress>"
        if state == "running"
        else ""
    )
    return (
        f"<div id='afm-fit-progress' data-state='{fmt.esc(state)}' data-stage='{fmt.esc(stage)}' "
        f"data-done='{done}' data-total='{total}'>{bar}<div>{text}</div></div>"
    )


def notes_html(fit: dict | None) -> str:
    """The fit's notes (``#afm-fit-notes``): points used of given and why, the order (given
    or chosen), right-half-plane zeros, polarity, and the fitter's own notes."""
    fit = fit or {}
    notes = [str(n) for n in fit.get("notes") or []]
    pts = fit.get("points") or {}
    attrs = (
        f"data-used='{pts.get('used', '')}' data-given='{pts.get('given', '')}' "
        f"data-polarity='{fit.get('polarity', '')}' data-rhp='{len(fit.get('rhp_zeros_hz') or [])}'"
    )
    items = "".join(f"<li>{fmt.esc(n)}</li>" for n in notes)
    body = f"<b>Fit notes</b><ul style='margin:0;padding-left:1.2em'>{items}</ul>" if notes else ""
    return f"<div id='afm-fit-notes' {attrs}>{body}</div>"


def fig2_note_html(measured: dict | None, error: str | None = None) -> str:
    """What Fig. 2 shows (``#afm-fig2-note``; data-points, data-given, data-band): the
    measured points overlaid and the fit band, or why there are none (the paper's Eq. 1
    was not fitted to a measurement)."""
    if error is not None:
        body = f"Measured points unavailable: {fmt.esc(error)}"
        return f"<div id='afm-fig2-note' data-points='0' data-given='0'>{body}</div>"
    m = measured or {}
    n = len(m.get("freq_hz") or [])
    given = int(m.get("given") or n)
    band = m.get("band_hz") or None
    data = (
        f"data-points='{n}' data-given='{given}' data-source='{fmt.esc(m.get('source_text', ''))}'"
    )
    if band:
        data += f" data-band='{band[0]:.6g},{band[1]:.6g}'"
    if measured is None:
        body = ""
    elif n == 0:
        body = f"<b>No measured points</b>: {fmt.esc(m.get('note') or 'none stored')}."
    else:
        body = (
            f"Fig. 2 overlays the {fmt.esc(m.get('note') or f'{n} measured points')} "
            f"({fmt.esc(m.get('source_text', ''))}) on the model"
            + (f"; the fit band {fmt.hz(band[0])} … {fmt.hz(band[1])} is shaded." if band else ".")
        )
    return f"<div id='afm-fig2-note' {data} style='font-size:0.9em'>{body}</div>"


def _fit_band_edge(gui, label: str, step: float, hint: str):
    """A number for one edge of the fit band: 0 … 100 kHz, 0 = the file's own end."""
    return gui.add_number(label, 0.0, min=0.0, max=1e5, step=step, hint=hint)


def _roots_text(roots) -> str:
    out = []
    for r in roots or []:
        if isinstance(r, list | tuple) and len(r) == 2:
            re_, im = r
            out.append(f"{re_:.4g}{'+' if im >= 0 else '−'}{abs(im):.4g}j" if im else f"{re_:.4g}")
        else:
            out.append(str(r))
    return ", ".join(out) or "—"


def model_summary_html(model: dict, heading: str = "Active model") -> str:
    p = (model or {}).get("profile") or {}
    g = p.get("g_sensor") or {}
    _dc, res = model_figures(model)  # the server's, or from the zpk (a fit not yet active)
    # g_sensor in a profile is the measured model; the loop sees sensor_sign times it
    measured_dc = zpk_dc_gain(g) if g else None
    sign = p.get("sensor_sign", 1)
    rows = [
        (heading, p.get("name", "—")),
        ("Source", source_of(model)),
        (
            "Sensor sign",
            "−1 (flipped: the loop sees −G)" if sign == -1 else "+1 (as measured)",
        ),
        ("Poles (Hz)", _roots_text(g.get("poles_hz"))),
        ("Zeros (Hz)", _roots_text(g.get("zeros_hz"))),
        ("Gain k_x̂ (Eq. 1, measured)", fmt.num(g.get("gain"), ".5g")),
        ("DC gain (V/V, measured)", fmt.num(measured_dc, ".4g")),
        (
            "DC gain the loop sees (V/V)",
            fmt.num(None if measured_dc is None else sign * measured_dc, ".4g"),
        ),
        ("Resonance", fmt.hz(res)),
        ("Sensor (µm/V, Eq. 4)", fmt.num(p.get("sensor_um_per_v"), ".4g")),
    ]
    fit = model.get("fit") or {}
    if fit.get("e_mag_max") is not None:
        rows.append(
            (
                "E_mag (Eq. 2) median / max",
                f"{fmt.num(fit.get('e_mag_median'), '.3g')} / "
                f"{fmt.num(fit.get('e_mag_max'), '.3g')}",
            )
        )
        band = fit.get("band_hz") or [None, None]
        rows.append(("Fit band", f"{fmt.hz(band[0])} … {fmt.hz(band[1])}"))
    return "<div id='afm-model'>" + fmt.html_table(["", ""], rows) + "</div>"


class ModelPanel(Panel):
    title = "Model"

    def __init__(self, app) -> None:
        super().__init__(app)
        self._upload: tuple[str, bytes] | None = None
        self._last_fit: dict | None = None
        self._cancel = threading.Event()
        self._job: str | None = None
        self._draw_lock = threading.Lock()

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "Scanner model G_x̂ (drive V → sensor V, Eq. 1) against the measured frequency "
            "response, and the relative errors E_mag (Eq. 2) and E_pha (Eq. 3) of Fig. 2."
        )
        self.summary = gui.add_html(model_summary_html({}))
        empty = fig2_specs({})
        self.mag = gui.add_uplot(**empty["mag"].kwargs(), aspect=1.9)
        self.phase = gui.add_uplot(**empty["phase"].kwargs(), aspect=1.9)
        self.fig2_note = gui.add_html(fig2_note_html(None))
        self.e_mag = gui.add_uplot(**empty["mag"].kwargs(), aspect=2.2, visible=False)
        self.e_pha = gui.add_uplot(**empty["phase"].kwargs(), aspect=2.2, visible=False)
        self.status = gui.add_markdown("")
        self.progress = gui.add_html(progress_html(None))
        self.cancel_btn = gui.add_button(
            "Cancel fit",
            disabled=True,
            hint="Stop the running fit (DELETE /model/jobs/{id}); the active model stays.",
        )
        self.cancel_btn.on_click(lambda e: self._cancel.set())
        self.notes = gui.add_html(notes_html(None))
        self.example_btn = gui.add_button(
            "Try the example FRF",
            hint="Fit the packaged CubeSpec fine-steering-mirror FRF (afmcore/data, CC BY 4.0) "
            "in one click, the order chosen from the data unless 'Choose the order' is "
            "unticked (POST /model/fit/jobs); it does "
            "not become active unless 'Make active' is ticked.",
        )
        self.example_btn.on_click(lambda e: self.app.pool.submit(self._example, client_id(e)))

        with gui.add_folder("Fit a measured FRF (CSV)"):
            self.upload = gui.add_upload_button(
                "Upload FRF CSV",
                icon=None,
                mime_type=".csv,text/csv,text/plain",
                hint="A measured frequency response: columns freq_hz and the response "
                "(re/im or mag/phase), as afmtune fit reads it.",
            )
            self.auto_order = gui.add_checkbox("Choose the order", True, hint=AUTO_HINT)
            # bounds, defaults and the paper's orders arrive with GET /limits
            self.n_poles = gui.add_number("Poles (count)", 1, step=1, hint=POLES_HINT)
            self.n_zeros = gui.add_number("Zeros (count)", 0, step=1, hint=ZEROS_HINT)
            self._show_counts_in_use()
            self.fmin = _fit_band_edge(gui, "Fit f_min (Hz)", 0.01, FMIN_HINT)
            self.fmax = _fit_band_edge(gui, "Fit f_max (Hz)", 1.0, FMAX_HINT)
            self.activate = gui.add_checkbox(
                "Make active",
                False,
                hint="Make the fitted model the active one (the server refuses it with 409 if "
                "the active controller would be unsafe on it).",
            )
            self.flip = gui.add_checkbox(
                "Flip sensor sign",
                False,
                hint="The sensor reads inverted (the FRF's low-frequency phase is ≈ 180°, its "
                "gain negative): the fitted (or identified) model gets sensor_sign −1, so the "
                "loop sees −G.",
            )
            self.fit_btn = gui.add_button(
                "Fit", hint="Fit the uploaded CSV (POST /model/fit/jobs: progress, Cancel)."
            )
            self.flip_btn = gui.add_button(
                "Flip sign and fit again",
                visible=False,
                hint="The fitted gain is negative: fit again with the sensor sign flipped.",
            )
        with gui.add_folder("Identify from the live scanner", expand_by_default=False):
            self.id_method = gui.add_dropdown(
                "Excitation",
                ("multisine", "swept_sine"),
                hint="Test signal applied to the scanner drive (the scan must be stopped).",
            )
            self.id_fmin = gui.add_number(
                "f_min (Hz)", 1.0, step=0.1, hint="Lowest excited frequency (Hz)."
            )
            self.id_fmax = gui.add_number(
                "f_max (Hz)", 1.0, step=1.0, hint="Highest excited frequency (Hz)."
            )
            self.id_amp = gui.add_number(
                "Amplitude (V)", 0.1, step=0.01, hint="Peak excitation (V)."
            )
            self.id_dur = gui.add_number("Duration (s)", 0.1, step=0.05, hint="Record length (s).")
            self.id_btn = gui.add_button(
                "Identify from the live scanner",
                hint="Measure the FRF on the live scanner and fit it with the order above, or "
                "the chosen one (POST /model/identify/jobs).",
            )
        self.activate_btn = gui.add_button(
            "Make the last fit active",
            disabled=True,
            hint="Activate the model of the last fit or identification.",
        )
        reset_btn = gui.add_button(
            "Back to the paper's model (Eq. 1)",
            hint="POST /model/reset: the published G_x̂ (409 if the controller is unsafe on it).",
        )
        reset_btn.on_click(lambda e: self.app.pool.submit(self._reset, client_id(e)))

        @self.auto_order.on_update
        def _(event) -> None:
            self._show_counts_in_use()

        @self.upload.on_upload
        def _(event) -> None:
            f = self.upload.value
            self._upload = (f.name, f.content)
            self.status.content = (
                f"Uploaded **{fmt.esc(f.name)}** ({len(f.content)} bytes). Press *Fit*."
            )

        @self.fit_btn.on_click
        def _(event) -> None:
            self.app.pool.submit(self._fit, client_id(event))

        @self.id_btn.on_click
        def _(event) -> None:
            self.app.pool.submit(self._identify, client_id(event))

        @self.flip_btn.on_click
        def _(event) -> None:
            self.flip.value = True
            self.app.pool.submit(self._fit, client_id(event))

        @self.activate_btn.on_click
        def _(event) -> None:
            self.app.pool.submit(self._activate_last, client_id(event))

    # --- actions (worker threads) ---------------------------------------------------------

    def _example(self, cid) -> None:
        self._upload = example_frf()
        with self.server.atomic():  # the order: chosen unless "Choose the order" is unticked
            self.fmin.value = self.fmax.value = 0.0
        self._fit(cid)

    def _follow(self, what: str, start, cid) -> dict | None:
        """Start a fit job (``start()``: its 202 status), follow it with the progress box and
        the Cancel button; the job's result (the fit body), or None after reporting why not."""
        self._cancel.clear()
        try:
            st = start()
        except ApiError as exc:
            msg = with_hints(exc.message, exc)
            self.status.content = f"**{what} failed ({exc.status}):** {fmt.esc(msg)}"
            self.app.notify(f"{what} failed", msg, color="red", client_id=cid)
            return None
        except Exception as exc:  # noqa: BLE001 - reported in the panel
            self.status.content = f"**{what} failed:** {fmt.esc(exc)}"
            return None
        self._job = st.get("job")
        self.progress.content = progress_html(st)
        self.cancel_btn.disabled = False

        def show(status: dict) -> None:
            self.progress.content = progress_html(status)

        try:
            st = run_job(FitApi(self.api), st, show, self._cancel.is_set)
        except Exception as exc:  # noqa: BLE001 - reported in the panel
            self.status.content = f"**{what} failed:** {fmt.esc(exc)}"
            return None
        finally:
            self.cancel_btn.disabled = True
            self._job = None
        self.progress.content = progress_html(st)
        if st.get("state") == "done":
            return st.get("result")
        if st.get("state") == "cancelled":
            self.status.content = f"{what} cancelled; the active model is unchanged."
            return None
        msg = str(st.get("error") or st.get("state"))
        res = st.get("result")
        if isinstance(res, dict) and res.get("reasons"):  # the gate refused the activation
            msg = with_hints(str(res.get("detail") or msg), ApiError(409, res))
            self.status.content = f"**{what} failed (409):** {fmt.esc(msg)}"
        else:
            self.status.content = f"**{what} failed:** {fmt.esc(msg)}"
        self.app.notify(f"{what} failed", msg, color="red", client_id=cid)
        return None

    def _fit(self, cid) -> None:
        if self._upload is None:
            self.app.notify("No file", "Upload an FRF CSV first.", color="yellow", client_id=cid)
            return
        name, content = self._upload
        form = fit_settings(
            bool(self.auto_order.value),
            self.n_poles.value,
            self.n_zeros.value,
            self.fmin.value,
            self.fmax.value,
            self.activate.value,
        )
        self.status.content = f"Fitting {fmt.esc(name)}…"
        form["sensor_sign"] = "-1" if self.flip.value else "1"
        out = self._follow("Fit", lambda: FitApi(self.api).start_fit(content, name, form), cid)
        if out is not None:
            self._show_fit(out, "Fit")

    def _identify(self, cid) -> None:
        self.status.content = "Identifying on the live scanner…"
        auto = bool(self.auto_order.value)
        params = dict(
            method=self.id_method.value,
            fmin_hz=float(self.id_fmin.value),
            fmax_hz=float(self.id_fmax.value),
            amplitude_v=float(self.id_amp.value),
            duration_s=float(self.id_dur.value),
            n_poles=None if auto else int(self.n_poles.value),
            n_zeros=None if auto else int(self.n_zeros.value),
            activate=bool(self.activate.value),
            sensor_sign=-1 if self.flip.value else 1,
        )
        out = self._follow("Identification", lambda: FitApi(self.api).start_identify(**params), cid)
        if out is not None:
            self._show_fit(out, "Identification")

    def _show_fit(self, out: dict, what: str) -> None:
        self._last_fit = out
        fit = out.get("fit") or {}
        summary = {"profile": out.get("model") or {}, "source": what.lower(), "fit": fit,
                   "source_text": fit.get("origin")}  # fmt: skip
        heading = "Active model" if out.get("activated") else "Last fit (NOT active)"
        self._draw_specs(fig2_specs(fig2_from_fit(out)), model_summary_html(summary, heading))
        n = len((out.get("frf") or {}).get("freq_hz") or [])
        self.fig2_note.content = fig2_note_html(
            {"freq_hz": [0] * n, "given": n, "band_hz": fit.get("band_hz"),
             "note": f"{n} measured points of this fit", "source_text": fit.get("origin", "")}
        )  # fmt: skip
        self.notes.content = notes_html(fit)
        self.activate_btn.disabled = bool(out.get("activated"))
        e90 = fit.get("e_mag_p90")
        pts = (fit.get("points") or {}).get("note")
        order = (fit.get("order") or {}).get("chosen_by")
        stats = f" E_mag: median {fmt.num(fit.get('e_mag_median'), '.3g')}, 90 % {fmt.num(e90, '.3g')}, max {fmt.num(fit.get('e_mag_max'), '.3g')}."
        sign = (out.get("model") or {}).get("sensor_sign", 1)
        dc = out.get("measured_dc_gain")
        negative = isinstance(dc, int | float) and dc < 0 and sign == 1
        self.flip_btn.visible = negative
        polarity = ""
        if negative:
            polarity = (
                f" **The fitted gain is negative** (DC {fmt.num(dc, '.4g')} V/V): the sensor "
                "reads inverted. Press *Flip sign and fit again*."
            )
        elif sign == -1:
            polarity = " Sensor sign flipped (−1): the loop sees −G."
        stored = f" Stored as model #{out['model_id']}." if out.get("model_id") else ""
        self.status.content = (
            f"{what} done ({fit.get('n_poles', '?')} poles, {fit.get('n_zeros', '?')} zeros"
            + (", order chosen" if order == "order_selection" else "")
            + ")."
            + stats
            + (f" {fmt.esc(pts[0].upper() + pts[1:])}." if pts else "")
            + polarity
            + stored
            + (
                " Now the **active** model."
                if out.get("activated")
                else " Not active: press *Make the last fit active*."
            )
        )
        try:
            self.app.autotune.refresh_plants()
        except Exception:  # noqa: BLE001 - the Auto-tune list catches up on its own
            pass

    def _activate_last(self, cid) -> None:
        if not self._last_fit:
            return
        profile = self._last_fit.get("model") or {}
        model_id = self._last_fit.get("model_id")
        try:  # the stored model keeps how it came (fit of FILE, identification, …)
            if model_id:
                self.api.call("POST", f"/model/stored/{int(model_id)}/activate")
            else:
                self.api.activate_model(profile)
        except ApiError as exc:
            msg = with_hints(exc.message, exc)
            self.app.notify("Not activated", msg, color="red", client_id=cid)
            self.status.content = f"**Not activated ({exc.status}):** {fmt.esc(msg)}"
            return
        self.status.content = "The fitted model is now active."
        self.app.refresh_model()

    def _reset(self, cid) -> None:
        try:
            self.api.reset_model()
        except ApiError as exc:
            msg = with_hints(exc.message, exc)
            self.app.notify(f"Not reset ({exc.status})", msg, color="red", client_id=cid)
            return
        self.status.content = "The paper's model (Eq. 1) is active again."

    # --- drawing ----------------------------------------------------------------------------

    def _draw(self, model: dict) -> None:
        """The active model (``GET /model``) over the measured points it was fitted to
        (``GET /model/frf``), the fit band shaded; the model alone, and why, without them."""
        try:
            measured = self.api.call("GET", "/model/frf")
        except Exception as exc:  # noqa: BLE001 - the model is still worth showing
            self._draw_specs(fig2_specs(fig2_from_model(model)), model_summary_html(model))
            self.fig2_note.content = fig2_note_html(None, str(exc))
            return
        with self._draw_lock:
            if measured.get("version") != model.get("version"):
                return  # a newer model came meanwhile: its own event draws it
            self._draw_specs(
                fig2_specs(fig2_from_measured(model, measured)), model_summary_html(model)
            )
            self.fig2_note.content = fig2_note_html(measured)

    def _draw_specs(self, specs: dict, summary: str) -> None:
        # one atomic update: a chart whose series change (the measured points and the fit
        # band come or go) must get its new series and its new data together, or the
        # browser builds it from new series over old data (a nonsense log axis)
        with self.server.atomic():
            self.summary.content = summary
            apply_spec(self.mag, specs["mag"])
            apply_spec(self.phase, specs["phase"])
            has_err = "e_mag" in specs
            if has_err:
                apply_spec(self.e_mag, specs["e_mag"])
                apply_spec(self.e_pha, specs["e_pha"])
            self.e_mag.visible = has_err
            self.e_pha.visible = has_err

    def _show_counts_in_use(self) -> None:
        """The pole and zero counts can be edited only when they are used: while "Choose
        the order" is ticked the fit and the identification choose the order and ignore
        the counts (a user typed 4/2, pressed Fit and got order selection)."""
        chosen = bool(self.auto_order.value)
        with self.server.atomic():
            self.n_poles.disabled = self.n_zeros.disabled = chosen

    def apply_limits(self, limits: Limits) -> None:
        """Bounds and defaults of the identify/fit inputs and the paper's model order."""
        with self.server.atomic():
            for h, key in (
                (self.n_poles, "n_poles"),
                (self.n_zeros, "n_zeros"),
                (self.id_fmin, "fmin_hz"),
                (self.id_fmax, "fmax_hz"),
                (self.id_amp, "amplitude_v"),
                (self.id_dur, "duration_s"),
            ):
                spec = limits.field("identify", key)
                apply_bounds(h, spec.get("min"), spec.get("max"))
                if isinstance(spec.get("default"), int | float):
                    h.value = spec["default"]
            self.n_poles.hint = paper_hint(POLES_HINT, limits.paper("model_n_poles"))
            self.n_zeros.hint = paper_hint(ZEROS_HINT, limits.paper("model_n_zeros"))
            # no server default (the order is chosen): the counts start at the paper's
            for h, name in ((self.n_poles, "n_poles"), (self.n_zeros, "n_zeros")):
                if "default" not in limits.field("identify", name):
                    v = limits.paper(f"model_{name}")
                    if isinstance(v, int | float):
                        h.value = v

    def on_event(self, kind: str, payload) -> None:
        if kind == "limits":
            self.apply_limits(payload)
        elif kind == "model" and isinstance(payload, dict):
            fit = self._last_fit or {}
            if fit and (payload.get("profile") or {}).get("g_sensor") == (
                fit.get("model") or {}
            ).get("g_sensor"):
                self.activate_btn.disabled = True  # the last fit is the active model
            self.app.pool.submit(self._draw, payload)
