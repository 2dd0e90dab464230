"""3-axis twin (x twin + z constant-force loop): speed and the z figures of issue 21.

Prints one JSON object:

* per line rate (150 Hz with x by inversion, 300 Hz with x by ILC; 2.4 µm, the collagen
  sample): the z certificate of the tuned loop (:func:`afmcore.zaxis.tune.tune_z` on the
  frame's height spectrum, ≥ 5 dB / 30°, z bandwidth ≥ ¼ f_z; set point 1.2 × the
  certified minimum), and per feedforward mode ("none", "coupling", "previous_line",
  "both") the force error max/rms (nN), contact lost, height error, on one frame each (the
  same x twin seed, so the same x motion and sample);
* ``150_hz_no_bandwidth_floor``: the same at 150 Hz with the tuner's bandwidth floor off
  (its objective alone: the smallest force-error bound);
* ``speed``: simulated scan time / wall time of a warm full 256-line 150 Hz frame (x twin
  + z loop + "both" feedforward + per-line images), median of ``REPEATS``, beside the x
  twin alone (same frame, no z) and beside the **baseline** — the z engine of commit
  ``bench/_zaxis_baseline.BASELINE_COMMIT`` (3c918ac, before the frame path reused its
  buffers), loaded from git into the same process — run interleaved (baseline, today,
  x alone, baseline, …) so that load on the shared cores hits all three alike (another
  baseline commit: ``ZAXIS_BASELINE=<commit>``); the frames of both compared: bit for bit
  (``first_frames_identical_…``), by their largest relative difference (today's kernel
  contracts FMAs: rounding level, ``first_frame_within_1e-9_rel_of_baseline``) and by the
  same counters and stopped lines; and today's with the x twin in a worker thread
  (``x_ahead``: x and z on two cores); with the 1-minute load average; the same frames'
  medians by the thread's CPU time (``*_cpu``: what other processes on the shared cores
  add less to — the wall figures are the goal's, the CPU figures the comparable ones);
  ``per_line_cpu_us``: a frame's CPU time per line by part (the x twin's lines — today's
  read per compiled batch, ``TwinScanner.scan_frame_blocks``, ``x_kernel`` the compiled
  batches inside them — the z kernel call(s), the feedforward's inverse filter, the
  rest: the frame loop's Python), today's and the baseline's; ``*_ns_per_sample``:
  today's compiled x and z loops per sample;
* ``analysis``: the z loop analysis per call beside the x axis's (a gain move each call,
  the same afmcore.loop_analysis on each axis's default grid).

Not a test (no timed assertions).   PYTHONPATH=. python bench/zaxis_speed.py [--speed-only]
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from afmcore.jsonout import dumps_text  # NaN/∞ → null, NumPy native
from afmcore.twin.scanner import TwinScanner
from afmcore.zaxis.loop import ZLoopSettings
from afmcore.zaxis.physics import ZTwinParams
from afmcore.zaxis.sim import ConstantForceScan, ZEngine
from afmcore.zaxis.tune import frame_spectrum, tune_z, z_certificate

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/_zaxis_baseline

MODES = ("none", "coupling", "previous_line", "both")
KEYS = ("force_error_max_nN", "force_error_rms_nN", "contact_lost_samples",
        "height_error_rms_nm", "stopped_lines", "diverged", "counts")  # fmt: skip


def _xs(rate, mode, pixels):
    return TwinScanner(mode=mode, scan_rate_hz=rate, imaging=False, seed=1, pixels=pixels)


def figures(p, rate, mode, pixels, min_bw=0.25):
    xs = _xs(rate, mode, pixels)
    spec = frame_spectrum(xs.sample(), xs.scan, p.coupling.ratio)
    tuned = tune_z(p, spec, setpoint_nm=20.0, min_bandwidth_frac=min_bw)
    sp = math.ceil(1.2 * tuned.certificate["min_setpoint_nm"])
    cert = z_certificate(p, tuned.design, spec, sp)
    res = {"x_mode": mode, "pixels": pixels, "certificate": cert}
    for ff in MODES:
        eng = ZEngine(p, ZLoopSettings(tuned.design, setpoint_nm=sp, feedforward=ff))
        m = ConstantForceScan(_xs(rate, mode, pixels), eng).scan_frame().metrics
        res[ff] = {k: m[k] for k in KEYS}
    res["both_over_none_force_error_max"] = (
        res["both"]["force_error_max_nN"] / res["none"]["force_error_max_nN"]
    )
    return res, tuned.design, sp


REPEATS = 7
ROUNDS = 9  # of the analysis comparison (interleaved z, x, z, …)


def analysis_speed(p, design, calls: int = 40) -> dict:
    """The z loop analysis against the x axis's, per call (ms, median of ``ROUNDS``
    rounds, wall and thread CPU time): a K_I move of the z loop (a new loop shape every
    call) on the z plant, and a K_P move of the paper's x loop on Eq. 1 — the same
    analysis (afmcore.loop_analysis) on each axis's default grid, interleaved."""
    from dataclasses import replace as _r

    from afmcore.feedback import paper_design
    from afmcore.loop_analysis import analyze_loop
    from afmcore.models import paper_scanner_model
    from afmcore.zaxis.loop import analyze_z_loop

    gx = paper_scanner_model()
    dx = paper_design()
    fx = np.geomspace(1.0, 1e4, 2000)
    tz, tx, cz, cx = [], [], [], []
    for r in range(ROUNDS):
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(calls):
            pid = _r(design.pid, ki=design.pid.ki * (1 + 1e-3 * (i + r * calls + 1)))
            analyze_z_loop(p, _r(design, pid=pid))
        tz.append((time.perf_counter() - t0) / calls)
        cz.append((time.thread_time() - c0) / calls)
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(calls):
            pid = _r(dx.pid, kp=dx.pid.kp * (1 + 1e-3 * (i + r * calls + 1)))
            analyze_loop(gx, _r(dx, pid=pid), freq_hz=fx)
        tx.append((time.perf_counter() - t0) / calls)
        cx.append((time.thread_time() - c0) / calls)
    return {
        "z_ms_per_call": 1e3 * float(np.median(tz)),
        "x_ms_per_call": 1e3 * float(np.median(tx)),
        "z_over_x": float(np.median(tz) / np.median(tx)),
        "z_cpu_ms_per_call": 1e3 * float(np.median(cz)),
        "x_cpu_ms_per_call": 1e3 * float(np.median(cx)),
        "z_over_x_cpu": float(np.median(cz) / np.median(cx)),
        "rounds": ROUNDS,
        "z_grid_points": 1500,
        "x_grid_points": 2000,
    }


