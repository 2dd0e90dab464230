"""Slow-reader benchmark (issue 20 item 9): ``/health`` while thousands of clients ask for
the docs' JavaScript bundle and never read it.

Starts ``afmtune serve --no-ui`` (the default guard of server/httpserver.py: 4,096
connections, 256 per address, a 10 s send timeout), opens ``--readers`` (5,000) slow
readers spread over ``--addresses`` loopback source addresses (127.0.0.2, 127.0.0.3, …; 20
of them: 250 each, so the per-address cap holds and the total still reaches the server's
cap), each with a 4 KiB receive buffer and ``GET /docs-assets/swagger-ui-bundle.js``, while
probing ``GET /health`` from 127.0.0.1 every ``--probe-period`` s on fresh connections (from
a process of its own), and
goes on probing for ``--after`` s.

It prints JSON: the probes (count, failures, p50/p95/max latency in ms), the slow readers
the server held at most (from /proc: its established connections), how many it refused or
reset, the probes during the flood and after it, and the server's resident memory before, at the peak and at the end (MB). Goal: every
probe answered within 100 ms.

    .venv/bin/python bench/slow_readers.py [--readers 5000] [--addresses 20] [--after 15]
        [--front nginx]

``--front nginx`` puts compose's front in front: ``deploy/nginx.conf.template`` rendered
with docker-compose.yml's values, only its listen ports and upstreams moved to loopback
(:mod:`bench._front`); the readers and the probes then go through it, and the server trusts
it (``AFM_TRUSTED_PROXIES=127.0.0.1``, as compose sets the front's address).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import select
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._server import free_port, wait_up  # noqa: E402

#: the prober (its own process, so that the flood loop here does not delay it): one GET on a
#: fresh connection every PERIOD s, printing [monotonic time, latency s or null] per probe
PROBE = """
import json, sys, time, httpx
url, period = sys.argv[1], float(sys.argv[2])
with httpx.Client(headers={"Connection": "close"}, timeout=5.0) as c:
    while True:
        t = time.monotonic()
        try:
            ok = c.get(url).status_code == 200
        except httpx.HTTPError:
            ok = False
        print(json.dumps([t, time.monotonic() - t if ok else None]), flush=True)
        time.sleep(period)
"""
BUNDLE = b"GET /docs-assets/swagger-ui-bundle.js HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def established(port: int) -> int:
    """Established TCP connections to ``port`` (server side), from /proc/net/tcp."""
    n = 0
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[3] == "01" and int(f[1].split(":")[1], 16) == port:
            n += 1
    return n


def slow_reader(port: int, source: str) -> socket.socket | None:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.bind((source, 0))
    s.settimeout(5)
    try:
        s.connect(("127.0.0.1", port))
        s.sendall(BUNDLE)
    except OSError:
        s.close()
        return None
    return s


def closed(s: socket.socket) -> bool:
    p = select.poll()
    p.register(s, select.POLLRDHUP | select.POLLHUP | select.POLLERR)
    return bool(p.poll(0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readers", type=int, default=5000)
    ap.add_argument("--addresses", type=int, default=20)
    ap.add_argument("--probe-period", type=float, default=0.2)
    ap.add_argument("--after", type=float, default=15.0)
    ap.add_argument("--front", choices=["none", "nginx"], default="none")
    args = ap.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, min(hard, args.readers + 512)), hard))

    port = free_port()
    base = f"http://127.0.0.1:{port}/api/v1"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("AFM_API_TOKEN", None)
    if args.front == "nginx":  # the proxy's connections are its clients': not capped as one
        env["AFM_TRUSTED_PROXIES"] = "127.0.0.1"
    server = subprocess.Popen(
        [sys.executable, "-m", "afmtune", "serve", "--no-ui", "--port", str(port),
         "--data-dir", tempfile.mkdtemp(prefix="afm-slow-"), "--log-level", "warning"],
        env=env, stdout=sys.stderr,
    )  # fmt: skip
    readers: list[socket.socket] = []
    latencies: list[float] = []
    failures = 0
    by_phase: dict[str, list] = {"flood": [], "after": []}  # latency (s), None: failed
    front = contextlib.nullcontext()
    entered = False
    if args.front == "nginx":
        from bench._front import nginx_front

        front = nginx_front(port, free_port())

    try:
        if not wait_up(base):
            raise RuntimeError("server did not come up")
        target = port
        if args.front == "nginx":
            target = front.__enter__()[0]
            entered = True
            base = f"http://127.0.0.1:{target}/api/v1"
        rss0 = rss_mb(server.pid)
        prober = subprocess.Popen(
            [sys.executable, "-c", PROBE, base + "/health", str(args.probe_period)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(1.0)  # the prober is up
        peak_rss, peak_held = rss0, 0
        t0 = time.monotonic()
        for i in range(args.readers):
            s = slow_reader(target, f"127.0.0.{2 + i % args.addresses}")
            if s is not None:
                readers.append(s)
            if i % 250 == 249:
                peak_rss = max(peak_rss, rss_mb(server.pid))
                peak_held = max(peak_held, established(port))
        flood_s = time.monotonic() - t0
        t_after = time.monotonic()
        end = time.monotonic() + args.after
        while time.monotonic() < end:
            peak_rss = max(peak_rss, rss_mb(server.pid))
            peak_held = max(peak_held, established(port))
            time.sleep(0.5)
        prober.terminate()
        for line in prober.communicate(timeout=30)[0].splitlines():
            t, dt = json.loads(line)
            if dt is None:
                failures += 1
            else:
                latencies.append(dt)
            by_phase["flood" if t < t_after else "after"].append(dt)
        lat = sorted(latencies)
        refused = sum(closed(s) for s in readers) + (args.readers - len(readers))
        print(json.dumps({
            "readers": args.readers, "addresses": args.addresses, "front": args.front,
            "flood_s": round(flood_s, 2),
            "probes": len(lat) + failures, "probe_failures": failures,
            "health_p50_ms": round(1e3 * statistics.median(lat), 1) if lat else None,
            "health_p95_ms": round(1e3 * lat[int(0.95 * (len(lat) - 1))], 1) if lat else None,
            "health_max_ms": round(1e3 * lat[-1], 1) if lat else None,
            "by_phase": {k: {"probes": len(v), "failures": sum(x is None for x in v),
                             "max_ms": round(1e3 * max((x for x in v if x is not None),
                                                        default=float("nan")), 1)}
                         for k, v in by_phase.items()},
            "server_connections_peak": peak_held,
            "readers_closed_by_server": refused,
            "server_rss_mb": {"before": round(rss0), "peak": round(peak_rss),
                              "end": round(rss_mb(server.pid))},
        }, indent=2))  # fmt: skip
    finally:
        for s in readers:
            s.close()
        if entered:
            front.__exit__(None, None, None)
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    main()
