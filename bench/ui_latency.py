"""Dashboard latency: from a K_C slider change in the browser to the updated readout and the
updated Fig. 4 plot arriving in that browser.

It starts the real API (``afmtune serve --no-ui``) and the dashboard (``afmtune ui``) on
free loopback ports (or uses ``--ui URL`` of a running one), opens the dashboard in
headless Chromium (Playwright, ``/usr/bin/chromium``) and clicks the K_C slider's track N
times, alternating between two positions (log₁₀ K_C ≈ −0.3 and −0.1), as a hand does, or
(``--fresh``) at a new K_C each time: 41 slider steps (log₁₀ K_C −0.45 … −0.05, 0.01 apart,
visited 17 steps apart so that consecutive clicks differ), so no change finds its design
already checked by the server (the gate's and the mid-scan switch check's caches,
``server.live``); ``--n`` above 41 starts the cycle again.
(Arrow keys would also turn viser's 3-D camera, which is not what a user does.)
Per change, in the page's own clock:

* ``readout``: mousedown → the readout's ``data-kc`` shows the new K_C (MutationObserver):
  the safety gate's answer;
* ``chart``: mousedown → the open-loop Bode chart holds the new data (uPlot test point,
  checked every animation frame, i.e. when it can be on screen). Since stop 25 the
  dashboard draws |L| at the new K_C before the gate answers (``frontend.plots.kc_preview``,
  exact: L is linear in K_C), so this is the curve following the hand;
* ``readout_and_plot``: the later of the two — the chart and the gate's verdict both shown
  (before stop 25 this was the only figure, and the chart waited for the answer).

Prints JSON with p50/p95/max of these and the dashboard-side round trip (viser callback →
PUT /controller → GUI update queued). Goal (issue 19 item 9, slider → updated Bode chart):
``chart`` p95 ≤ 100 ms (``goal_met``); ``verdict_within_goal`` says the same of
``readout_and_plot``.

The page also splits each change (a script installed before viser's own wraps its
websocket worker and observes long tasks): ``click_to_received`` (mousedown → the batch
holding the chart's new data reaches the page's main thread), ``received_to_drawn`` (→ the
chart holds it in an animation frame), ``received_with_scene_messages`` (how many such
batches also carried 3-D scene messages, which viser applies only in a render frame) and
``long_task_ms_per_change`` (main-thread tasks over 50 ms inside click → chart).
``bench/ui_stages.py`` joins these with the dashboard's own stamps into a stage table.

    .venv/bin/python bench/ui_latency.py [--n 50] [--ui URL --api URL]
                                         [--scan [--rate HZ] [--watchers N]]
                                         [--runs R] [--no-3d] [--out FILE]

With ``--runs R`` it measures R times (a fresh page each) and reports every run and the
median of the runs' p50/p95.

``--scan`` runs a scan meanwhile (traces, metrics, image and 3-D surface stream to the
browsers; the dashboard sends live views to the shown section only and holds the 3-D
surface while K_C moves, ≤ 12 s) and, with ``--watchers N`` (default 1 with ``--scan``),
opens N more browsers (pages of their own browser context) that show the Scan section —
the section is the same in every browser, so the measured browser then watches the Scan
traces, the metrics and the ILC plot stream while K_C moves (the K_C slider and the Bode
charts sit in the Tuning panel, always in view). ``--no-3d`` hides the 3-D canvas (software
WebGL is most of the browser's cost here; a GPU makes it negligible).
``bench/ui_profile.py`` shows where the browser's main thread goes during a scan.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frontend.testing import (  # noqa: E402
    chromium_missing_reason,
    launch_chromium,
    open_tab,
    slider_root,
    start_stack,
)

# Before the page's scripts run: log every message batch that viser's websocket worker
# hands to the main thread (page time, count, the uPlot handles whose data it updates, and
# whether it holds a non-GUI message, which viser applies only in a 3-D render frame), and
# every long task (> 50 ms) of the main thread.
INIT_JS = r"""
(() => {
  const Base = window.Worker;
  const recv = [];
  const longTasks = [];
  window.__afmRecv = recv;
  window.__afmLong = longTasks;
  window.Worker = class extends Base {
    constructor(...args) {
      super(...args);
      this.addEventListener('message', (ev) => {
        const d = ev.data;
        if (!d || d.type !== 'message_batch') return;
        const t = performance.now();
        const uuids = [];
        let scene = false;
        for (const m of d.messages) {
          if (m.type === 'GuiUpdateMessage') {
            if (m.updates && Object.prototype.hasOwnProperty.call(m.updates, 'data')) uuids.push(m.uuid);
          } else if (!(m.type.startsWith('Gui') || m.type.includes('Notification'))
                     || m.type === 'Gui3DMessage') {
            scene = true;
          }
        }
        recv.push({t, n: d.messages.length, uuids, scene});
        if (recv.length > 4000) recv.splice(0, 2000);
      });
    }
  };
  try {
    new PerformanceObserver((list) => {
      for (const e of list.getEntries()) longTasks.push([e.startTime, e.duration]);
      if (longTasks.length > 4000) longTasks.splice(0, 2000);
    }).observe({type: 'longtask', buffered: true});
  } catch (e) { /* no long-task timing in this browser */ }
})();
"""

# Installs window.__afmLat: arm() snapshots the readout and the chart, then resolves with
# the page timestamps of the mousedown, the readout change and the chart change.
ARM_JS = r"""
() => {
  const chartOf = () => {
    const reg = (window.__viserTestpoints || {}).uplots || {};
    for (const k of Object.keys(reg)) {
      const c = reg[k].chart;
      const t = c && c.root && c.root.querySelector('.u-title');
      if (t && t.textContent.startsWith('Open loop |L')) return c;
    }
    return null;
  };
  const sig = (c) => c && c.data && c.data[1] ? c.data[1][0] + ':' + c.data[1][c.data[1].length >> 1] : null;
  const el = document.getElementById('afm-readout');
  const prevKc = el ? el.dataset.kc : null;
  const uuidOf = (c) => {
    const reg = (window.__viserTestpoints || {}).uplots || {};
    for (const k of Object.keys(reg)) if (reg[k].chart === c) return k;
    return null;
  };
  const c0 = chartOf();
  const prevSig = sig(c0);
  const state = {tKey: null, tReadout: null, tPlot: null, kc: null, rt: null,
                 tRecv: null, recvScene: null, recvBatchN: null, longMs: 0, epochKey: null,
                 batches: 0, sceneBatches: 0};
  const finish = () => {
    // the first batch after the click that carries the chart's new data: when the page got it
    const uuid = uuidOf(chartOf());
    const recv = window.__afmRecv || [];
    for (const b of recv) {
      if (state.tKey === null || b.t < state.tKey) continue;
      if (state.tPlot !== null && b.t > state.tPlot) break;
      state.batches += 1;
      if (b.scene) state.sceneBatches += 1;
      if (state.tRecv === null && uuid !== null && b.uuids.includes(uuid)) {
        state.tRecv = b.t; state.recvScene = b.scene; state.recvBatchN = b.n;
      }
    }
    // long tasks of the main thread overlapping click → chart
    if (state.tKey !== null && state.tPlot !== null) {
      for (const [t, d] of (window.__afmLong || [])) {
        const lo = Math.max(t, state.tKey), hi = Math.min(t + d, state.tPlot);
        if (hi > lo) state.longMs += hi - lo;
      }
      state.epochKey = performance.timeOrigin + state.tKey;
    }
  };
  window.__afmLat = new Promise((resolve) => {
    const t0 = performance.now();
    document.addEventListener('mousedown', () => { if (state.tKey === null) state.tKey = performance.now(); },
                              {capture: true, once: true});
    const obs = new MutationObserver(() => {
      const e = document.getElementById('afm-readout');
      if (state.tReadout === null && e && e.dataset.kc !== prevKc) {
        state.tReadout = performance.now(); state.kc = e.dataset.kc; state.rt = e.dataset.rt;
      }
    });
    obs.observe(document.body, {subtree: true, childList: true, attributes: true, characterData: true});
    const poll = () => {
      const now = performance.now();
      const c = chartOf();
      if (state.tPlot === null && c && sig(c) !== prevSig) state.tPlot = now;
      if ((state.tReadout !== null && state.tPlot !== null) || now - t0 > 10000) {
        obs.disconnect();
        finish();
        resolve(state);
        return;
      }
      requestAnimationFrame(poll);
    };
    requestAnimationFrame(poll);
  });
  return {prevKc, hasChart: !!c0};
}
"""


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    k = (len(v) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (k - lo)


def summary(values: list[float]) -> dict:
    return {
        "n": len(values),
        "p50_ms": round(pct(values, 0.5), 1) if values else None,
        "p95_ms": round(pct(values, 0.95), 1) if values else None,
        "max_ms": round(max(values), 1) if values else None,
        "mean_ms": round(statistics.fmean(values), 1) if values else None,
    }


READY_JS = (
    "() => { const e = document.getElementById('afm-readout'); return e && e.dataset.gm !== '—'; }"
)
#: JS: the Position trace chart holds a line (the watcher sees the scan stream)
TRACE_JS = r"""
() => { const reg = (window.__viserTestpoints || {}).uplots || {};
  return Object.values(reg).some((r) => { const t = r.chart.root.querySelector('.u-title');
    return t && t.textContent.startsWith('Position x vs x_opt') && t.textContent.includes('Hz')
      && !t.textContent.includes('no line'); }); }
