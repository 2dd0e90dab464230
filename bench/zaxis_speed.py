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
  twin alone (same frame, no z) and beside two earlier z engines loaded from git into the
  same process — the **baseline** (``bench/_zaxis_baseline.BASELINE_COMMIT``, 3c918ac,
  before the frame path reused its buffers; another: ``ZAXIS_BASELINE=<commit>``) and
  **main** (``MAIN_COMMIT``, 6a3dbbd: a compiled call per line, the feedforward FFT in
  scipy; another: ``ZAXIS_MAIN=<commit>``) — run interleaved (x ahead, main x ahead,
  baseline, main, today, x alone, …) so that load on the shared cores hits all alike;
  today's first frame against each: bit for bit (``first_frames_identical_…``), by the
  largest relative difference (≤ 1e-9 of the baseline: today's kernel contracts FMAs;
  ≤ 1e-12 of main: DUCC0's FFT in place of scipy's pocketfft) and by the same counters,
  contact lost and stopped lines. Three figures, labelled: the plain frame's **wall**
  time (x and z one after the other in the caller's thread), its **one-core CPU** time
  (``*_cpu``, ``cpu_us_per_line*``: the calling thread's CPU time, what the load on the
  shared cores adds less to) and, with the x twin in a worker thread (``x_ahead``: x
  plays block k + 1 while the z block call, holding no GIL, runs block k), the **wall**
  time on this 2-core machine — the goal's figure — with the process's CPU time (both
  threads) beside it; the 1-minute load average. ``per_line_cpu_us``: a frame's CPU time
  per line by part (the x twin's lines, read per compiled batch, ``x_kernel`` the
  compiled batches inside them; today's ``z_block`` the fused block calls — z loop,
  sampling, learning, images and the feedforward FFTs — main's and the baseline's
  ``z_kernel`` calls and ``ff_inverse``; the rest: the frame loop's Python);
  ``ff_fft_pair_cpu_us``: one compiled rfft → product → irfft of a line alone;
  ``*_ns_per_sample``: today's compiled x loop and z block per sample;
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
from afmcore.zaxis.sim import ConstantForceScan, ZEngine, second_core_free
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
        m = ConstantForceScan(_xs(rate, mode, pixels), eng, x_ahead=False).scan_frame().metrics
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
        mod = sys.modules[type(scan).__module__]
        blocks = hasattr(mod, "_x_blocks") or hasattr(mod, "_x_chunks")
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


def _spans(fn, out: list):
    """``fn`` appending the (start, end) wall times of each call to ``out``."""

    def wrapped(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            out.append((t0, time.perf_counter()))

    return wrapped


def ahead_overlap(scan, frames: int = 5) -> dict:
    """How much of the z side's compiled block calls (``kernel.frame_block``, the calling
    thread) ran while the x worker was inside its compiled batches
    (``afmcore.twin.engine.run_lines``), by wall time, over ``frames`` x-ahead frames:
    the overlap the released GIL allows (0 if one waited for the other; whether the two
    then run at once is the cores' matter: ``x_ahead_cpu_over_wall``)."""
    from afmcore.twin import engine as twin_engine
    from afmcore.zaxis import kernel as kern

    z_spans: list = []
    x_spans: list = []
    saved = (kern.frame_block, twin_engine.run_lines)
    kern.frame_block = _spans(saved[0], z_spans)
    twin_engine.run_lines = _spans(saved[1], x_spans)
    try:
        for _ in range(frames):
            scan.scan_frame()
    finally:
        kern.frame_block, twin_engine.run_lines = saved
    both = 0.0
    for a0, a1 in z_spans:
        for b0, b1 in x_spans:
            both += max(0.0, min(a1, b1) - max(a0, b0))
    z_total = sum(b - a for a, b in z_spans)
    x_total = sum(b - a for a, b in x_spans)
    return {
        "z_block_calls": len(z_spans),
        "x_batches": len(x_spans),
        "z_block_wall_s": z_total,
        "x_batch_wall_s": x_total,
        "overlap_wall_s": both,
        "share_of_x_batches_overlapped": both / x_total if x_total else 0.0,
    }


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


def _rel_diff(fr, fr_b) -> dict:
    """The largest difference of each image from the baseline's, relative to its largest
    value."""
    return {
        name: float(
            np.max(np.abs(getattr(fr, name) - getattr(fr_b, name)))
            / np.max(np.abs(getattr(fr_b, name)))
        )
        for name in ("topography_nm", "force_error_nn")
    }


def _same_counts(fr, fr_b) -> dict:
    return {
        k: fr.metrics[k] == fr_b.metrics[k]
        for k in ("contact_lost_samples", "stopped_lines", "counts")
    }


def _fft_pair_us(p, n: int, calls: int = 2000) -> float:
    """One compiled feedforward inverse (rfft → −G_opt product → irfft of ``n``
    samples, :func:`afmcore.zaxis.kernel.inverse_line`) called from Python: thread CPU
    µs per call, median of 5 rounds (in the frame it runs inside the block call)."""
    from afmcore.zaxis import kernel as kern
    from afmcore.zaxis.feedforward import FeedforwardState

    neg_g = FeedforwardState(p, "both").neg_filter(n)
    d = np.random.default_rng(0).normal(0.0, 30.0, n)
    out = np.empty(n)
    kern.inverse_line(d, neg_g, out)
    t = []
    for _ in range(5):
        c0 = time.thread_time()
        for _ in range(calls):
            kern.inverse_line(d, neg_g, out)
        t.append((time.thread_time() - c0) / calls)
    return 1e6 * float(np.median(t))


def speed(p, design, sp):
    from _zaxis_baseline import BASELINE_COMMIT, MAIN_COMMIT, load_baseline

    commit = os.environ.get("ZAXIS_BASELINE", BASELINE_COMMIT)
    main_commit = os.environ.get("ZAXIS_MAIN", MAIN_COMMIT)
    base = load_baseline(commit)
    base_m = load_baseline(main_commit)
    settings = ZLoopSettings(design, setpoint_nm=sp, feedforward="both")

    def engine(mod=None):
        return (mod or sys.modules[ZEngine.__module__]).ZEngine(
            p, settings, rng=np.random.default_rng(4)
        )

    xs = _xs(150.0, "inv", 256)
    scan = ConstantForceScan(xs, engine(), x_ahead=False)  # one core (the default decides)
    scan_b = base.ConstantForceScan(_xs(150.0, "inv", 256), engine(base))
    scan_m = base_m.ConstantForceScan(_xs(150.0, "inv", 256), engine(base_m))
    fr = scan.scan_frame()  # warm: compiles / loads the caches, generates the sample
    fr_b = scan_b.scan_frame()
    fr_m = scan_m.scan_frame()
    identical = bool(
        np.array_equal(fr.topography_nm, fr_b.topography_nm)
        and np.array_equal(fr.force_error_nn, fr_b.force_error_nn)
        and fr.metrics == fr_b.metrics
        and fr.per_line == fr_b.per_line
    )
    # today's kernel contracts a·b + c into FMAs (afmcore.zaxis.kernel.FMA_ONLY) and its
    # feedforward FFT is DUCC0's (rocket-fft) where main's was scipy.fft's pocketfft: the
    # frames differ from the baselines' at rounding level only
    rel_diff = _rel_diff(fr, fr_b)
    rel_diff_m = _rel_diff(fr, fr_m)
    scan_a = ConstantForceScan(_xs(150.0, "inv", 256), engine(), x_ahead=True)
    fr_a = scan_a.scan_frame()
    scan_am = base_m.ConstantForceScan(_xs(150.0, "inv", 256), engine(base_m), x_ahead=True)
    scan_am.scan_frame()
    ahead_identical = bool(
        np.array_equal(fr.topography_nm, fr_a.topography_nm)
        and np.array_equal(fr.force_error_nn, fr_a.force_error_nn)
        and fr.metrics == fr_a.metrics
    )
    # wall (perf_counter), the calling thread's CPU (thread_time) and, for x ahead, the
    # process's CPU (process_time: both threads)
    wall: dict = {k: [] for k in ("now", "baseline", "main", "x", "ahead", "ahead_main")}
    cpu: dict = {k: [] for k in ("now", "baseline", "main", "x")}
    cpu_ahead: dict = {"ahead": [], "ahead_main": []}
    z_thread: list = []  # x ahead: the calling thread's CPU time (the z side)
    for _ in range(REPEATS):
        for key, sc in (("ahead", scan_a), ("ahead_main", scan_am)):
            t0, c0, z0 = time.perf_counter(), time.process_time(), time.thread_time()
            sc.scan_frame()
            wall[key].append(time.perf_counter() - t0)
            cpu_ahead[key].append(time.process_time() - c0)
            if key == "ahead":
                z_thread.append(time.thread_time() - z0)
        for key, run in (
            ("baseline", scan_b.scan_frame),
            ("main", scan_m.scan_frame),
            ("now", scan.scan_frame),
            ("x", lambda: [None for _line in xs.scan_frame()]),
        ):
            t0, c0 = time.perf_counter(), time.thread_time()
            run()
            wall[key].append(time.perf_counter() - t0)
            cpu[key].append(time.thread_time() - c0)
    scan_s = fr.topography_nm.shape[0] / fr.line_rate_hz
    n_line = round(p.sample_rate_hz / fr.line_rate_hz)
    n_rows = fr.topography_nm.shape[0]
    med = {k: float(np.median(v)) for k, v in wall.items()}
    cpu_med = {k: float(np.median(v)) for k, v in cpu.items()}
    cpu_a = {k: float(np.median(v)) for k, v in cpu_ahead.items()}
    from afmcore.twin import engine as twin_engine
    from afmcore.zaxis import kernel as kern
    from afmcore.zaxis.feedforward import FeedforwardState

    def old_hooks(b):
        bfe = sys.modules[b.__name__.rsplit(".", 1)[0] + ".feedforward"]
        if hasattr(b.K, "frame_line"):  # a baseline with the per-line frame path
            return {
                "z_kernel": (b.K, "frame_line"),
                "ff_inverse": (bfe.FeedforwardState, "_inv"),
                "x_kernel": (twin_engine, "run_lines"),
            }
        return {
            "z_kernel": (b.K, "run_z"),
            "ff_inverse": (bfe, "inverse_drive_v"),
            "sampling": (b.K, "surface_line"),
            "images": (b.K, "bin_images"),
        }

    per_line_us = breakdown(
        {
            "now": (
                scan,
                {
                    # the fused block call: the z loop and the feedforward's FFTs
                    "z_block": (kern, "frame_block"),
                    "ff_inverse": (FeedforwardState, "_inv"),  # the settle lines' only
                    "x_kernel": (twin_engine, "run_lines"),  # the x twin's compiled batches
                },
            ),
            "main": (scan_m, old_hooks(base_m)),
            "baseline": (scan_b, old_hooks(base)),
        }
    )
    fft_us = _fft_pair_us(p, n_line)
    overlap = ahead_overlap(scan_a)

    def per_line(t):
        return 1e6 * t / n_rows

    return {
        "scan_s": scan_s,
        "lines": n_rows,
        "repeats": REPEATS,
        "baseline": f"z engine of commit {commit} (afmcore/zaxis/kernel, "
        "feedforward, sim), same process, interleaved",
        "main": f"z engine of commit {main_commit} (main before the fused block path), "
        "same process, interleaved",
        "first_frames_identical_to_baseline": identical,
        "first_frames_identical_x_ahead": ahead_identical,
        "first_frame_max_rel_diff_to_baseline": rel_diff,
        # rounding-level only: 1e-9 is a million times the 1e-15 FMA/ordering differences
        # and far below one ADC/DAC step (~3e-4 V), which a flipped quantization would show
        "first_frame_within_1e-9_rel_of_baseline": max(rel_diff.values()) <= 1e-9,
        "first_frame_same_metrics_counts_as_baseline": _same_counts(fr, fr_b),
        "first_frame_max_rel_diff_to_main": rel_diff_m,
        # main and today differ only in the feedforward FFT's implementation (scipy's
        # pocketfft, DUCC0): ~1e-16 per transform
        "first_frame_within_1e-12_rel_of_main": max(rel_diff_m.values()) <= 1e-12,
        "first_frame_same_metrics_counts_as_main": _same_counts(fr, fr_m),
        "wall_s_median": med["now"],
        "wall_s_median_main": med["main"],
        "wall_s_median_baseline": med["baseline"],
        "realtime_factor_3axis": scan_s / med["now"],
        "realtime_factor_3axis_main": scan_s / med["main"],
        "realtime_factor_3axis_baseline": scan_s / med["baseline"],
        "speedup_over_main": med["main"] / med["now"],
        "speedup_over_baseline": med["baseline"] / med["now"],
        # x in a worker thread: the goal's figure on a 2-core machine (wall time)
        "wall_s_median_x_ahead": med["ahead"],
        "wall_s_median_x_ahead_main": med["ahead_main"],
        "realtime_factor_3axis_x_ahead": scan_s / med["ahead"],
        "realtime_factor_3axis_x_ahead_main": scan_s / med["ahead_main"],
        "wall_us_per_line_x_ahead": per_line(med["ahead"]),
        "process_cpu_us_per_line_x_ahead": per_line(cpu_a["ahead"]),
        "process_cpu_us_per_line_x_ahead_main": per_line(cpu_a["ahead_main"]),
        # both threads' CPU time over the wall time: 2 when x and z ran side by side on two
        # free cores the whole frame, ≤ 1 when the shared cores had none to spare
        "x_ahead_cpu_over_wall": cpu_a["ahead"] / med["ahead"],
        # x ahead by thread (CPU µs per line): the z side (the calling thread: the block
        # calls and the frame's Python) and the x worker (the process's CPU less that)
        "x_ahead_overlap": overlap,
        "x_ahead_z_thread_cpu_us_per_line": per_line(float(np.median(z_thread))),
        "x_ahead_x_thread_cpu_us_per_line": per_line(cpu_a["ahead"] - float(np.median(z_thread))),
        "realtime_factor_x_only": scan_s / med["x"],
        "z_share_of_wall": (med["now"] - med["x"]) / med["now"],
        # one core: the calling thread's CPU time (x and z one after the other)
        "cpu_s_median": cpu_med["now"],
        "cpu_s_median_main": cpu_med["main"],
        "cpu_s_median_baseline": cpu_med["baseline"],
        "cpu_us_per_line": per_line(cpu_med["now"]),
        "cpu_us_per_line_main": per_line(cpu_med["main"]),
        "cpu_us_per_line_baseline": per_line(cpu_med["baseline"]),
        "realtime_factor_3axis_cpu": scan_s / cpu_med["now"],
        "realtime_factor_3axis_cpu_main": scan_s / cpu_med["main"],
        "realtime_factor_3axis_cpu_baseline": scan_s / cpu_med["baseline"],
        "realtime_factor_x_only_cpu": scan_s / cpu_med["x"],
        "per_line_cpu_us": per_line_us,
        "ff_fft_pair_cpu_us": fft_us,
        # the compiled loops per sample (thread CPU time): what is left of x and z
        "samples_per_line": n_line,
        "x_kernel_ns_per_sample": 1e3 * per_line_us["now"]["x_kernel"] / n_line,
        "z_block_ns_per_sample": 1e3 * per_line_us["now"]["z_block"] / n_line,
        "z_block_less_fft_ns_per_sample": 1e3 * (per_line_us["now"]["z_block"] - fft_us) / n_line,
        "load_average_1min": os.getloadavg()[0],
        # what ConstantForceScan's default (x_ahead=None) picks on this machine now: the
        # x-ahead figure when true, the one-core figure when false
        "default_runs_x_ahead_now": second_core_free(),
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
