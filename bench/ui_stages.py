"""Where a K_C slider change's time goes in the dashboard process, stage by stage.

The dashboard benchmark (:mod:`bench.ui_latency`) measured in the page: it starts the API
(``afmtune serve --no-ui``, real time) and runs the dashboard *in this process*, its stages
wrapped in ``time.perf_counter`` spans (with the thread's CPU time: what a stage would cost
on an idle machine) — the slider callback, the coalesced PUT, the round trip of
``PUT /controller``, each panel's ``on_controller``, the readout's HTML, the Bode specs,
the flush to the browsers — then runs :func:`bench.ui_latency.run` (clicks on the K_C
slider's track, a scan at ``--rate`` Hz, ``--watchers`` more browsers on the Scan section).

Prints JSON: the page's figures (as ``ui_latency``) and per stage the calls, the median and
p95 wall time and the median CPU time (ms); and ``timeline``: each change followed from the
click to the drawn chart, in one clock (Unix ms; the page's ``performance.timeOrigin`` +
``now()`` and the dashboard's ``time.time()`` on the same machine), stage by stage at
p50/p95:

* click → slider callback: the browser sends the value, viser hands it to the callback;
* callback → write answered: the coalesced ``PUT /controller`` returns;
* write answered → Bode data queued: the analysis, the specs, ``apply_spec``;
* queued → sent: viser's send window serializes the batch holding it (first browser);
* sent → received: the websocket, viser's worker (decode, pacing) and the page's main
  thread, which takes the batch;
* received → drawn: the GUI update applied, React and uPlot, the next animation frame.

    .venv/bin/python bench/ui_stages.py [--n 30] [--rate 150] [--watchers 1]
"""

from __future__ import annotations

import argparse
import bisect
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.ui_latency import emit, run, summary  # noqa: E402
from bench.write_stages import CPU, SPANS, Sampler, _summary, _wrap  # noqa: E402
from frontend.testing import free_port, start_stack  # noqa: E402

#: (label, module, attribute path), outermost first
STAGES = [
    ("slider → ControllerSync.propose", "frontend.state", "ControllerSync.propose"),
    ("coalesced PUT + answer (_send)", "frontend.state", "ControllerSync._send"),
    ("_send > PUT /controller round trip", "frontend.client", "ApiClient.put_controller"),
    ("_send > listeners (_emit)", "frontend.state", "ControllerSync._emit"),
    ("_emit > FeedbackPanel.on_controller", "frontend.panels.feedback", "FeedbackPanel.on_controller"),
    ("_emit > ScanPanel.on_controller", "frontend.panels.scan", "ScanPanel.on_controller"),
    ("_emit > FeedforwardPanel.on_controller", "frontend.panels.feedforward", "FeedforwardPanel.on_controller"),
    ("_emit > GuidePanel.on_controller", "frontend.panels.guide", "GuidePanel.on_controller"),
    ("feedback > _render_readout", "frontend.panels.feedback", "FeedbackPanel._render_readout"),
    ("feedback > _draw_bode", "frontend.panels.feedback", "FeedbackPanel._draw_bode"),
    ("feedback > _show_invalid", "frontend.panels.feedback", "FeedbackPanel._show_invalid"),
    ("feedback > _refresh_comparison", "frontend.panels.feedback", "FeedbackPanel._refresh_comparison"),
    ("_draw_bode > fig4_specs", "frontend.panels.feedback", "fig4_specs"),
    ("_draw_bode > apply_spec", "frontend.panels.feedback", "apply_spec"),
]  # fmt: skip


def install() -> list[str]:
    import importlib

    missing = []
    for label, mod_name, attr in STAGES:
        mod = importlib.import_module(mod_name)
        owner, name = mod, attr
        if "." in attr:
            cls_name, name = attr.split(".", 1)
            owner = getattr(mod, cls_name, None)
        fn = getattr(owner, name, None) if owner is not None else None
        if fn is None:
            missing.append(label)
            continue
        setattr(owner, name, _wrap(label, fn))
    return missing


#: Unix-time stamps (ms) the dashboard side records, by stage (see :func:`install_stamps`)
STAMPS: dict[str, list[float]] = {"callback": [], "write_done": [], "queued": [], "sent": []}


def install_stamps(dash) -> None:
    """Stamp (Unix ms) every slider callback, every answered ``PUT /controller``, and each
    queueing and sending of the open-loop Bode chart's data (its GUI update)."""
    from viser._messages import GuiUpdateMessage

    import frontend.client as client_mod
    import frontend.state as state_mod

    uuid = dash.feedback.plots["open_loop_mag_db"]._impl.uuid

    propose = state_mod.ControllerSync.propose

    def stamped_propose(self, *a, **kw):
        STAMPS["callback"].append(time.time() * 1e3)
        return propose(self, *a, **kw)

    state_mod.ControllerSync.propose = stamped_propose
    put = client_mod.ApiClient.put_controller

    def stamped_put(self, *a, **kw):
        try:
            return put(self, *a, **kw)
        finally:
            STAMPS["write_done"].append(time.time() * 1e3)

    client_mod.ApiClient.put_controller = stamped_put
    ws = dash.server._websock_server
    queue = ws.queue_message

    def stamped_queue(msg):
        if isinstance(msg, GuiUpdateMessage) and msg.uuid == uuid and "data" in msg.updates:
            STAMPS["queued"].append(time.time() * 1e3)
        return queue(msg)

    ws.queue_message = stamped_queue
    serialize = GuiUpdateMessage.as_serializable_dict

    def stamped_serialize(self, *a, **kw):
        if self.uuid == uuid and "data" in self.updates:
            STAMPS["sent"].append(time.time() * 1e3)
        return serialize(self, *a, **kw)

    GuiUpdateMessage.as_serializable_dict = stamped_serialize


