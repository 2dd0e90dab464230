"""Feedforward: the optimal-inverse cutoff and the R/Q weights (Eqs. 8–9); x_d, x_opt and
u_ff over one scan period."""

from __future__ import annotations

import time

import numpy as np

from frontend import fmt
from frontend.client import ApiError
from frontend.coalesce import Coalescer
from frontend.panels.base import Panel, client_id, user_event
from frontend.plots import apply_spec, feedforward_spec

INV_FIELDS = (
    (
        "transition_hz",
        "Transition (Hz)",
        "Width of a raised-cosine blend of the weights around the cutoff, in Hz; 0 = the paper's hard switch.",
        0.0,
        1e5,
        1.0,
        0.0,
    ),
    (
        "r_low",
        "R below (–)",
        "Input-energy weight R(ω) below the cutoff (Eq. 8, dimensionless). Paper: 0 (invert exactly).",
        0.0,
        1e6,
        0.01,
        0.0,
    ),
    (
        "q_low",
        "Q below (–)",
        "Tracking-error weight Q(ω) below the cutoff (Eq. 8, dimensionless). Paper: 1.",
        0.0,
        1e6,
        0.01,
        1.0,
    ),
    (
        "r_high",
        "R above (–)",
        "Input-energy weight R(ω) above the cutoff (dimensionless). Paper: 1 (do not invert).",
        0.0,
        1e6,
        0.01,
        1.0,
    ),
    (
        "q_high",
        "Q above (–)",
        "Tracking-error weight Q(ω) above the cutoff (dimensionless). Paper: 0.",
        0.0,
        1e6,
        0.01,
        0.0,
    ),
)


def local_preview(model: dict, inversion: dict, scan: dict, n: int = 2048) -> dict:
    """x_d, x_opt and u_opt over one period from the model the API reported.

    Used only when the server offers no feedforward preview: it evaluates Eqs. 9–10 on one
    period (two FFTs of ``n`` points), nothing is simulated.
    """
    from afmcore.inversion import InversionWeights, optimal_inverse
    from afmcore.models import ScannerProfile
    from afmcore.trajectory import triangle_wave

    profile = ScannerProfile.from_dict(model["profile"])
    rate = float(scan.get("scan_rate_hz", 30.0))
    size = float(scan.get("scan_size_um", 2.4))
    weights = InversionWeights(**{k: float(v) for k, v in inversion.items()})
    fs = n * rate
    res = optimal_inverse(
        triangle_wave(n, size),
        fs,
        profile.g_position,
        weights,
        reference_scale=profile.reference_scale,
    )
    return {
        "t_s": (np.arange(n) / fs).tolist(),
        "x_d_um": res.x_d_um.tolist(),
        "x_opt_um": res.x_opt_um.tolist(),
        "u_ff_v": res.u_opt_v.tolist(),
        "source": "dashboard (Eqs. 9–10 on the active model)",
    }


