"""Where a controller write's time goes on the server, stage by stage, while a scan runs.

It builds the real app (:func:`server.app.create_app`, a temporary data dir, real time),
serves it with uvicorn on a free loopback port in a thread of this process (the options of
``afmtune serve``), wraps the stages of a write in ``time.perf_counter`` spans (the ASGI
middlewares, the route, the gate's steady-state evaluation, the switch-transient check,
the margin policy, the store write, the commit and broadcast, the audit views and entry,
the answer's encoding) and then sends ``--n`` ``PUT /controller`` requests, K_C alternating
between 10^−0.3 and 10^−0.1 as the dashboard benchmark's clicks do (``--fresh``: a new K_C
on every write, as a drag makes them: nothing cached serves it), ``--pause`` s apart,
while a ``--rate`` Hz scan runs, with ``--watchers`` stream clients reading ``/stream``.

Prints JSON: per stage the calls and the median/p95 ms (inclusive: a stage's time includes
the stages it calls; the nesting is in the name, ``a > b``), and the client's round trip.
A stage the tree under test lacks is left out, so the same script measures an older tree
(``PYTHONPATH=OLD_TREE python bench/write_stages.py``).

    .venv/bin/python bench/write_stages.py [--n 60] [--rate 150] [--watchers 1] [--fresh]
"""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

if __name__ == "__main__" and not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: (label, module, attribute path): the stages wrapped, outermost first
STAGES = [
    ("mw host check", "server.security", "HostCheckMiddleware.__call__"),
    ("mw origin check", "server.security", "OriginCheckMiddleware.__call__"),
    ("mw audit (whole)", "server.audit", "AuditMiddleware.__call__"),
    ("mw audit > views", "server.audit", "views"),
    ("mw audit > diff", "server.audit", "diff"),
    ("mw audit > AuditLog.add", "server.audit", "AuditLog.add"),
    ("mw heavy-read lane", "server.heavyreads", "HeavyReadLane.__call__"),
    ("fastapi solve_dependencies", "fastapi.routing", "solve_dependencies"),
    ("fastapi run_endpoint_function", "fastapi.routing", "run_endpoint_function"),
    ("route > to the pool and back", "server.routers.controller", "run_in_threadpool"),
    ("fastapi serialize_response", "fastapi.routing", "serialize_response"),
    ("auth authenticate", "server.security", "authenticate"),
    ("control lock check_write", "server.control", "ControlLock.check_write"),
    ("route _applied", "server.routers.controller", "_applied"),
    ("route > Live.apply_controller", "server.live", "Live.apply_controller"),
    ("route > apply > evaluate (gate)", "server.live", "evaluate"),
    ("route > apply > evaluate > analyze", "server.safety", "analyze"),
    ("route > apply > evaluate > reference_reason", "server.safety", "reference_reason"),
    ("route > apply > evaluate > predict_tracking", "server.safety", "predict_tracking"),
    ("route > apply > switch_reason", "server.live", "switch_reason"),
    ("route > apply > switch_transient", "afmcore.twin.switch", "switch_transient"),
    ("route > apply > store write", "server.live", "Live._write_and_commit"),
    ("route > apply > commit+broadcast", "server.live", "Live._commit"),
    ("route > apply > policy", "server.live", "Live.policy"),
    ("route > apply > analysis_body", "server.live", "analysis_body"),
    ("encode answer (JsonOut.render)", "server.errors", "JsonOut.render"),
]

SPANS: dict[str, list[float]] = defaultdict(list)
#: the PUT being measured: its start (perf_counter) and the (label, edge, ms since start)
#: marks of the stages it ran (requests are sequential)
CURRENT: dict | None = None
TIMELINES: list[list[tuple[str, str, float]]] = []


def _mark(label: str, edge: str, t: float) -> None:
    cur = CURRENT
    if cur is not None:
        cur["marks"].append((label, edge, (t - cur["t0"]) * 1e3))


#: frames per sampled stack (--depth)
DEPTH = 3
#: the thread's CPU time of the synchronous stages (ms): what they cost on an idle machine
CPU: dict[str, list[float]] = defaultdict(list)


def _wrap(label: str, fn):
    if inspect.iscoroutinefunction(fn):

        @functools.wraps(fn)
        async def awrapper(*a, **kw):
            t0 = time.perf_counter()
            _mark(label, "start", t0)
            try:
                return await fn(*a, **kw)
            finally:
                t1 = time.perf_counter()
                _mark(label, "end", t1)
                SPANS[label].append((t1 - t0) * 1e3)

        return awrapper

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        t0, c0 = time.perf_counter(), time.thread_time()
        _mark(label, "start", t0)
        try:
            return fn(*a, **kw)
        finally:
            t1 = time.perf_counter()
            _mark(label, "end", t1)
            SPANS[label].append((t1 - t0) * 1e3)
            CPU[label].append((time.thread_time() - c0) * 1e3)

    return wrapper