def _timed(fn, acc: dict, key: str):
    """``fn`` adding its thread CPU time to ``acc[key]``."""

    def wrapped(*a, **k):
        t0 = time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            acc[key] = acc.get(key, 0.0) + time.thread_time() - t0

    return wrapped


def _timed_lines(gen_fn, acc: dict, key: str):
    """A generator function whose ``next`` calls add their thread CPU time to
    ``acc[key]`` (the x twin's share of a frame: each line it yields)."""

    def wrapped(*a, **k):
        it = gen_fn(*a, **k)
        while True:
            t0 = time.thread_time()
            try:
                item = next(it)
            except StopIteration:
                acc[key] = acc.get(key, 0.0) + time.thread_time() - t0
                return
            acc[key] = acc.get(key, 0.0) + time.thread_time() - t0
            yield item

    return wrapped


def _one_frame(scan, hooks) -> dict:
    """One frame of ``scan`` with ``hooks`` timed: thread CPU µs per line by part."""
    acc: dict = {}
    saved = [(m, a, getattr(m, a)) for m, a in hooks.values()]
    try:
        for name, (m, a) in hooks.items():
            setattr(m, a, _timed(getattr(m, a), acc, name))
        # the x twin's lines: per batch (scan_frame_blocks) where the frame path reads
        # them so, else per line (the baseline's scan_frame)
        blocks = hasattr(sys.modules[type(scan).__module__], "_x_chunks")
        x_attr = "scan_frame_blocks" if blocks else "scan_frame"
        bound = getattr(type(scan.x), x_attr).__get__(scan.x)
        setattr(scan.x, x_attr, _timed_lines(bound, acc, "x"))
        t0 = time.thread_time()
        fr = scan.scan_frame()
        acc["total"] = time.thread_time() - t0
    finally:
        for m, a, f in saved:
            setattr(m, a, f)
        scan.x.__dict__.pop(x_attr, None)
    # parts named "x_…" run inside the x twin's lines (already in "x")
    acc["rest"] = acc["total"] - sum(
        v for k, v in acc.items() if k != "total" and not k.startswith("x_")
    )
    return {k: 1e6 * v / fr.topography_nm.shape[0] for k, v in acc.items()}


