"""Where the browser's main thread goes while a scan streams to the dashboard.

Starts the API (``afmtune serve --no-ui``, real time) and runs the dashboard in this
process (so that every message it queues for the browsers can be counted by type and
GUI element), starts a scan (``--rate`` Hz), opens the dashboard in headless Chromium on
the Feedback tab with the 3-D view on, and records ``--seconds`` of a Chrome trace
(``devtools.timeline`` + the V8 sampling profiler) through Playwright's CDP session, with
no user input. Prints JSON:

* ``main_thread_ms_per_s``: top-level task time on the renderer's main thread, by trace
  event name (``FunctionCall``, ``FireAnimationFrame``, ``Layout``, ``Paint``, …);
* ``js_self_ms_per_s``: JS self time by function (``name @ file:line``), top 25;
* ``messages_per_s`` / ``bytes_per_s``: what the dashboard queued, by message type and,
  for GUI updates, by the element's label and property;
  (viser's websocket runs in a Web Worker, which the page's CDP Network domain
  does not see; the counts are taken where the messages are queued).

``--no-surface`` unticks the Image section's 3D surface, ``--no-3d`` hides the canvas:
with ``--trace FILE`` the renderer's ``Commit`` events (the main thread waiting for the
WebGL frame) tell what one 3-D frame costs (stop 23: lit 64² surface 165–435 ms a frame at
load 6–9, unlit 32² ~78 ms, no surface ~48 ms, no canvas ≈ 0).

    .venv/bin/python bench/ui_profile.py [--rate 150] [--seconds 10] [--no-scan]
                                         [--no-surface] [--no-3d] [--trace FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.ui_latency import emit  # noqa: E402
from frontend.testing import (  # noqa: E402
    MessageLog,
    free_port,
    launch_chromium,
    open_tab,
    start_stack,
)


def label_of(dash, uuid: str, cache: dict) -> str:
    """``HandleType:label`` of the GUI element ``uuid`` (for the message counts)."""
    if uuid not in cache:
        gui = dash.server.gui
        found = None
        for c in list(gui._container_handle_from_uuid.values()):
            found = getattr(c, "_children", {}).get(uuid) or found
        h = found or gui._gui_input_handle_from_uuid.get(uuid)
        lab = getattr(h, "label", None) or getattr(h, "title", None)
        cache[uuid] = f"{type(h).__name__}:{lab or ''}"[:60] if h else uuid[:6]
    return cache[uuid]


def count_messages(dash, log: MessageLog) -> tuple[Counter, Counter]:
    """(messages, bytes) by type and, for GUI updates, element and properties."""
    counts: Counter = Counter()
    sizes: Counter = Counter()
    cache: dict = {}
    for name, key, keys, nb in log.entries:
        if name == "GuiUpdateMessage":
            k = f"GuiUpdate[{label_of(dash, key, cache)}].{','.join(keys)}"
        else:
            k = f"{name}[{key}]" if key else name
        counts[k] += 1
        sizes[k] += nb
    return counts, sizes


def summarize_trace(events: list[dict], seconds: float) -> tuple[dict, dict]:
    """(main-thread top-level ms/s by event name, JS self ms/s by function)."""
    # the renderer main thread: thread_name metadata "CrRendererMain" (one per renderer)
    mains = {
        (e["pid"], e["tid"])
        for e in events
        if e.get("ph") == "M"
        and e.get("name") == "thread_name"
        and e.get("args", {}).get("name") == "CrRendererMain"
    }
    per_thread: dict = defaultdict(Counter)
    for e in events:
        if (e.get("pid"), e.get("tid")) not in mains or e.get("ph") != "X":
            continue
        if e.get("name") in ("RunTask", "ThreadControllerImpl::RunTask"):
            per_thread[(e["pid"], e["tid"])]["(task total)"] += e.get("dur", 0)
    # the busiest renderer main thread is the page's
    if not per_thread:
        return {}, {}
    main = max(per_thread, key=lambda k: per_thread[k]["(task total)"])
    # children of RunTask, one level down: what the tasks were
    tasks = sorted(
        (e for e in events if (e.get("pid"), e.get("tid")) == main and e.get("ph") == "X"),
        key=lambda e: (e["ts"], -e.get("dur", 0)),
    )
    by_name: Counter = Counter()
    end_task = -1
    end_child = -1
    for e in tasks:
        ts, dur = e["ts"], e.get("dur", 0)
        if e["name"] in ("RunTask", "ThreadControllerImpl::RunTask"):
            if ts >= end_task:
                by_name["(task total)"] += dur
                end_task = ts + dur
                end_child = ts
            continue
        if ts < end_task and ts >= end_child:
            by_name[e["name"]] += dur
            end_child = ts + dur
    main_ms = {k: round(v / 1e3 / seconds, 1) for k, v in by_name.most_common(20)}
    n_commit = sum(1 for e in tasks if e["name"] == "Commit" and e.get("ph") == "X")
    main_ms["(Commit events per s)"] = round(n_commit / seconds, 1)
    # the sampling profiler's chunks (ProfileChunk events of the page's pid)
    # the sampling profiler: a "Profile" event on the sampled thread names the id its
    # "ProfileChunk" events (emitted by the profiler's own thread) carry
    ids = {
        e.get("id")
        for e in events
        if e.get("name") == "Profile" and (e.get("pid"), e.get("tid")) == main
    }
    nodes: dict[int, dict] = {}
    self_us: Counter = Counter()
    for e in events:
        if e.get("name") != "ProfileChunk" or e.get("pid") != main[0] or e.get("id") not in ids:
            continue
        data = e.get("args", {}).get("data", {})
        prof = data.get("cpuProfile", {})
        for n in prof.get("nodes", []):
            nodes[n["id"]] = n
        samples = prof.get("samples", [])
        deltas = data.get("timeDeltas", [])
        for s, d in zip(samples, deltas, strict=False):
            self_us[s] += max(0, d)
    by_fn: Counter = Counter()
    for nid, us in self_us.items():
        cf = nodes.get(nid, {}).get("callFrame", {})
        url = cf.get("url", "").rsplit("/", 1)[-1]
        by_fn[f"{cf.get('functionName') or '(anon)'} @ {url}:{cf.get('lineNumber', -1) + 1}"] += us
    js_ms = {k: round(v / 1e3 / seconds, 1) for k, v in by_fn.most_common(25)}
    return main_ms, js_ms


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=150.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-scan", action="store_true")
    ap.add_argument("--tab", default="Feedback", help="main-panel tab to show")
    ap.add_argument("--no-3d", action="store_true", help="hide the 3-D canvas")
    ap.add_argument(
        "--no-surface", action="store_true", help="untick the Image section's 3D surface"
    )
    ap.add_argument("--trace", default=None, help="also write the raw trace events here")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import httpx
    from playwright.sync_api import sync_playwright

    from frontend.app import Dashboard

    stack = start_stack(speed_factor=1.0, ui=False)
    dash = Dashboard(stack.api_url, port=free_port()).start()
    log = MessageLog(dash.server)
    if args.no_surface:
        from frontend.panels.image import ImagePanel

        image = next(p for p in dash.panels if isinstance(p, ImagePanel))
        image.show3d.value = False  # as a click would: the surface and colour bar hidden
    try:
        if not args.no_scan:
            httpx.patch(stack.api("/scan"), json={"scan_rate_hz": args.rate}, timeout=30)
            httpx.post(stack.api("/scan/start"), timeout=30)
        with sync_playwright() as p:
            browser = launch_chromium(p)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(dash.url)
            page.wait_for_function(
                "() => { const e = document.getElementById('afm-readout'); return e && e.dataset.gm !== '—'; }",
                timeout=60_000,
            )
            open_tab(page, args.tab)
            if args.no_3d:
                page.evaluate(
                    "() => document.querySelectorAll('canvas').forEach(c => "
                    "{ if (!c.closest('.uplot')) c.style.display = 'none'; })"
                )
            page.wait_for_timeout(3000)
            cdp = page.context.new_cdp_session(page)
            events: list = []
            done = []
            cdp.on("Tracing.dataCollected", lambda ev: events.extend(ev["value"]))
            cdp.on("Tracing.tracingComplete", lambda ev: done.append(1))
            cdp.send(
                "Tracing.start",
                {
                    "traceConfig": {
                        "includedCategories": [
                            "devtools.timeline",
                            "disabled-by-default-devtools.timeline",
                            "v8.execute",
                            "disabled-by-default-v8.cpu_profiler",
                            "toplevel",
                            "__metadata",
                        ]
                    },
                    "transferMode": "ReportEvents",
                },
            )
            log.on = True
            t0 = time.monotonic()
            page.wait_for_timeout(args.seconds * 1000)
            log.on = False
            dt = time.monotonic() - t0
            cdp.send("Tracing.end")
            deadline = time.monotonic() + 30
            while not done and time.monotonic() < deadline:
                page.wait_for_timeout(100)
            browser.close()
        if args.trace:
            Path(args.trace).write_text(json.dumps(events))
        main_ms, js_ms = summarize_trace(events, dt)
    finally:
        log.close()
        dash.stop()
        if not args.no_scan:
            try:
                httpx.post(stack.api("/scan/stop"), timeout=10)
            except Exception:
                pass
        stack.stop()
    counts, sizes = count_messages(dash, log)
    out = {
        "seconds": round(dt, 2),
        "scan_rate_hz": None if args.no_scan else args.rate,
        "tab": args.tab,
        "main_thread_ms_per_s": main_ms,
        "js_self_ms_per_s": js_ms,
        "messages_per_s": {k: round(v / dt, 2) for k, v in counts.most_common()},
        "bytes_per_s": {k: round(v / dt) for k, v in sizes.most_common()},
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    return emit(out, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
