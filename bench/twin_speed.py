"""Digital-twin speed: scanner seconds per wall second for a full streaming frame.

Workload (issue 3): one 256-line frame at a 150 Hz line rate (256 × 667 samples = 1.71 s
of scanner time) sampled at 100 kHz, in the inversion-based mode (notch + PID feedback
and optimal-inverse feedforward) with hysteresis, creep, noise, converters and
constant-height imaging of the collagen sample — consumed line by line through
``TwinScanner.scan_frame()``, exactly as a server would.

``realtime_factor`` is the median over several runs, after a warm-up run that compiles
(or loads from numba's cache) the loop; ``kernel_only_realtime_factor`` times the compiled
loop over the same samples in one call (what per-line Python costs is the difference);
``load_average_1min`` tells whether other work shared the machine. In the same run, python-control's
``forced_response`` simulates the *linear* closed loop alone (x̂_ref and u_ff in, x̂ out;
no hysteresis, noise or imaging) over the same time grid; ``ratio`` is its wall time over
the twin's.

Usage: ``python bench/twin_speed.py [--json] [--runs N]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np


def _twin_runs(runs: int) -> dict:
    from afmcore.twin import TwinScanner

    sc = TwinScanner(mode="inv", scan_size_um=2.4, scan_rate_hz=150.0, pixels=256, seed=0)
    t0 = time.perf_counter()
    for _ in sc.scan_frame():  # warm-up: compile/load, sample, calibration, inverse
        pass
    warm = time.perf_counter() - t0
    n_lines = 256
    n_per_line = sc.scan.samples_per_line
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for line in sc.scan_frame():
            _ = line.deflection_row_v
        walls.append(time.perf_counter() - t0)
    fs = sc.fs
    scanner_s = n_lines * n_per_line / fs
    fr = sc.last_frame
    # the compiled loop alone over the same samples in one call (no per-line Python)
    cfg = sc._line_config()
    eng = sc.engine
    xo = np.tile(cfg.x_opt, n_lines)
    uf = np.tile(cfg.u_ff, n_lines)
    kernel = []
    for _ in range(runs):
        t0 = time.perf_counter()
        eng.run_unchecked(xo, uf, True, 0.0, len(xo) // 2, n_lines)
        kernel.append(time.perf_counter() - t0)
    return {
        "samples": n_lines * n_per_line,
        "samples_per_line": n_per_line,
        "line_rate_hz": sc.scan.line_rate_hz,
        "scanner_time_s": scanner_s,
        "warmup_s": warm,
        "wall_s_runs": walls,
        "wall_s_median": statistics.median(walls),
        "realtime_factor": scanner_s / statistics.median(walls),
        "ns_per_sample": 1e9 * statistics.median(walls) / (n_lines * n_per_line),
        "kernel_only_realtime_factor": scanner_s / statistics.median(kernel),
        "frame_e_max_pct": fr.metrics["e_max_pct"],
        "frame_distortion_nrmse": fr.distortion["nrmse"],
        "_scanner": sc,
    }


def _python_control(sc, runs: int) -> dict:
    import control

    from afmcore.inversion import InversionWeights, optimal_inverse
    from afmcore.trajectory import triangle_wave

    prof = sc.profile
    design = sc.design
    n = sc.scan.samples_per_line
    fs = sc.fs
    inv = optimal_inverse(
        triangle_wave(n, 2.4), fs, prof.scanner.g_position, InversionWeights(cutoff_hz=650.0)
    )
    r = np.tile(inv.x_ref_v, 256)
    u_ff = np.tile(inv.u_opt_v, 256)
    t = np.arange(len(r)) / fs
    g = control.ss(prof.scanner.g_sensor.to_control())
    k = control.ss(design.to_control())
    cl_r = control.feedback(g * k, 1)  # x̂_ref → x̂
    cl_ff = control.feedback(g, k)  # u_ff → x̂
    walls = []
    y = None
    for _ in range(runs):
        t0 = time.perf_counter()
        y = (
            control.forced_response(cl_r, T=t, U=r).outputs
            + control.forced_response(cl_ff, T=t, U=u_ff).outputs
        )
        walls.append(time.perf_counter() - t0)
    # sanity: the linear closed loop tracks x̂_ref over the last line
    last = slice(len(r) - n, len(r))
    err = float(np.max(np.abs(np.asarray(y)[last] - r[last])) / np.ptp(r))
    return {
        "wall_s_runs": walls,
        "wall_s_median": statistics.median(walls),
        "linear_last_line_error_frac": err,
        "control_version": control.__version__,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--runs", type=int, default=5, help="timed twin frames (median)")
    ap.add_argument("--control-runs", type=int, default=1, help="timed forced_response runs")
    args = ap.parse_args(argv)
    tw = _twin_runs(max(1, args.runs))
    sc = tw.pop("_scanner")
    pc = _python_control(sc, max(1, args.control_runs))
    out = {
        "workload": {
            "frame_lines": 256,
            "line_rate_hz": tw["line_rate_hz"],
            "sample_rate_hz": sc.fs,
            "mode": "inv (notch + PID feedback + optimal-inverse feedforward)",
            "hysteresis": True,
            "imaging": True,
        },
        **{k: v for k, v in tw.items() if k != "line_rate_hz"},
        "python_control_forced_response_s": pc["wall_s_median"],
        "python_control": pc,
        "ratio": pc["wall_s_median"] / tw["wall_s_median"],
        "goal_realtime_factor": 200.0,
        "first_bar_realtime_factor": 50.0,
        "meets_goal": tw["realtime_factor"] >= 200.0,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"twin: {tw['scanner_time_s']:.3f} s of scanner time in "
            f"{tw['wall_s_median'] * 1e3:.1f} ms (median of {len(tw['wall_s_runs'])}) → "
            f"realtime_factor {tw['realtime_factor']:.0f}× "
            f"({tw['ns_per_sample']:.1f} ns/sample)"
        )
        print(
            f"compiled loop alone: {tw['kernel_only_realtime_factor']:.0f}×; "
            f"1-min load average {out['load_average_1min']}"
        )
        print(
            f"python-control forced_response (linear loop only): "
            f"{pc['wall_s_median']:.2f} s → twin is {out['ratio']:.0f}× faster"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