def breakdown(cases: dict, frames: int = 7) -> dict:
    """Per-line thread CPU time (µs) of a frame by part, for each case (name → (scan,
    hooks)): ``x`` (the x twin's lines), each hook (name → (module, attribute): the
    function timed where the frame path looks it up), ``rest`` (the frame loop's own
    Python: total minus the parts); frames of the cases interleaved, medians over
    ``frames``. Timing adds ~1 µs per hooked call."""
    per: dict = {name: [] for name in cases}
    for _ in range(frames):
        for name, (scan, hooks) in cases.items():
            per[name].append(_one_frame(scan, hooks))
    return {
        name: {k: round(float(np.median([d[k] for d in rows])), 2) for k in rows[0]}
        for name, rows in per.items()
    }


def speed(p, design, sp):
    from _zaxis_baseline import BASELINE_COMMIT, load_baseline

    commit = os.environ.get("ZAXIS_BASELINE", BASELINE_COMMIT)
    base = load_baseline(commit)
    settings = ZLoopSettings(design, setpoint_nm=sp, feedforward="both")
    xs = _xs(150.0, "inv", 256)
    scan = ConstantForceScan(xs, ZEngine(p, settings, rng=np.random.default_rng(4)))
    xs_b = _xs(150.0, "inv", 256)
    scan_b = base.ConstantForceScan(xs_b, base.ZEngine(p, settings, rng=np.random.default_rng(4)))
    fr = scan.scan_frame()  # warm: compiles / loads the caches, generates the sample
    fr_b = scan_b.scan_frame()
    identical = bool(
        np.array_equal(fr.topography_nm, fr_b.topography_nm)
        and np.array_equal(fr.force_error_nn, fr_b.force_error_nn)
        and fr.metrics == fr_b.metrics
        and fr.per_line == fr_b.per_line
    )
    # today's kernel contracts a·b + c into FMAs (afmcore.zaxis.kernel.FMA_ONLY): the
    # frames then differ from the baseline's at rounding level only
    rel_diff = {
        name: float(
            np.max(np.abs(getattr(fr, name) - getattr(fr_b, name)))
            / np.max(np.abs(getattr(fr_b, name)))
        )
        for name in ("topography_nm", "force_error_nn")
    }
    scan_a = ConstantForceScan(
        _xs(150.0, "inv", 256), ZEngine(p, settings, rng=np.random.default_rng(4)), x_ahead=True
    )
    fr_a = scan_a.scan_frame()
    identical = identical and bool(np.array_equal(fr.topography_nm, fr_a.topography_nm))
    xz, xb, xo, xa = [], [], [], []
    cz, cb, co = [], [], []  # thread CPU time: what the load on the shared cores adds less to
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        scan_a.scan_frame()
        xa.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.thread_time()
        scan_b.scan_frame()
        xb.append(time.perf_counter() - t0)
        cb.append(time.thread_time() - c0)
        t0, c0 = time.perf_counter(), time.thread_time()
        fr = scan.scan_frame()
        xz.append(time.perf_counter() - t0)
        cz.append(time.thread_time() - c0)
        t0, c0 = time.perf_counter(), time.thread_time()
        for _line in xs.scan_frame():
            pass
        xo.append(time.perf_counter() - t0)
        co.append(time.thread_time() - c0)
    scan_s = fr.topography_nm.shape[0] / fr.line_rate_hz
    n_line = round(p.sample_rate_hz / fr.line_rate_hz)
    runs = (("now", xz), ("baseline", xb), ("x", xo), ("ahead", xa))
    med = {k: float(np.median(v)) for k, v in runs}
    cpu = {k: float(np.median(v)) for k, v in (("now", cz), ("baseline", cb), ("x", co))}
    from afmcore.twin import engine as twin_engine
    from afmcore.zaxis import kernel as kern
    from afmcore.zaxis.feedforward import FeedforwardState

    bfe = sys.modules[base.__name__.rsplit(".", 1)[0] + ".feedforward"]
    per_line_us = breakdown(
        {
            "now": (
                scan,
                {
                    "z_kernel": (kern, "frame_line"),
                    "ff_inverse": (FeedforwardState, "_inv"),
                    "x_kernel": (twin_engine, "run_lines"),  # the x twin's compiled batches
                },
            ),
            "baseline": (
                scan_b,
                {
                    "z_kernel": (base.K, "frame_line"),
                    "ff_inverse": (bfe.FeedforwardState, "_inv"),
                    "x_kernel": (twin_engine, "run_lines"),
                }
                if hasattr(base.K, "frame_line")  # a baseline with the frame path
                else {
                    "z_kernel": (base.K, "run_z"),
                    "ff_inverse": (bfe, "inverse_drive_v"),
                    "sampling": (base.K, "surface_line"),
                    "images": (base.K, "bin_images"),
                },
            ),
        }
    )
    return {
        "scan_s": scan_s,
        "repeats": REPEATS,
        "baseline": f"z engine of commit {commit} (afmcore/zaxis/kernel, "
        "feedforward, sim), same process, interleaved",
        "first_frames_identical_to_baseline_and_x_ahead": identical,
        "first_frame_max_rel_diff_to_baseline": rel_diff,
        # rounding-level only: 1e-9 is a million times the 1e-15 FMA/ordering differences
        # and far below one ADC/DAC step (~3e-4 V), which a flipped quantization would show
        "first_frame_within_1e-9_rel_of_baseline": max(rel_diff.values()) <= 1e-9,
        "first_frame_same_metrics_counts_as_baseline": {
            k: fr.metrics[k] == fr_b.metrics[k]
            for k in ("contact_lost_samples", "stopped_lines", "counts")
        },
        "wall_s_median": med["now"],
        "wall_s_median_baseline": med["baseline"],
        "realtime_factor_3axis": scan_s / med["now"],
        "realtime_factor_3axis_baseline": scan_s / med["baseline"],
        "speedup_over_baseline": med["baseline"] / med["now"],
        "realtime_factor_3axis_x_ahead": scan_s / med["ahead"],
        "realtime_factor_x_only": scan_s / med["x"],
        "z_share_of_wall": (med["now"] - med["x"]) / med["now"],
        "cpu_s_median": cpu["now"],
        "cpu_s_median_baseline": cpu["baseline"],
        "realtime_factor_3axis_cpu": scan_s / cpu["now"],
        "realtime_factor_3axis_cpu_baseline": scan_s / cpu["baseline"],
        "realtime_factor_x_only_cpu": scan_s / cpu["x"],
        "per_line_cpu_us": per_line_us,
        # the compiled loops per sample (thread CPU time): what is left of x and z
        "samples_per_line": n_line,
        "x_kernel_ns_per_sample": 1e3 * per_line_us["now"]["x_kernel"] / n_line,
        "z_kernel_ns_per_sample": 1e3 * per_line_us["now"]["z_kernel"] / n_line,
        "load_average_1min": os.getloadavg()[0],
    }


def main() -> None:
    p = ZTwinParams()
    out = {}
    if "--speed-only" in sys.argv:  # the design of the 150 Hz figures, without them
        xs = _xs(150.0, "inv", 256)
        tuned = tune_z(p, frame_spectrum(xs.sample(), xs.scan, p.coupling.ratio), 20.0)
        sp = math.ceil(1.2 * tuned.certificate["min_setpoint_nm"])
        res = {"speed": speed(p, tuned.design, sp), "analysis": analysis_speed(p, tuned.design)}
        print(dumps_text(res, indent=True))
        return
    out["150_hz"], design, sp = figures(p, 150.0, "inv", 256)
    out["300_hz"], _, _ = figures(p, 300.0, "ilc", 128)
    out["150_hz_no_bandwidth_floor"], _, _ = figures(p, 150.0, "inv", 256, min_bw=0.0)
    out["speed"] = speed(p, design, sp)
    out["analysis"] = analysis_speed(p, design)
    print(dumps_text(out, indent=True))


if __name__ == "__main__":
    main()
