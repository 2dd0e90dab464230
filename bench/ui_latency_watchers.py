"""What a second client costs the K_C slider's latency, side by side in one run.

Issue 19 item 9 asks for slider → updated Bode chart p95 ≤ 100 ms during a 150 Hz scan
with a second browser watching the Scan section. This benchmark measures the same clicks
(``bench/ui_latency.py``'s ``run``: the ``chart`` figure, mousedown → the open-loop chart
holds the new curve) on one stack and one scan, in alternating rounds, with:

* ``alone``: no second client; the measured browser itself shows the Scan section (so it
  streams the traces, the metrics and the image as a watcher would);
* ``ws_reader``: a second client that reads every message the dashboard sends to a
  browser (a bare viser websocket, in this process) and draws nothing. The dashboard and
  the API do all the work of a second browser; only its rendering is missing;
* ``browser``: a second Chromium page watching the Scan section (the issue's setup, as
  ``bench/ui_latency.py --scan --watchers 1``), on the same machine as everything else.

Each configuration gets ``--rounds`` runs of ``--n`` clicks; it prints JSON with every
run and, per configuration, the median over its runs of the chart's p50 and p95, and
whether that p95 meets the goal.

    .venv/bin/python bench/ui_latency_watchers.py [--n 40] [--rounds 2] [--rate 150]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.ui_latency import emit, run  # noqa: E402
from frontend.testing import chromium_missing_reason, start_stack  # noqa: E402

CONFIGS = ("alone", "ws_reader", "browser")
GOAL_P95_MS = 100.0


@contextlib.contextmanager
def ws_reader(ui_url: str, keep: bool = False):
    """A viser client that reads every message and renders nothing (it says where its
    camera is, as a browser does first, and nothing else); yields its counts
    (frames, bytes) as a dict that grows while it reads (and, with ``keep``, the frames
    themselves under ``"kept"``)."""
    import viser
    from websockets.sync.client import connect

    got: dict = {"frames": 0, "bytes": 0}
    if keep:
        got["kept"] = []
    stop = threading.Event()
    ws = connect(
        ui_url.replace("http://", "ws://", 1),
        subprotocols=[f"viser-v{viser.__version__}"],
        max_size=None,
    )

    # a browser's first message: viser counts a connection as a client (its connect
    # callbacks, the dashboard's among them) once its camera is known
    import msgspec
    from viser import _messages

    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, -3.0), fov=1.0, near=0.01, far=100.0,
        image_height=900, image_width=1400, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, -1.0, 0.0),
    )  # fmt: skip
    ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))

    def read() -> None:
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # the dashboard closed it: stop reading
                return
            got["frames"] += 1
            got["bytes"] += len(msg)
            if keep:
                got["kept"].append(msg)

    th = threading.Thread(target=read, name="ws-reader", daemon=True)
    th.start()
    try:
        yield got
    finally:
        stop.set()
        th.join(5)
        ws.close()


def measure(config: str, ui_url: str, n: int, pause_s: float) -> dict:
    if config == "ws_reader":
        with ws_reader(ui_url) as got:
            time.sleep(1.0)  # its first state arrives before the clicks
            out = run(ui_url, n, False, pause_s, 1400, 900, 0, section="Scan")
        out["ws_reader_received"] = dict(got)
        return out
    watchers = 1 if config == "browser" else 0
    return run(ui_url, n, False, pause_s, 1400, 900, watchers, section="Scan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="slider changes per run (default 40)")
    ap.add_argument("--rounds", type=int, default=2, help="runs of each configuration")
    ap.add_argument("--rate", type=float, default=150.0, help="scan rate (Hz)")
    ap.add_argument("--pause", type=float, default=0.15, help="seconds between changes")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    why = chromium_missing_reason()
    if why:
        print(json.dumps({"error": why}))
        return 2
    import httpx

    t0 = time.time()
    load_before = round(os.getloadavg()[0], 2)
    stack = start_stack(speed_factor=1.0)  # real time
    runs: dict[str, list[dict]] = {c: [] for c in CONFIGS}
    try:
        api = f"{stack.api_url}/api/v1"
        httpx.patch(f"{api}/scan", json={"scan_rate_hz": args.rate}, timeout=30).raise_for_status()
        httpx.post(f"{api}/scan/start", timeout=30).raise_for_status()
        for _ in range(max(1, args.rounds)):
            for config in CONFIGS:  # alternating: a drifting host moves every one alike
                r = measure(config, stack.ui_url, args.n, args.pause)
                r["load_avg_1m"] = round(os.getloadavg()[0], 2)
                runs[config].append(r)
        httpx.post(f"{api}/scan/stop", timeout=30)
    finally:
        stack.stop()
    summary = {}
    for config, rs in runs.items():
        p50 = [r["chart"]["p50_ms"] for r in rs if r["chart"]["p50_ms"] is not None]
        p95 = [r["chart"]["p95_ms"] for r in rs if r["chart"]["p95_ms"] is not None]
        med95 = round(statistics.median(p95), 1) if p95 else None
        summary[config] = {
            "chart_median_p50_ms": round(statistics.median(p50), 1) if p50 else None,
            "chart_median_p95_ms": med95,
            "chart_p95_ms_per_run": p95,
            "timeouts": sum(r["timeouts"] for r in rs),
            "goal_met": med95 is not None
            and med95 <= GOAL_P95_MS
            and not sum(r["timeouts"] for r in rs),
        }
    result = {
        "benchmark": "ui_latency_watchers",
        "scan_rate_hz": args.rate,
        "changes_per_run": args.n,
        "rounds": args.rounds,
        "goal_p95_ms": GOAL_P95_MS,
        "summary": summary,
        "runs": runs,
        "load_avg_1m_before": load_before,
        "wall_s": round(time.time() - t0, 1),
        "cpus": os.cpu_count(),
        "browser": "/usr/bin/chromium headless (software WebGL)",
    }
    return emit(result, args.out)


if __name__ == "__main__":
    raise SystemExit(main())