def first_after(stamps: list[float], t: float, until: float) -> float | None:
    """The first stamp in [t, until] (stamps ascending), else None."""
    i = bisect.bisect_left(stamps, t)
    return stamps[i] if i < len(stamps) and stamps[i] <= until else None


#: the timeline's stages: (label, from, to)
TIMELINE = [
    ("click → slider callback", "click", "callback"),
    ("callback → write answered", "callback", "write_done"),
    ("write answered → Bode data queued", "write_done", "queued"),
    ("queued → sent (serialized)", "queued", "sent"),
    ("sent → received by the page", "sent", "received"),
    ("received → chart drawn", "received", "drawn"),
    ("click → chart drawn (total)", "click", "drawn"),
]  # fmt: skip


def timeline(details: list[dict]) -> dict:
    """Per stage of :data:`TIMELINE`: n, p50, p95, max (ms) over the changes whose every
    stamp was found (a change is followed from its click to its drawn chart)."""
    stamps = {k: sorted(v) for k, v in STAMPS.items()}
    rows = []
    for d in details:
        if d.get("epochKey") is None or d.get("tRecv") is None or d.get("tPlot") is None:
            continue
        off = d["epochKey"] - d["tKey"]  # page time → Unix ms
        t = {"click": d["epochKey"], "received": d["tRecv"] + off, "drawn": d["tPlot"] + off}
        prev = t["click"]
        for k in ("callback", "write_done", "queued", "sent"):
            v = first_after(stamps[k], prev - 2.0, t["drawn"])  # 2 ms: the clocks' grain
            if v is None:
                break
            t[k] = prev = v
        else:
            rows.append(t)
    out: dict = {"changes_followed": len(rows), "changes": len(details)}
    for label, a, b in TIMELINE:
        out[label] = summary([r[b] - r[a] for r in rows])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="slider changes (default 30)")
    ap.add_argument("--rate", type=float, default=150.0, help="scan rate (Hz); 0: no scan")
    ap.add_argument("--watchers", type=int, default=1, help="browsers on the Scan section")
    ap.add_argument("--no-3d", action="store_true", help="hide the 3-D canvas in every page")
    ap.add_argument(
        "--no-surface", action="store_true", help="untick the Image section's 3D surface"
    )
    ap.add_argument(
        "--sample",
        type=float,
        default=0.0,
        help="also sample the dashboard's threads every SAMPLE s and print where each was (0: off)",
    )
    ap.add_argument(
        "--switch-interval",
        type=float,
        default=0.0,
        help="sys.setswitchinterval of this (the dashboard's) process (s; 0: as the "
        "dashboard leaves it)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.switch_interval > 0:
        sys.setswitchinterval(args.switch_interval)
    import httpx

    missing = install()
    from frontend.app import Dashboard

    stack = start_stack(speed_factor=1.0, ui=False)
    dash = Dashboard(stack.api_url, port=free_port()).start()
    install_stamps(dash)
    if args.no_surface:
        from frontend.panels.image import ImagePanel

        image = next(p for p in dash.panels if isinstance(p, ImagePanel))
        image.show3d.value = False  # as a click would: the surface and colour bar hidden
    details: list[dict] = []
    sampler = None
    try:
        if args.rate > 0:
            httpx.patch(stack.api("/scan"), json={"scan_rate_hz": args.rate}, timeout=30)
            httpx.post(stack.api("/scan/start"), timeout=30)
        sampler = Sampler(args.sample) if args.sample > 0 else None
        if sampler is not None:
            sampler.start()
        page = run(
            dash.url, args.n, args.no_3d, 0.15, 1400, 900, args.watchers, details, args.no_3d
        )
        if sampler is not None:
            sampler.stop()
    finally:
        dash.stop()
        if args.rate > 0:
            try:
                httpx.post(stack.api("/scan/stop"), timeout=10)
            except Exception:
                pass
        stack.stop()
    out = {
        "benchmark": "ui_stages",
        "scan_rate_hz": args.rate or None,
        "page": {
            k: page[k]
            for k in (
                "readout",
                "readout_and_plot",
                "dashboard_roundtrip",
                "click_to_received",
                "received_to_drawn",
                "received_with_scene_messages",
                "long_task_ms_per_change",
            )
        },
        "timeline": timeline(details),
        "stages": {
            label: _summary(SPANS[label], CPU.get(label))
            for label, *_ in STAGES
            if SPANS.get(label)
        },
        "stages_missing": missing,
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "switch_interval_s": sys.getswitchinterval(),
    }
    if sampler is not None:
        out["samples"] = sampler.report()
    return emit(out, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