"""


FRESH_STEPS = 41  # log₁₀ K_C −0.45 … −0.05, 0.01 apart (the slider's step)


def fresh_position(i: int) -> float:
    """The ``i``-th ``--fresh`` click: log₁₀ K_C = −0.45 + 0.01·((17·i) mod 41) — every
    step once per 41 clicks (17 and 41 are coprime), consecutive ones 0.17 or 0.24 apart."""
    return -0.45 + 0.01 * ((17 * i) % FRESH_STEPS)


def run(
    ui_url: str,
    n: int,
    no_3d: bool,
    pause_s: float,
    width: int,
    height: int,
    watchers: int = 0,
    details: list | None = None,
    watcher_no_3d: bool = False,
    fresh: bool = False,
    section: str = "Feedback",
) -> dict:
    """Measure ``n`` K_C changes (see the module's docstring). ``details``, when given,
    gets one dict per measured change: the page's timestamps (ms; ``epoch_key_ms`` is the
    click in Unix time, for matching the dashboard's own stamps) and what the page saw.
    ``section``: the section the measured browser opens (the watchers then open Scan, which
    every browser shows, as the section is the dashboard's, not the browser's)."""
    from playwright.sync_api import sync_playwright

    readout, plot, chart, rt, timeouts = [], [], [], [], 0
    key_recv, recv_plot, long_ms, scene_batch = [], [], [], 0
    with sync_playwright() as p:
        browser = launch_chromium(p)
        page = browser.new_page(viewport={"width": width, "height": height})
        page.add_init_script(INIT_JS)
        page.goto(ui_url)
        page.wait_for_function(READY_JS, timeout=60_000)
        open_tab(page, section)
        watching = []
        for _ in range(watchers):  # another browser, watching the Scan section
            ctx = browser.new_context(viewport={"width": width, "height": height})
            w = ctx.new_page()
            w.goto(ui_url)
            w.wait_for_function(READY_JS, timeout=60_000)
            open_tab(w, "Scan")
            watching.append(w)
        for w in watching:
            w.wait_for_function(TRACE_JS, timeout=30_000)  # the traces stream to it
        hide = "() => document.querySelectorAll('canvas').forEach(c => { if (!c.closest('.uplot')) c.style.display = 'none'; })"
        if no_3d:
            page.evaluate(hide)
        if watcher_no_3d:
            for w in watching:
                w.evaluate(hide)
        page.wait_for_timeout(2500)  # let the first render settle
        root = slider_root(page, "K_C (log₁₀)")
        track = root.bounding_box()
        thumb = root.locator("[role=slider]").first
        lo = float(thumb.get_attribute("aria-valuemin"))  # log₁₀ of the server's K_C bounds
        hi = float(thumb.get_attribute("aria-valuemax"))

        def x_of(v: float) -> float:
            return track["x"] + (v - lo) / (hi - lo) * track["width"]

        y = track["y"] + track["height"] / 2
        for i in range(n):
            armed = page.evaluate(ARM_JS)
            if not armed["hasChart"]:
                raise RuntimeError("the Fig. 4 open-loop chart is not on the page")
            v = fresh_position(i) if fresh else (-0.3 if i % 2 == 0 else -0.1)
            page.mouse.click(x_of(v), y)
            st = page.evaluate("() => window.__afmLat")
            if st["tKey"] is None or st["tReadout"] is None or st["tPlot"] is None:
                timeouts += 1
                continue
            readout.append(st["tReadout"] - st["tKey"])
            plot.append(max(st["tPlot"], st["tReadout"]) - st["tKey"])
            chart.append(st["tPlot"] - st["tKey"])
            long_ms.append(st["longMs"])
            if st["tRecv"] is not None:
                key_recv.append(st["tRecv"] - st["tKey"])
                recv_plot.append(st["tPlot"] - st["tRecv"])
                scene_batch += bool(st["recvScene"])
            if details is not None:
                details.append(dict(st))
            try:
                rt.append(float(st["rt"]))
            except (TypeError, ValueError):
                pass
            time.sleep(pause_s)
        browser.close()
    return {
        "watchers_on_scan": watchers,
        "changes": n,
        "timeouts": timeouts,
        "readout": summary(readout),
        "readout_and_plot": summary(plot),
        "chart": summary(chart),
        "dashboard_roundtrip": summary(rt),
        # the page's own split: click → the batch with the chart's data reaches the main
        # thread, and from there → the chart holds it in an animation frame
        "click_to_received": summary(key_recv),
        "received_to_drawn": summary(recv_plot),
        "received_with_scene_messages": scene_batch,
        "long_task_ms_per_change": summary(long_ms),
        "goal_p95_ms": 100.0,
        # issue 19: slider → updated Bode chart; the gate's verdict (readout) beside it
        "goal_met": bool(chart) and pct(chart, 0.95) <= 100.0 and timeouts == 0,
        "verdict_within_goal": bool(plot) and pct(plot, 0.95) <= 100.0 and timeouts == 0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50, help="number of slider changes (default 50)")
    ap.add_argument("--ui", default=None, help="URL of a running dashboard (default: start one)")
    ap.add_argument("--api", default=None, help="API URL (with --ui, for --scan)")
    ap.add_argument("--scan", action="store_true", help="scan while measuring")
    ap.add_argument(
        "--rate", type=float, default=None, help="scan rate in Hz for --scan (e.g. 150)"
    )
    ap.add_argument(
        "--watchers",
        type=int,
        default=None,
        help="more browsers watching the Scan section (default: 1 with --scan, else 0)",
    )
    ap.add_argument("--runs", type=int, default=1, help="measurements (the median is reported)")
    ap.add_argument("--no-3d", action="store_true", help="hide the 3-D canvas in the page")
    ap.add_argument(
        "--fresh",
        action="store_true",
        help="a new K_C each click (no server cache hit) instead of two alternating ones",
    )
    ap.add_argument("--pause", type=float, default=0.15, help="seconds between changes")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    why = chromium_missing_reason()
    if why:
        print(json.dumps({"error": why}))
        return 2
    stack = None
    ui_url, api_url = args.ui, args.api
    if ui_url is None:
        stack = start_stack(speed_factor=1.0)  # real time: 30 lines/s, as in the lab
        ui_url, api_url = stack.ui_url, stack.api_url
    t0 = time.time()
    load_before = round(os.getloadavg()[0], 2)
    try:
        if args.scan:
            if not api_url:
                ap.error("--scan with --ui needs --api")
            import httpx

            if args.rate:
                r = httpx.patch(
                    f"{api_url}/api/v1/scan", json={"scan_rate_hz": args.rate}, timeout=30
                )
                r.raise_for_status()
            httpx.post(f"{api_url}/api/v1/scan/start", timeout=30)
        watchers = args.watchers if args.watchers is not None else (1 if args.scan else 0)
        runs = []
        for _ in range(max(1, args.runs)):
            runs.append(
                run(
                    ui_url,
                    args.n,
                    args.no_3d,
                    args.pause,
                    args.width,
                    args.height,
                    watchers,
                    watcher_no_3d=args.no_3d,
                    fresh=args.fresh,
                )
            )
        result = runs[0] if len(runs) == 1 else median_of(runs)
        if args.scan:
            httpx.post(f"{api_url}/api/v1/scan/stop", timeout=30)
    finally:
        if stack is not None:
            stack.stop()
    result.update(
        {
            "benchmark": "ui_latency",
            "ui": ui_url if args.ui else "started (loopback)",
            "viewport": [args.width, args.height],
            "hide_3d": args.no_3d,
            "fresh_kc_each_click": args.fresh,
            "scanning": args.scan,
            "scan_rate_hz": args.rate if args.scan else None,
            "load_avg_1m_before": load_before,
            "browser": "/usr/bin/chromium headless (software WebGL)",
            "wall_s": round(time.time() - t0, 1),
            "load_avg_1m": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
        }
    )
    return emit(result, args.out)


def median_of(runs: list[dict]) -> dict:
    """Every run, and the median over the runs of each summary's p50 and p95."""
    out: dict = {"runs": runs, "changes": sum(r["changes"] for r in runs)}
    out["timeouts"] = sum(r["timeouts"] for r in runs)
    out["watchers_on_scan"] = runs[0]["watchers_on_scan"]
    for key in (
        "readout",
        "readout_and_plot",
        "chart",
        "dashboard_roundtrip",
        "click_to_received",
        "received_to_drawn",
        "long_task_ms_per_change",
    ):
        med = {}
        for q in ("p50_ms", "p95_ms", "max_ms"):
            vals = [r[key][q] for r in runs if r[key][q] is not None]
            med[f"median_{q}"] = round(statistics.median(vals), 1) if vals else None
        out[key] = med
    p95 = out["chart"]["median_p95_ms"]
    out["goal_p95_ms"] = 100.0
    out["goal_met"] = p95 is not None and p95 <= 100.0 and out["timeouts"] == 0
    v95 = out["readout_and_plot"]["median_p95_ms"]
    out["verdict_within_goal"] = v95 is not None and v95 <= 100.0 and out["timeouts"] == 0
    return out


def emit(result: dict, out: str | None) -> int:
    """Print ``result`` as JSON (and write it to ``out`` when given); exit code 0."""
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        Path(out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