def _hop(label: str, fn):
    """Wrap a "run ``func`` in a thread" helper: the time from the call until ``func``
    starts on its thread (the hop's queueing and GIL wait), under ``label``."""

    @functools.wraps(fn)
    async def hop(func, *a, **kw):
        t0 = time.perf_counter()

        def timed(*aa, **kk):
            SPANS[label].append((time.perf_counter() - t0) * 1e3)
            return func(*aa, **kk)

        return await fn(timed, *a, **kw)

    return hop


#: (label, module, attribute) of the thread hops measured
HOPS = [
    ("hop: threadpool (route, sync deps) start delay", "fastapi.routing", "run_in_threadpool"),
    ("hop: threadpool (sync deps) start delay", "fastapi.dependencies.utils", "run_in_threadpool"),
    ("hop: asyncio.to_thread start delay", "asyncio", "to_thread"),
]


def install_spans() -> list[str]:
    """Wrap every stage found; the labels of those this tree lacks."""
    missing = []
    for label, mod_name, attr in HOPS:
        mod = importlib.import_module(mod_name)
        if hasattr(mod, attr):
            setattr(mod, attr, _hop(label, getattr(mod, attr)))
    for label, mod_name, attr in STAGES:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            missing.append(label)
            continue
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


def timeline(timelines: list[list[tuple[str, str, float]]]) -> list[str]:
    """The median time (ms since the request reached the app) of each stage's first start
    and last end, in order: where in a PUT the time goes, between the stages too."""
    starts, ends = defaultdict(list), defaultdict(list)
    for marks in timelines:
        first, last = {}, {}
        for label, edge, t in marks:
            if edge == "start":
                first.setdefault(label, t)
            else:
                last[label] = t
        for label, t in first.items():
            starts[label].append(t)
        for label, t in last.items():
            ends[label].append(t)
    rows = []
    for label in starts:
        a = statistics.median(starts[label])
        b = statistics.median(ends[label]) if ends.get(label) else float("nan")
        rows.append((a, f"{a:8.2f} → {b:8.2f}  {label}"))
    return [r for _, r in sorted(rows)]


