"""API load benchmark on loopback: REST under load while a scan streams.

Starts ``afmtune serve --no-ui`` (uvicorn, the digital twin at real-time pace) in a
subprocess, starts a continuous scan, then for ``--duration`` seconds runs

* ``--http-clients`` (20) concurrent clients, each alternating ``GET /analysis`` and
  ``PUT /controller`` (K_C toggled between two stable values, so every PUT is a real
  change that is committed and broadcast; ``--fresh-kc`` draws a new K_C every time, so
  that every PUT and the GETs after it need a fresh analysis), and
* ``--ws-clients`` (10) WebSocket clients on ``/stream``, each recording the ``line_seq``
  of every line it receives.

It prints JSON: requests/s, p50/p99 latency (overall and per endpoint), errors, and per
stream client the lines received and missed (gaps in ``line_seq``), plus the server's own
drop counters. Goal: no missed lines.

    .venv/bin/python bench/api_load.py [--duration 10] [--scan-rate 150] [--pixels 256]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import re
import sys
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._server import served_api  # noqa: E402

_LINE_SEQ = re.compile(r'"line_seq":(\d+)')


# --- stream clients (own process) -------------------------------------------------------------
async def _ws_client(url: str, stop_at: float, settle_s: float, out: dict) -> None:
    import websockets

    seqs: list[int] = []
    times: list[float] = []
    other = 0
    async with websockets.connect(url, max_size=None, open_timeout=10, compression=None) as ws:
        first = json.loads(await ws.recv())
        assert first["type"] == "snapshot", first["type"]
        while True:
            remaining = stop_at + settle_s - time.monotonic()
            if remaining <= 0:
                break
            try:
                text = await asyncio.wait_for(ws.recv(), timeout=remaining)
            except TimeoutError:
                break
            m = _LINE_SEQ.search(text, 0, 200)
            if m and text.startswith('{"type":"line"'):
                seqs.append(int(m.group(1)))
                times.append(time.monotonic())
            else:
                other += 1
    out["seqs"] = seqs
    out["other_messages"] = other
    out["lines_per_s"] = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else None


def _ws_process(url: str, n: int, stop_at_wall: float, settle_s: float, q) -> None:
    async def main():
        stop_at = time.monotonic() + (stop_at_wall - time.time())
        outs = [{} for _ in range(n)]
        await asyncio.gather(*(_ws_client(url, stop_at, settle_s, o) for o in outs))
        return outs

    q.put(asyncio.run(main()))


# --- REST clients (own process) ---------------------------------------------------------------
async def _http_client(
    base: str, idx: int, stop_at: float, lat: dict, errors: list, fresh: bool
) -> None:
    rng = np.random.default_rng(idx)
    async with httpx.AsyncClient(base_url=base, timeout=30.0) as c:
        controller = (await c.get("/controller")).json()
        i = idx
        while time.monotonic() < stop_at:
            i += 1
            if i % 2:
                t0 = time.perf_counter()
                r = await c.get("/analysis")
                key = "GET /analysis"
            else:
                kc = float(rng.uniform(0.5, 1.5)) if fresh else (0.9 if (i // 2) % 2 else 1.1)
                body = dict(controller, kc=kc)
                t0 = time.perf_counter()
                r = await c.put("/controller", json=body)
                key = "PUT /controller"
            dt = time.perf_counter() - t0
            if r.status_code != 200:
                errors.append(f"{key}: {r.status_code}")
            lat[key].append(dt)


def _http_process(base: str, n: int, stop_at_wall: float, fresh: bool, q) -> None:
    async def main():
        stop_at = time.monotonic() + (stop_at_wall - time.time())
        lat = {"GET /analysis": [], "PUT /controller": []}
        errors: list[str] = []
        await asyncio.gather(
            *(_http_client(base, i, stop_at, lat, errors, fresh) for i in range(n))
        )
        return lat, errors

    q.put(asyncio.run(main()))


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process (Linux /proc), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _pct(values, p) -> float | None:
    return float(np.percentile(values, p) * 1e3) if values else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="load phase (s)")
    ap.add_argument("--http-clients", type=int, default=20)
    ap.add_argument("--ws-clients", type=int, default=10)
    ap.add_argument("--scan-rate", type=float, default=150.0, help="line rate (Hz)")
    ap.add_argument("--pixels", type=int, default=256)
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument(
        "--fresh-kc",
        action="store_true",
        help="a new random K_C on every PUT (no analysis cache hits, like a slider drag)",
    )
    args = ap.parse_args(argv)

    with served_api(args.speed_factor, "afmtune-bench-") as api:
        base, port, server = api.base, api.port, api.process
        scan = {"scan_rate_hz": args.scan_rate, "scan_size_um": 2.4, "pixels": args.pixels,
                "seed": 1}  # fmt: skip
        r = httpx.put(base + "/scan", json=scan)
        r.raise_for_status()
        health = httpx.get(base + "/health").json()
        ctx = mp.get_context("spawn")
        q_ws, q_http = ctx.Queue(), ctx.Queue()
        start = time.time() + 2.0  # clients connect first
        stop = start + args.duration
        ws_url = f"ws://127.0.0.1:{port}/api/v1/stream"
        p_ws = ctx.Process(target=_ws_process, args=(ws_url, args.ws_clients, stop, 1.0, q_ws))
        p_ws.start()
        time.sleep(1.0)
        r = httpx.post(base + "/scan/start")
        r.raise_for_status()
        time.sleep(max(0.0, start - time.time()))
        p_http = ctx.Process(
            target=_http_process, args=(base, args.http_clients, stop, args.fresh_kc, q_http)
        )
        p_http.start()
        cpu0, t0 = _cpu_s(server.pid), time.monotonic()
        lat, errors = q_http.get(timeout=args.duration + 120)
        cpu1, t1 = _cpu_s(server.pid), time.monotonic()
        p_http.join()
        httpx.post(base + "/scan/stop", timeout=30)
        ws_outs = q_ws.get(timeout=args.duration + 120)
        p_ws.join()
        stats = httpx.get(base + "/stream/stats").json()
        status = httpx.get(base + "/scan").json()

    all_lat = lat["GET /analysis"] + lat["PUT /controller"]
    clients = []
    for o in ws_outs:
        s = o.get("seqs", [])
        uniq = sorted(set(s))
        missed = (uniq[-1] - uniq[0] + 1 - len(uniq)) if uniq else None
        clients.append(
            {
                "lines": len(s),
                "first_seq": uniq[0] if uniq else None,
                "last_seq": uniq[-1] if uniq else None,
                "missed": missed,
                "out_of_order": sum(1 for a, b in zip(s, s[1:], strict=False) if b <= a),
                "other_messages": o.get("other_messages"),
                "lines_per_s": o.get("lines_per_s"),
            }
        )
    last = {c["last_seq"] for c in clients}
    report = {
        "duration_s": args.duration,
        "backend": health["scanner"]["backend"],
        "scan": scan,
        "speed_factor": args.speed_factor,
        "http_clients": args.http_clients,
        "fresh_kc": args.fresh_kc,
        "requests": len(all_lat),
        "requests_per_s": len(all_lat) / args.duration,
        "latency_ms": {
            "p50": _pct(all_lat, 50),
            "p99": _pct(all_lat, 99),
            "by_endpoint": {
                k: {"n": len(v), "p50": _pct(v, 50), "p99": _pct(v, 99)} for k, v in lat.items()
            },
        },
        "server_cpu_pct": None if cpu0 is None else 100 * (cpu1 - cpu0) / (t1 - t0),
        "cpus": os.cpu_count(),
        "errors": len(errors),
        "error_samples": errors[:5],
        "stream": {
            "clients": len(clients),
            "lines_per_client": [c["lines"] for c in clients],
            "missed_per_client": [c["missed"] for c in clients],
            "line_rate_hz_target": args.scan_rate * args.speed_factor,
            "line_rate_hz_received": float(np.median([c["lines_per_s"] or 0 for c in clients])),
            "all_clients_saw_the_last_line": len(last) == 1,
            "server_dropped": stats["total_dropped"],
            "late_lines": status.get("late_lines"),
            "lines_run": status.get("lines_run"),
            "detail": clients,
        },
    }
    report["ok"] = (
        report["errors"] == 0
        and all(c["missed"] == 0 for c in clients)
        and report["stream"]["server_dropped"] == 0
    )
    print(json.dumps(report, indent=2))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
