"""The x twin's cost per line in a 3-axis frame, before and after, in one process.

Workload (issue 21's speed goal, x side): ``TwinScanner(mode="inv", scan_rate_hz=150,
imaging=False, seed=1, pixels=256).scan_frame_blocks()`` consumed fully, warm — the
x side of the 3-axis twin's frame (256 lines of 667 samples at 100 kHz).

The same workload runs on today's ``afmcore`` and on ``afmcore`` as it was at
``--baseline`` (default :data:`BASELINE_COMMIT`, the commit the x speed work started
from): that tree is read with ``git archive`` into a temporary folder as the package
``afmcore_x<commit>`` (its imports of itself renamed), so both run side by side. The
host's speed drifts (1.5× from minute to minute on a shared machine), so the frames run
interleaved, one of each per round, the order alternating; every figure is the median
over ``--runs`` rounds of the CPU time (``time.process_time``) per line.

Printed (JSON): ``per_line_us`` {now, baseline} and ``ratio`` (now / baseline) of the
plain frames (medians); ``kernel_per_line_us`` and ``kernel_ratio`` the same for the compiled
batch alone (``TwinEngine.run_lines``, 64 lines a call, 3 × ``--runs`` interleaved
calls); ``parts_us`` per line of each (sums) from separately instrumented frames, interleaved
too (spans around the compiled batch calls, the measurement and the frame accumulation;
the spans' own cost lands in ``python_other``); ``same_lines`` whether both trees give the same x
of every line bit for bit, ``frame_metrics`` both frames' metrics and their largest
relative difference. ``--probe`` adds ``kernel_probe_ns_per_sample``: today's
compiled batch with parts of the loop switched off through its packed parameters
(hysteresis, creep, feedback, noise, converters, all but one plant section) — where the
kernel's time goes, not a twin result.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: main when the x speed work started (6a3dbbd, "frontend.surface: drop height_mesh")
BASELINE_COMMIT = "6a3dbbd"
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def load_baseline(commit: str = BASELINE_COMMIT):
    """``afmcore`` at ``commit`` as the package ``afmcore_x<commit>`` (a temporary copy,
    written once per commit); returns its ``twin.scanner`` module."""
    import importlib

    pkg = f"afmcore_x{commit}"
    base = Path(tempfile.gettempdir()) / "afmtune_bench" / "x_baseline" / commit
    done = base / ".complete"
    if not done.exists():
        shutil.rmtree(base, ignore_errors=True)  # a copy cut short before
        base.mkdir(parents=True)
        tar = subprocess.run(
            ["git", "-C", str(ROOT), "archive", commit, "afmcore"],
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=tar, check=True)
        src_dir = base / "afmcore"
        word = re.compile(r"\bafmcore\b")
        for py in src_dir.rglob("*.py"):
            py.write_text(word.sub(pkg, py.read_text()))
        src_dir.rename(base / pkg)
        done.write_text(commit)
    if str(base) not in sys.path:
        sys.path.insert(0, str(base))
    return importlib.import_module(f"{pkg}.twin.scanner")


def _scanner(mod, batch_lines: int):
    return mod.TwinScanner(
        mode="inv",
        scan_rate_hz=150.0,
        imaging=False,
        seed=1,
        pixels=256,
        batch_lines=batch_lines,
    )


def _frame_cpu_s(sc) -> float:
    t = time.process_time()
    for _ in sc.scan_frame_blocks():
        pass
    return time.process_time() - t


class _Spans:
    """CPU-time spans around a few calls of one scanner (instance or module attributes
    replaced by timing wrappers; :meth:`undo` puts them back)."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}
        self._undo: list = []

    def wrap(self, owner, name: str, key: str) -> None:
        f = getattr(owner, name)
        acc = self.s
        acc.setdefault(key, 0.0)

        def timed(*a, **kw):
            t = time.process_time()
            try:
                return f(*a, **kw)
            finally:
                acc[key] += time.process_time() - t

        had = name in vars(owner) if not isinstance(owner, type) else True
        self._undo.append((owner, name, f, had))
        setattr(owner, name, timed)

    def undo(self) -> None:
        for owner, name, f, had in reversed(self._undo):
            if had:
                setattr(owner, name, f)
            else:
                delattr(owner, name)
        self._undo.clear()


def _parts_us(scs: dict, rounds: int) -> dict:
    """Per-line CPU µs of the parts of each scanner's blocks frames: ``rounds`` frames
    each, the scanners interleaved (the order alternating), under timing spans."""
    spans, totals = {}, {}
    for key, sc in scs.items():
        runner_mod = sys.modules[type(sc.runner).__module__]
        sp = spans[key] = _Spans()
        sp.wrap(sc.engine, "_call", "kernel")
        sp.wrap(runner_mod, "measure_batch", "measure")
        acc_cls = runner_mod.FrameAccumulator
        sp.wrap(
            acc_cls, "add_block" if hasattr(acc_cls, "add_block") else "add", "frame_accumulate"
        )
        totals[key] = 0.0
    order = list(scs)
    try:
        for r in range(rounds):
            for key in order if r % 2 == 0 else order[::-1]:
                totals[key] += _frame_cpu_s(scs[key])
    finally:
        for sp in spans.values():
            sp.undo()
    lines = 256 * rounds
    res = {}
    for key, sp in spans.items():
        out = {k: v / lines * 1e6 for k, v in sp.s.items()}
        out["python_other"] = totals[key] / lines * 1e6 - sum(out.values())
        out["total"] = totals[key] / lines * 1e6
        res[key] = {k: round(v, 2) for k, v in out.items()}
    return res


