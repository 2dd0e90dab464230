"""Z axis (issue 21): the imaging mode (constant height / constant force), the z loop's
gains, set point, notch and feedforward; its Bode and margins readout, previewed as a
field moves (``POST /analysis/z``) and checked by the gate when applied; the per-line
height and deflection-error traces and the force readout of a constant-force scan; and
the height (topography) and error images of the last frame side by side; the z plant's
identification and the z auto-tune with its certificate (:mod:`frontend.panels.ztune`).

A z design is applied as the controller's ``z`` section (``PUT /controller`` through
:class:`frontend.state.ControllerSync`, so the one controller the dashboard holds stays
whole). A refusal (409/422 naming a ``z.`` field) puts the fields back to the active z
design and leaves the refusal standing next to them until the next z edit.
"""

from __future__ import annotations

import contextvars
import copy
import json
import math
import threading

import numpy as np

from afmcore.colormap import value_range
from frontend import fmt
from frontend.client import ApiError
from frontend.client_extra import image_meta
from frontend.client_z import ZApi
from frontend.coalesce import Coalescer
from frontend.limits import Limits, apply_bounds, decade_marks
from frontend.panels.base import Panel, client_id, user_event
from frontend.panels.ztune import ZTuneBox
from frontend.plots import apply_spec
from frontend.render import render_frame, side_by_side
from frontend.viser_ext import set_slider_marks
from frontend.zview import (
    FEEDFORWARD_LABELS,
    IMAGING_LABELS,
    Z_FIELDS,
    bounds,
    check_z_value,
    force_html,
    margins_html,
    z_bode_specs,
    z_limits,
    z_refusal,
    z_refusal_html,
    z_trace_specs,
)

IMAGING_BY_LABEL = {v: k for k, v in IMAGING_LABELS.items()}
FEEDFORWARD_BY_LABEL = {v: k for k, v in FEEDFORWARD_LABELS.items()}
#: the K_I slider applies once the hand rests this long (s); it previews at once
SLIDER_SETTLE_S = 0.35
TRACE_HZ = 8.0  # trace and force readout refresh cap
#: decades the K_I slider spans below its maximum when the server's minimum is 0
KI_DECADES = 5.0
KI_SLIDER = "z K_I (log₁₀)"
IMAGE_TARGET_PX = 230  # the long side of each of the two images


def ki_log_range(spec: dict | None) -> tuple[float, float] | None:
    """The K_I slider's range in log₁₀ units from the server's K_I bounds: [log lo, log hi],
    or :data:`KI_DECADES` below the maximum when the minimum is 0 (the number field still
    reaches 0); None without a positive maximum."""
    lo, hi = bounds(spec)
    if hi is None or hi <= 0:
        return None
    top = math.log10(hi)
    bottom = math.log10(lo) if lo is not None and 0 < lo < hi else top - KI_DECADES
    return bottom, top