class FeedforwardPanel(Panel):
    title = "Feedforward"

    def __init__(self, app) -> None:
        super().__init__(app)
        self.fields: dict[str, object] = {}
        self._server_has_preview: bool | None = None
        self._key = None
        self._preview = Coalescer(self._fetch_preview, executor=app.pool, name="ff-preview")

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "Optimal inversion (Eqs. 8–10): below the cutoff the model is inverted "
            "(R = 0, Q = 1), above it not (R = 1, Q = 0), which smooths the triangle into "
            "x_opt and keeps u_ff free of high-frequency content. Used in mode *feedback + "
            "inversion*; the server refuses a u_ff beyond the amplifier range."
        )
        self.cutoff = gui.add_slider(
            "Cutoff (Hz)",
            min=50.0,
            max=5000.0,
            step=10.0,
            initial_value=650.0,
            marks=((486, "486"), (650, "650"), (2000, "2k"), (5000, "5k")),
            hint="Inversion cutoff frequency in Hz: R, Q switch from the 'below' to the "
            "'above' values here. Paper: 650 Hz (the resonance is at 486 Hz).",
        )

        @self.cutoff.on_update
        def _(event) -> None:
            if user_event(event):
                self.app.controller.propose(
                    {"inversion": {"cutoff_hz": float(self.cutoff.value)}}, client_id(event)
                )

        for key, label, hint, lo, hi, step, init in INV_FIELDS:
            h = gui.add_number(label, init, min=lo, max=hi, step=step, hint=hint)
            self.fields[key] = h

            def cb(event, key=key, h=h) -> None:
                if user_event(event):
                    self.app.controller.propose(
                        {"inversion": {key: float(h.value)}}, client_id(event)
                    )

            h.on_update(cb)
        self.drive = gui.add_html("")
        self.source = gui.add_markdown("")
        empty = feedforward_spec({"x_d_um": [0, 0], "x_opt_um": [0, 0], "u_ff_v": [0, 0]})
        self.pos_plot = gui.add_uplot(**empty["position"].kwargs(), aspect=2.0)
        self.u_plot = gui.add_uplot(**empty["u_ff"].kwargs(), aspect=2.0)

    # --- updates ------------------------------------------------------------------------

    def on_controller(self, ev) -> None:
        inv = (ev.controller or {}).get("inversion") or {}
        if ev.source != "local":
            if "cutoff_hz" in inv:
                try:
                    self.cutoff.value = float(min(5000.0, max(50.0, inv["cutoff_hz"])))
                except Exception:
                    pass
            for k, h in self.fields.items():
                if k in inv:
                    try:
                        h.value = float(inv[k])
                    except Exception:
                        pass
        drive = ((ev.analysis or {}).get("safety") or {}).get("drive") or {}
        if drive:
            peak = drive.get("peak_u_ff_v")
            total = drive.get("peak_u_v")
            lim = drive.get("limit_v")
            over = isinstance(peak, int | float) and isinstance(lim, int | float) and peak > lim
            color = "#b00020" if over else "#2b8a3e"
            self.drive.content = (
                f"<div id='afm-drive' style='font-size:0.85em'>Peak u_ff: <b style='color:{color}'>"
                f"{fmt.num(peak, '.3g')} V</b> · peak total drive: <b>{fmt.num(total, '.3g')} V</b>"
                f" · amplifier limit: ±{fmt.num(lim, '.3g')} V "
                f"(mode {fmt.esc(drive.get('mode', '?'))}, {fmt.num(drive.get('scan_rate_hz'), 'g')} Hz)</div>"
            )
        self.request_preview()

    def on_event(self, kind: str, payload) -> None:
        if kind in ("model", "scan_settings"):
            self.request_preview()

    def request_preview(self) -> None:
        ctrl = self.app.controller.snapshot() or {}
        inv = ctrl.get("inversion")
        scan = self.app.scan_settings
        model = self.app.model
        if not inv or not scan or not model:
            return
        key = (
            tuple(sorted(inv.items())),
            scan.get("scan_rate_hz"),
            scan.get("scan_size_um"),
            model.get("version"),
            (model.get("profile") or {}).get("name"),
        )
        if key == self._key:
            return
        self._key = key
        self._preview.submit((inv, scan, model))

    def _fetch_preview(self, value) -> None:
        inv, scan, model = value
        t0 = time.monotonic()
        data = None
        if self._server_has_preview is not False:
            try:
                data = self.api.get_feedforward(
                    {
                        "scan_rate_hz": scan.get("scan_rate_hz"),
                        "scan_size_um": scan.get("scan_size_um"),
                        **{k: v for k, v in inv.items()},
                    }
                )
                self._server_has_preview = True
            except ApiError as exc:
                if exc.status in (404, 405):
                    self._server_has_preview = False
                else:
                    self.source.content = f"Preview refused ({exc.status}): {fmt.esc(exc.message)}"
                    return
        if data is None:
            try:
                data = local_preview(model, inv, scan)
            except Exception as exc:
                self.source.content = f"No preview: {fmt.esc(exc)}"
                return
        specs = feedforward_spec(data)
        with self.server.atomic():
            if "position" in specs:
                apply_spec(self.pos_plot, specs["position"])
            if "u_ff" in specs:
                apply_spec(self.u_plot, specs["u_ff"])
            self.source.content = (
                f"One period at {fmt.num(scan.get('scan_rate_hz'), 'g')} Hz, "
                f"{fmt.num(scan.get('scan_size_um'), 'g')} µm; cutoff "
                f"{fmt.num(inv.get('cutoff_hz'), 'g')} Hz. Source: "
                f"{fmt.esc(data.get('source', 'server'))}."
            )
        self.app.log_timing("ff-preview", time.monotonic() - t0)