class Sampler(threading.Thread):
    """A poor man's sampling profiler: every ``interval_s`` the innermost frames of every
    other thread (``sys._current_frames``), counted per thread name and per frame (the
    innermost two frames of the project or a package, "file:line func")."""

    def __init__(self, interval_s: float) -> None:
        super().__init__(name="sampler", daemon=True)
        self.interval_s = interval_s
        self.counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.totals: dict[str, int] = defaultdict(int)
        self._stop_ev = threading.Event()

    def run(self) -> None:
        names = {}
        while not self._stop_ev.wait(self.interval_s):
            for t in threading.enumerate():
                names[t.ident] = t.name
            for ident, frame in sys._current_frames().items():
                name = names.get(ident, str(ident))
                if name == "sampler":
                    continue
                self.totals[name] += 1
                stack = []
                f = frame
                while f is not None and len(stack) < DEPTH:
                    code = f.f_code
                    stack.append(f"{Path(code.co_filename).name}:{f.f_lineno} {code.co_name}")
                    f = f.f_back
                self.counts[name][" < ".join(stack)] += 1

    def stop(self) -> None:
        self._stop_ev.set()
        self.join(timeout=5)

    def report(self, top: int = 12) -> dict:
        out = {}
        for name, n in sorted(self.totals.items(), key=lambda kv: -kv[1]):
            c = self.counts[name]
            out[name] = {
                "samples": n,
                "top": [f"{k}: {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1])[:top]],
            }
        return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _q(v: list[float], q: float) -> float:
    s = sorted(v)
    k = (len(s) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def _summary(v: list[float], cpu: list[float] | None = None) -> dict:
    out = {
        "calls": len(v),
        "p50_ms": round(statistics.median(v), 2),
        "p95_ms": round(_q(v, 0.95), 2),
        "mean_ms": round(statistics.fmean(v), 2),
    }
    if cpu:
        out["cpu_p50_ms"] = round(statistics.median(cpu), 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60, help="PUT /controller requests (default 60)")
    ap.add_argument("--rate", type=float, default=150.0, help="scan rate (Hz); 0: no scan")
    ap.add_argument("--watchers", type=int, default=1, help="clients reading /stream")
    ap.add_argument("--pause", type=float, default=0.25, help="seconds between writes")
    ap.add_argument(
        "--sample",
        type=float,
        default=0.0,
        help="also sample every thread's stack every SAMPLE s while the writes run and "
        "print where each thread was (0: off)",
    )
    ap.add_argument("--depth", type=int, default=3, help="frames per sampled stack")
    ap.add_argument(
        "--fresh",
        action="store_true",
        help="a new K_C on every write (log10 K_C stepping from -0.3 to -0.1), so no "
        "cached verdict or switch prediction serves it: a hand's drag; default: two "
        "values alternating, as the dashboard benchmark's clicks",
    )
    args = ap.parse_args(argv)
    global DEPTH
    DEPTH = args.depth

    import httpx
    import uvicorn

    missing = install_spans()
    from server.app import create_app
    from server.settings import ServerSettings

    data = tempfile.mkdtemp(prefix="afm-write-stages-")
    port = _free_port()
    os.environ.pop("AFM_API_TOKEN", None)
    settings = ServerSettings(data_dir=Path(data), port=port, speed_factor=1.0)
    app = create_app(settings)
    opts: dict = {}
    try:
        from server.httpserver import uvicorn_options

        opts = uvicorn_options(256)
    except ImportError:
        pass

    async def timed_app(scope, receive, send):  # the whole request, every middleware
        global CURRENT
        t0 = time.perf_counter()
        put = scope["type"] == "http" and scope["method"] == "PUT"
        if put:
            CURRENT = {"t0": t0, "marks": []}
        try:
            await app(scope, receive, send)
        finally:
            if put:
                SPANS["asgi total (PUT)"].append((time.perf_counter() - t0) * 1e3)
                TIMELINES.append(CURRENT["marks"])
                CURRENT = None

    config = uvicorn.Config(
        timed_app, host="127.0.0.1", port=port, log_level="warning", ws_per_message_deflate=False,
        interface="asgi3",
        **opts,
    )  # fmt: skip
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-loop", daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}/api/v1"
    client = httpx.Client(base_url=base, timeout=30)
    for _ in range(300):
        try:
            if client.get("/health").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    stop = threading.Event()
    watcher_msgs = [0] * args.watchers

    def watch(i: int) -> None:
        import websockets.sync.client as wsc

        with wsc.connect(f"ws://127.0.0.1:{port}/api/v1/stream") as ws:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.5)
                    watcher_msgs[i] += 1
                except TimeoutError:
                    pass

    watchers = [
        threading.Thread(target=watch, args=(i,), daemon=True) for i in range(args.watchers)
    ]
    for w in watchers:
        w.start()
    ctrl = client.get("/controller").json()
    if args.rate > 0:
        client.patch("/scan", json={"scan_rate_hz": args.rate}).raise_for_status()
        client.post("/scan/start").raise_for_status()
        time.sleep(2.0)  # let the scan run (and the first lines stream)
    # warm-up writes (first numba calls, caches of the two shapes)
    for kc in (10**-0.3, 10**-0.1):
        client.put("/controller", json={**ctrl, "kc": float(f"{kc:.4g}")})
    SPANS.clear()
    CPU.clear()
    TIMELINES.clear()
    rt, errors = [], 0
    sampler = Sampler(args.sample) if args.sample > 0 else None
    if sampler is not None:
        sampler.start()
    for i in range(args.n):
        if args.fresh:
            kc = float(f"{10 ** (-0.3 + 0.2 * (i + 0.5) / args.n):.6g}")
        else:
            kc = float(f"{10 ** (-0.3 if i % 2 == 0 else -0.1):.4g}")
        t0 = time.perf_counter()
        r = client.put("/controller", json={**ctrl, "kc": kc})
        rt.append((time.perf_counter() - t0) * 1e3)
        if r.status_code != 200:
            errors += 1
        time.sleep(args.pause)
    if sampler is not None:
        sampler.stop()
    state = client.get("/scan").json().get("state") if args.rate > 0 else None
    if args.rate > 0:
        client.post("/scan/stop")
    stop.set()
    for w in watchers:
        w.join(timeout=3)
    server.should_exit = True
    thread.join(timeout=30)
    out = {
        "benchmark": "write_stages",
        "tree": str(Path(importlib.import_module("server").__file__).resolve().parents[1]),
        "scan_rate_hz": args.rate or None,
        "scan_state_at_end": state,
        "watchers": args.watchers,
        "watcher_messages": watcher_msgs,
        "writes": args.n,
        "fresh_kc": args.fresh,
        "errors": errors,
        "client_roundtrip": _summary(rt),
        "stages": {
            label: _summary(SPANS[label], CPU.get(label))
            for label in ["asgi total (PUT)"] + [x[0] for x in STAGES + HOPS]
            if SPANS.get(label)
        },
        "stages_missing_in_tree": missing,
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    out["timeline_ms"] = timeline(TIMELINES)
    if sampler is not None:
        out["samples"] = sampler.report()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