class ZAxisPanel(Panel):
    title = "Z axis"

    def __init__(self, app) -> None:
        super().__init__(app)
        self.zapi = ZApi(app.api)
        self._images_c = self.coalesced(self.load_images, "z-images")
        self._specs: dict[str, dict] = {}
        self._ki_log: tuple[float, float] | None = None
        self._active_z: dict | None = None
        self._analysis: dict | None = None  # GET /analysis/z of the active design
        self._analysis_key: str | None = None
        self._preview: dict | None = None  # POST /analysis/z of the candidate
        self._preview_z: dict | None = None
        self._asked: dict | None = None  # the z design sent, until the gate answers
        self.refusal: dict | None = None  # the standing refusal (zview.z_refusal)
        self._invalid: str | None = None
        self._imaging: str | None = None
        self._seq = 0
        self._lock = threading.RLock()
        self._slider_timer: threading.Timer | None = None
        self._drawn_version = -1
        self._last_draw = 0.0
        self._images_dirty = False
        self._images: tuple | None = None  # (rgb, caption) to push when shown
        self._preview_c = Coalescer(self._fetch_preview, executor=app.pool, name="z-preview")
        self._active_c = Coalescer(self._fetch_active, executor=app.pool, name="z-analysis")
        self.ztune = ZTuneBox(self)

    # --- GUI ------------------------------------------------------------------------------

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "**Constant force**: a z loop (PI/PID on the deflection error, optional notch on "
            "the z resonance) holds the cantilever's deflection at the set point; the height "
            "image is the z position, the error image the deflection error. The gate checks "
            "a z design's margins as it checks x."
        )
        self.imaging = gui.add_dropdown(
            "Imaging",
            tuple(IMAGING_LABELS.values()),
            initial_value=IMAGING_LABELS["constant_height"],
            hint="Constant height (the paper's: z fixed, the image is the deflection) or "
            "constant force (the z loop tracks the surface). PATCH /scan {imaging}; a scanner "
            "without a z axis refuses constant force.",
        )
        self.imaging_note = gui.add_html("<div id='afm-z-imaging' data-imaging=''></div>")
        start = gui.add_button("Start z scan", color="green", hint="POST /scan/start.")
        stop = gui.add_button("Stop z scan", color="red", hint="POST /scan/stop.")
        with gui.add_folder("Z loop"):
            self.ki_slider = gui.add_slider(
                KI_SLIDER,
                min=0.0,
                max=6.0,
                step=0.01,
                initial_value=3.5,
                hint="The z loop's integral gain K_I on a log scale (log₁₀ of V/V/s). Moving "
                "it previews the margins at once; the gain is applied when the hand rests.",
            )
            self.fields = {}
            for f in Z_FIELDS:
                self._number(f)
            self.notch = gui.add_checkbox(
                "z notch on", True, hint="Cascade the notch on the z resonance (on/off)."
            )
            self.feedforward = gui.add_dropdown(
                "z feedforward",
                tuple(FEEDFORWARD_LABELS.values()),
                initial_value=FEEDFORWARD_LABELS["none"],
                hint="Feedforward in z: cancel the x→z coupling by inversion, the previous "
                "line's height, both, or feedback alone.",
            )
            self.invalid = gui.add_html("", visible=False)
            self.refusal_box = gui.add_html(z_refusal_html(None))
        self.ztune.build(gui)  # Identify z, Tune z → the certificate, Apply (issue 21, 3–4)
        gui.add_markdown("**z loop margins** (the gate's policy in brackets)")
        self.margins = gui.add_html(margins_html(None))
        empty = z_bode_specs(None)
        self.mag_plot = gui.add_uplot(**empty["mag"].kwargs(), aspect=2.6)
        self.phase_plot = gui.add_uplot(**empty["phase"].kwargs(), aspect=2.6)
        gui.add_markdown("**Per line** (constant force)")
        self.force = gui.add_html(force_html(None))
        traces = z_trace_specs(None, None)
        self.height_plot = gui.add_uplot(**traces["height"].kwargs(), aspect=2.6)
        self.error_plot = gui.add_uplot(**traces["error"].kwargs(), aspect=2.6)
        gui.add_markdown("**Height and error images** (last constant-force frame)")
        blank = np.full((8, 16, 3), 255, np.uint8)
        self.images = gui.add_image(blank, label="Height | error", format="png")
        self.images_note = gui.add_html(
            "<div id='afm-z-images' data-run='' data-channels='' style='font-size:0.8em'>No constant-force frame yet.</div>"
        )
        refresh = gui.add_button(
            "Reload z images", hint="GET /image?channel=topography and ?channel=error."
        )

        self.imaging.on_update(self._on_imaging)
        start.on_click(lambda e: self.app.pool.submit(self._start_stop, True, client_id(e)))
        stop.on_click(lambda e: self.app.pool.submit(self._start_stop, False, client_id(e)))
        refresh.on_click(lambda e: self._images_c.submit(None))

        @self.ki_slider.on_update
        def _(event) -> None:
            if not user_event(event):
                return
            ki = float(f"{10 ** float(self.ki_slider.value):.4g}")
            self.fields["ki"].value = ki
            self._edit({"ki": ki}, client_id(event), apply=False)
            if self._slider_timer is not None:
                self._slider_timer.cancel()
            # the timer's thread runs in this callback's context: the change goes out as
            # the browser's user (frontend.acting)
            ctx = contextvars.copy_context()
            self._slider_timer = threading.Timer(
                SLIDER_SETTLE_S, ctx.run, args=(self._edit, {"ki": ki}, client_id(event))
            )
            self._slider_timer.daemon = True
            self._slider_timer.start()

        @self.notch.on_update
        def _(event) -> None:
            if user_event(event):
                self._edit({"notch_enabled": bool(self.notch.value)}, client_id(event))

        @self.feedforward.on_update
        def _(event) -> None:
            mode = FEEDFORWARD_BY_LABEL.get(self.feedforward.value)
            if user_event(event) and mode is not None:
                self._edit({"feedforward": mode}, client_id(event))

    def _number(self, f) -> None:
        h = self.gui.add_number(f.label, 0.0, step=f.step, hint=f.hint)
        self.fields[f.key] = h

        @h.on_update
        def _(event, f=f, h=h) -> None:
            if not user_event(event):
                return
            v, why = check_z_value(f.key, h.value, self._specs.get(f.key))
            if v is None:
                active = (self._active_z or {}).get(f.key)
                self._show_invalid(
                    f"{why}. Not sent; the scanner keeps {f.label} = {fmt.num(active, '.6g')}."
                )
                return
            if f.key == "ki":
                self._ki_to_slider(v)
            self._edit({f.key: v}, client_id(event))

    def _ki_to_slider(self, ki: float) -> None:
        lo, hi = self._ki_log or (float(self.ki_slider.min), float(self.ki_slider.max))
        if ki > 0:
            self.ki_slider.value = round(min(hi, max(lo, math.log10(ki))), 2)
        else:
            self.ki_slider.value = lo

    def _show_invalid(self, why: str | None) -> None:
        self._invalid = why
        with self.server.atomic():
            if why:
                self.invalid.content = (
                    "<div id='afm-z-invalid' style='color:#b00020;border:2px solid #b00020;"
                    "border-radius:4px;padding:4px 6px;font-size:0.8em;font-weight:600'>"
                    f"⚠ INVALID INPUT — NOT SENT<br>{fmt.esc(why)}</div>"
                )
            self.invalid.visible = bool(why)

    # --- edits ------------------------------------------------------------------------------

    def _candidate(self, change: dict) -> dict | None:
        """The z design the controls would make: the one they hold (the active one with
        the edits still on their way) with ``change``."""
        shown = (self.app.controller.snapshot() or {}).get("z")
        base = shown if isinstance(shown, dict) else self._active_z
        if not isinstance(base, dict):
            return None
        return {**copy.deepcopy(base), **change}

    def _edit(self, change: dict, cid: int | None, apply: bool = True) -> None:
        """A z field changed in the browser: preview the candidate (POST /analysis/z) and,
        with ``apply``, send it through the gate (PUT /controller, coalesced)."""
        cand = self._candidate(change)
        if cand is None:
            return
        with self._lock:
            if self.refusal is not None or self._invalid is not None:
                self.refusal = None
                self._invalid = None
                self._show_invalid(None)
                self.refusal_box.content = z_refusal_html(None)
            self._preview_z = cand
        self._preview_c.submit(cand)
        if apply:
            with self._lock:
                self._asked = cand
            self.app.controller.propose({"z": change}, cid)

    def _fetch_preview(self, cand: dict) -> None:
        try:
            out = self.zapi.preview(cand)
        except ApiError as exc:
            out = {"verdict": "refused", "reasons": [{"message": exc.message}]}
        except Exception:  # the API is down: the connection line says so
            return
        with self._lock:
            if self._preview_z != cand:
                return  # a newer candidate is on its way, or this one is active now
            self._preview = out
        self._render()

    def _fetch_active(self, _key) -> None:
        try:
            a = self.zapi.analysis()
        except Exception:
            return
        with self._lock:
            self._analysis = a
        self._render()

    def _on_imaging(self, event) -> None:
        if not user_event(event):
            return
        mode = IMAGING_BY_LABEL.get(self.imaging.value)
        if mode is not None and mode != self._imaging:
            self.app.pool.submit(self._set_imaging, mode, client_id(event))

    def _set_imaging(self, mode: str, cid) -> None:
        try:
            out = self.zapi.set_imaging(mode)
        except ApiError as exc:
            # the dropdown shows the active mode again; the refusal stays beside it
            self._show_imaging(self._imaging, f"{IMAGING_LABELS[mode]} refused ({exc.status}): "
                               f"{exc.message}")  # fmt: skip
            return
        except Exception as exc:
            self._show_imaging(self._imaging, f"not changed: {exc}")
            return
        self._show_imaging((out or {}).get("imaging", mode), None)

    def _show_imaging(self, mode: str | None, note: str | None) -> None:
        if mode != self._imaging and mode is not None:
            # whether the gate checks the z loop depends on the mode (``applies``)
            self._active_c.submit(("imaging", mode))
            with self._lock:
                cand = self._preview_z
            if cand is not None:
                self._preview_c.submit(cand)
        self._imaging = mode
        label = IMAGING_LABELS.get(mode or "")
        with self.server.atomic():
            if label is not None and self.imaging.value != label:
                self.imaging.value = label
            text = f"<b style='color:#b00020'>{fmt.esc(note)}</b>" if note else ""
            self.imaging_note.content = (
                f"<div id='afm-z-imaging' data-imaging='{fmt.esc(mode or '')}' "
                f"data-refused='{int(bool(note))}' style='font-size:0.8em'>{text}</div>"
            )
        self._drawn_version = -1  # the force readout's wording follows the mode

    def _start_stop(self, start: bool, cid) -> None:
        call = self.api.start_scan if start else self.api.stop_scan
        self.attempt(call, "Scan start failed" if start else "Scan stop failed", client_id=cid)

    # --- the server's state -----------------------------------------------------------------

    def on_event(self, kind: str, payload) -> None:
        if kind == "limits":
            self.apply_limits(payload)
        elif kind == "initial":
            self._active_c.submit("initial")
            self._images_c.submit(None)
        elif kind in ("scan", "scan_settings") and isinstance(payload, dict):
            mode = payload.get("imaging")
            if mode in IMAGING_LABELS and mode != self._imaging:
                self._show_imaging(mode, None)
        elif kind == "frame":
            if self.shown:
                self._images_c.submit(None)
            else:
                self._images_dirty = True  # loaded when the section is shown

    def apply_limits(self, limits: Limits) -> None:
        """Bounds and defaults of the z fields from GET /limits' ``z`` block."""
        specs = z_limits(limits.doc)
        self._specs = specs
        with self.server.atomic():
            for f in Z_FIELDS:
                spec = specs.get(f.key) or {}
                apply_bounds(self.fields[f.key], *bounds(spec))
                if spec.get("description"):
                    self.fields[f.key].hint = f"{f.hint} {spec['description']}"
                if self._active_z is None and "default" in spec:
                    try:
                        self.fields[f.key].value = float(spec["default"])
                    except (TypeError, ValueError):
                        pass
            ki_log = ki_log_range(specs.get("ki"))
            if ki_log is not None:
                self._ki_log = ki_log
                self.ki_slider.min, self.ki_slider.max = ki_log
                set_slider_marks(self.ki_slider, decade_marks(*ki_log))
            options = (specs.get("feedforward") or {}).get("options")
            if isinstance(options, list) and options:
                self.feedforward.options = tuple(FEEDFORWARD_LABELS.get(o, o) for o in options)
        if self._active_z is not None:
            self._set_controls(self._active_z)

    def _set_controls(self, z: dict | None) -> None:
        """The fields show ``z`` (the active design)."""
        if not isinstance(z, dict):
            return
        with self.server.atomic():
            for f in Z_FIELDS:
                v = z.get(f.key)
                if isinstance(v, int | float) and not isinstance(v, bool):
                    try:
                        self.fields[f.key].value = float(v)
                    except Exception:  # outside the input's bounds: leave it
                        pass
            if isinstance(z.get("ki"), int | float):
                self._ki_to_slider(float(z["ki"]))
            if isinstance(z.get("notch_enabled"), bool):
                self.notch.value = z["notch_enabled"]
            label = FEEDFORWARD_LABELS.get(z.get("feedforward"))
            if label is not None and label in self.feedforward.options:
                self.feedforward.value = label

    def on_controller(self, ev) -> None:
        """The gate answered (or the controller changed elsewhere): a refusal naming a z
        field puts the fields back to the active z design and stands next to them; a new
        active z design is analysed (GET /analysis/z) and shown."""
        self.ztune.on_controller(ev)
        active = ev.active or {}
        az = active.get("z") if isinstance(active.get("z"), dict) else None
        with self._lock:
            asked = self._asked
        if ev.source == "local" and ev.refusal is not None and asked is not None:
            r = z_refusal(ev.refusal, asked, az)
            if r is not None:
                with self._lock:
                    self.refusal = r
                    self._asked = None
                self._adopt(az)
                with self.server.atomic():  # the field's revert and the refusal: one update
                    self._set_controls(az)
                    self.refusal_box.content = z_refusal_html(r)
                self._render()
                # the controller the dashboard shows holds the active z again (the revert
                # this emits clears the Feedback section's banner: x is unchanged)
                self.app.controller.drop_fields("z", client_id=ev.client_id)
                return
        if ev.refusal is None and asked is not None and (ev.controller or {}).get("z") == asked:
            with self._lock:
                self._asked = None  # applied
        changed = self._adopt(az)
        if ev.source != "local":
            self._set_controls(az)
        if changed and ev.source == "remote" and self.refusal is not None:
            with self._lock:
                self.refusal = None  # the z design changed elsewhere: the note is stale
            self.refusal_box.content = z_refusal_html(None)

    def _adopt(self, az: dict | None) -> bool:
        """Take ``az`` as the active z design; fetch its analysis when it changed (True)."""
        if az is None:
            return False
        key = json.dumps(az, sort_keys=True)
        with self._lock:
            self._active_z = copy.deepcopy(az)
            changed = key != self._analysis_key
            self._analysis_key = key
            if changed and self._preview_z == az:
                self._preview, self._preview_z = None, None  # the candidate is now active
        if changed:
            self._active_c.submit(key)
        return changed

    def _render(self) -> None:
        with self._lock:
            self._seq += 1
            html = margins_html(
                self._analysis,
                self._preview,
                preview_z=self._preview_z,
                active_z=self._active_z,
                seq=self._seq,
            )
            specs = z_bode_specs(self._analysis, self._preview)
        with self.server.atomic():
            self.margins.content = html
            apply_spec(self.mag_plot, specs["mag"])
            apply_spec(self.phase_plot, specs["phase"])

    # --- live traces, force readout, images ------------------------------------------------

    def tick(self, now: float) -> None:
        live = self.app.live
        if self._images_dirty:
            self._images_dirty = False
            self._images_c.submit(None)
        if self._images is not None:
            rgb, note = self._images
            self._images = None
            with self.server.atomic():
                self.images.image = rgb
                self.images_note.content = note
        if live.version == self._drawn_version or now - self._last_draw < 1.0 / TRACE_HZ:
            return
        with live.lock:
            line = live.last_line
            version = live.version
        self._drawn_version = version
        self._last_draw = now
        if line is None:
            self.force.content = force_html(None, self._imaging)
            return
        z = getattr(line, "z", None)
        html = force_html(line.metrics if z is not None else None, self._imaging)
        with self.server.atomic():
            if html != self.force.content:
                self.force.content = html
            if z is not None:
                suffix = f" — {fmt.num(line.scan_rate_hz, 'g')} Hz"
                specs = z_trace_specs(z, line.line_period_s, suffix=suffix)
                apply_spec(self.height_plot, specs["height"])
                apply_spec(self.error_plot, specs["error"])

    def load_images(self) -> None:
        """The latest frame's height (topography) and error images side by side, when it
        is a constant-force frame (else the z channels are 404 and the view says so)."""
        try:
            meta = image_meta(self.api)
        except Exception:
            return
        frame = (meta or {}).get("frame") or {}
        if not frame:
            return
        size = float(frame.get("scan_size_um") or self.app.scan_settings.get("scan_size_um") or 1)
        run = frame.get("run_id")
        try:
            # both of the run the metadata names (a frame completing meanwhile is not mixed in)
            rid = int(run) if isinstance(run, int) else None
            topo = self.zapi.image("topography", run_id=rid)
            err = self.zapi.image("error", run_id=rid)
        except ApiError as exc:
            if exc.status == 404:
                self.images_note.content = (
                    f"<div id='afm-z-images' data-run='{fmt.esc(run or '')}' data-channels='' "
                    "style='font-size:0.8em'>"
                    f"The last frame (run #{fmt.esc(run)}) is not a constant-force frame: "
                    f"{fmt.esc(exc.message)}</div>"
                )
            return
        except Exception:
            return
        parts = []
        for z, title, label in (
            (topo, "height (topography)", "height (nm)"),
            (err, "deflection error", "error (nm)"),
        ):
            lo, hi = value_range(z)
            parts.append(
                render_frame(z, size, lo=lo, hi=hi, title=title, z_label=label,
                             target=IMAGE_TARGET_PX)
            )  # fmt: skip
        note = (
            f"<div id='afm-z-images' data-run='{fmt.esc(run or '')}' "
            f"data-channels='topography,error' data-shape='{topo.shape[0]}x{topo.shape[1]}' "
            "style='font-size:0.8em'>"
            f"Run #{fmt.esc(run)}: height (z position, topography) and deflection error, "
            f"{size:g} µm × {size:g} µm, each on its own colour range.</div>"
        )
        self._images = (side_by_side(parts), note)  # pushed by the next tick while shown


def _verdict(a) -> str | None:
    return a.get("verdict") if isinstance(a, dict) else None