def _kernel_cpu_s(sc, lines: int) -> float:
    """CPU time of ``lines`` lines of the scanner's last drive in one compiled batch of
    its engine (the kernel and the engine's wrapper; imaging off, no measurement)."""
    d = sc.runner.last_drive
    y = np.zeros(lines)
    t = time.process_time()
    sc.engine.run_lines(d.x_ref_v, d.u_ff_v, d.closed_loop, y, 0, 0)
    return time.process_time() - t


#: ``--probe``: the compiled batch with parts of the loop switched off through its packed
#: parameters (not the twin any more: where the time goes, not a result)
_PROBES = {
    "as_is": {},
    "no_hysteresis": {"I_NH": 0},
    "no_creep": {"I_NCR": 0},
    "feedback_off": {"I_FB": 0},
    "no_sensor_noise": {"F_SENS_SIGMA": 0.0},
    "no_converters": {"F_ADC_LSB": 0.0, "F_DAC_LSB": 0.0},
    "one_plant_section": {"I_NPS": 1},
    "all_off_but_plant": {
        "I_NH": 0,
        "I_NCR": 0,
        "I_FB": 0,
        "F_SENS_SIGMA": 0.0,
        "F_ADC_LSB": 0.0,
        "F_DAC_LSB": 0.0,
    },  # fmt: skip
}


def _probe_ns(sc, rounds: int) -> dict:
    """ns per sample of 64-line batches of ``sc``'s engine with each probe's slots set
    (restored after each call), the probes interleaved round by round."""
    from afmcore.twin import loop_layout as L

    eng = sc.engine
    out: dict[str, list[float]] = {k: [] for k in _PROBES}
    n = sc.runner.last_drive.samples_per_line
    for _ in range(rounds):
        for name, slots in _PROBES.items():
            saved = (eng.int_params.copy(), eng.float_params.copy(), eng.states.copy())
            for slot, v in slots.items():
                (eng.float_params if slot[0] == "F" else eng.int_params)[getattr(L, slot)] = v
            out[name].append(_kernel_cpu_s(sc, 64) / (64 * n) * 1e9)
            eng.int_params[:], eng.float_params[:], eng.states[:] = saved
    return {k: round(statistics.median(v), 1) for k, v in out.items()}


def _frame_x(sc) -> tuple:
    x = np.concatenate([b.x_um for b in sc.scan_frame_blocks()])
    return x, dict(sc.last_frame.metrics)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=15, help="interleaved rounds (default 15)")
    ap.add_argument("--batch-lines", type=int, default=16, help="lines per batch (16)")
    ap.add_argument("--baseline", default=BASELINE_COMMIT, help="commit to compare with")
    ap.add_argument("--probe", action="store_true", help="also time the kernel's parts")
    args = ap.parse_args(argv)
    from afmcore.twin import scanner as now_mod

    base_mod = load_baseline(args.baseline)
    mods = {"now": now_mod, "baseline": base_mod}
    scs = {k: _scanner(m, args.batch_lines) for k, m in mods.items()}
    # equal results first (fresh scanners: both from the same start)
    fresh = {k: _frame_x(_scanner(m, args.batch_lines)) for k, m in mods.items()}
    (xa, ma), (xb, mb) = fresh["now"], fresh["baseline"]
    rel = max(abs(ma[k] - mb[k]) / max(abs(mb[k]), 1e-300) for k in ("e_max_pct", "e_rms_pct"))
    for sc in scs.values():  # warm: compiled loops loaded, positioned, settled
        _frame_cpu_s(sc)
        _frame_cpu_s(sc)
    runs: dict[str, list[float]] = {k: [] for k in scs}
    order = list(scs)
    for r in range(args.runs):
        for k in order if r % 2 == 0 else order[::-1]:
            runs[k].append(_frame_cpu_s(scs[k]) / 256 * 1e6)
    med = {k: statistics.median(v) for k, v in runs.items()}
    # the compiled batch alone, 64 lines a call, interleaved the same way
    kruns: dict[str, list[float]] = {k: [] for k in scs}
    for r in range(3 * args.runs):
        for k in order if r % 2 == 0 else order[::-1]:
            kruns[k].append(_kernel_cpu_s(scs[k], 64) / 64 * 1e6)
    kmed = {k: statistics.median(v) for k, v in kruns.items()}
    parts = _parts_us(scs, max(4, args.runs // 2))
    out = {
        "workload": "TwinScanner(mode='inv', 150 Hz, 256 lines, imaging off, seed 1)"
        ".scan_frame_blocks(), warm; CPU µs per line",
        "baseline_commit": args.baseline,
        "batch_lines": args.batch_lines,
        "runs": args.runs,
        "per_line_us": {k: round(v, 2) for k, v in med.items()},
        "ratio": round(med["now"] / med["baseline"], 3),
        "per_line_us_runs": {k: [round(x, 2) for x in v] for k, v in runs.items()},
        "kernel_per_line_us": {k: round(v, 2) for k, v in kmed.items()},
        "kernel_ratio": round(kmed["now"] / kmed["baseline"], 3),
        "parts_us": parts,
        "same_lines": bool(xa.shape == xb.shape and np.array_equal(xa, xb)),
        "frame_metrics": {"now": ma, "baseline": mb, "max_rel_diff": rel},
    }
    if args.probe:
        out["kernel_probe_ns_per_sample"] = _probe_ns(scs["now"], args.runs)
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
