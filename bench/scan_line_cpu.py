"""CPU time the server spends per scan line while the twin scans in real time, this tree
against a baseline commit, in one run.

Each measurement is a fresh process (``python bench/scan_line_cpu.py --child``) that builds
the app (:func:`server.app.create_app`: the in-process twin, a temporary data directory,
speed factor 1 — real time, as in the lab), starts a ``--rate`` Hz scan, lets it settle, and
then reads the process's CPU time (``time.process_time``: every thread, the scanner's
worker and the stream's encoder included) over ``--seconds`` of scanning, with one
``/stream`` reader attached (the dashboard's). The baseline is the tree of ``--baseline``
(default e63771d, main before stop 25), extracted with ``git archive`` into a temporary
directory and run with that directory first on ``PYTHONPATH``. One uncounted run of each
tree fills its numba cache; then rounds alternate the two trees; the machine drifts, so the report is the median of each and their ratio.

    .venv/bin/python bench/scan_line_cpu.py [--rounds 3] [--seconds 6] [--rate 150]
                                             [--baseline REV]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(seconds: float, rate: float) -> dict:
    os.environ["AFM_SPEED_FACTOR"] = "1"
    os.environ["AFM_DATA_DIR"] = tempfile.mkdtemp(prefix="afmtune-linecpu-")
    from fastapi.testclient import TestClient

    from server.app import create_app

    app = create_app()
    got = {"messages": 0}
    with TestClient(app) as c:
        c.patch("/api/v1/scan", json={"scan_rate_hz": rate}).raise_for_status()
        c.post("/api/v1/scan/start").raise_for_status()
        stop = threading.Event()

        def read() -> None:
            with c.websocket_connect("/api/v1/stream") as ws:
                while not stop.is_set():
                    ws.receive_text()
                    got["messages"] += 1

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        time.sleep(2.0)  # the first frame's set-up (calibration, the sample) is not a line
        n0 = c.get("/api/v1/scan").json()["lines_run"]
        t0, w0 = time.process_time(), time.perf_counter()
        time.sleep(seconds)
        n1 = c.get("/api/v1/scan").json()["lines_run"]
        t1, w1 = time.process_time(), time.perf_counter()
        stop.set()
        c.post("/api/v1/scan/stop")
    lines = n1 - n0
    return {
        "lines": lines,
        "lines_per_s": round(lines / (w1 - w0), 1),
        "cpu_us_per_line": round((t1 - t0) / max(lines, 1) * 1e6, 1),
        "cpu_pct_of_a_core": round(100 * (t1 - t0) / (w1 - w0), 1),
    }


def run_tree(tree: Path, seconds: float, rate: float) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    env["PYTHONPATH"] = str(tree)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "scan_line_cpu.py"),
            "--child",
            "--seconds",
            str(seconds),
            "--rate",
            str(rate),
        ],  # fmt: skip
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--rate", type=float, default=150.0)
    ap.add_argument("--baseline", default="e63771d")
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.seconds, args.rate)))
        return 0
    with tempfile.TemporaryDirectory(prefix="afmtune-baseline-") as tmp:
        base = Path(tmp)
        archive = subprocess.run(
            ["git", "archive", "--format=tar", args.baseline],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
        tar_path = base / "tree.tar"
        tar_path.write_bytes(archive)
        with tarfile.open(tar_path) as tf:
            tf.extractall(base / "tree", filter="data")
        trees = {"this tree": ROOT, f"baseline {args.baseline}": base / "tree"}
        rows: dict[str, list[dict]] = {k: [] for k in trees}
        for tree in trees.values():  # not counted: numba compiles into a fresh tree's cache
            run_tree(tree, 1.0, args.rate)
        for _ in range(args.rounds):
            for name, tree in trees.items():
                rows[name].append(run_tree(tree, args.seconds, args.rate))
    summary = {
        name: {
            "median_cpu_us_per_line": statistics.median(r["cpu_us_per_line"] for r in rs),
            "median_cpu_pct_of_a_core": statistics.median(r["cpu_pct_of_a_core"] for r in rs),
            "median_lines_per_s": statistics.median(r["lines_per_s"] for r in rs),
            "runs": rs,
        }
        for name, rs in rows.items()
    }
    this, base_name = "this tree", f"baseline {args.baseline}"
    ratio = summary[this]["median_cpu_us_per_line"] / summary[base_name]["median_cpu_us_per_line"]
    print(
        json.dumps(
            {
                "benchmark": "scan_line_cpu",
                "scan_rate_hz": args.rate,
                "seconds_per_run": args.seconds,
                "rounds": args.rounds,
                **summary,
                "ratio_cpu_per_line_this_over_baseline": round(ratio, 3),
                "load_avg_1m": round(os.getloadavg()[0], 2),
                "cpus": os.cpu_count(),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
