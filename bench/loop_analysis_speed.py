"""What one slider move triggers: loop analysis with 2000-point open/closed-loop responses
and the pole-verified stable K_C range.

Baseline, on the same loop: python-control's ``stability_margins`` + ``feedback`` + the
open- and closed-loop frequency responses on the same 2000 points (the loop built from
the design each call, ``design.to_control() * plant``, as a slider move must). All
contenders run in one process, interleaved round by round (the order rotates), and the
JSON gives the median ms per call of each, the ratios and the load average.

Workloads (each a list of designs on the paper's plant, Eq. 1 with Eq. 5/6):

* ``kc_slider`` — the K_C slider: 50 K_C values, same PID and notch (the loop shape is
  cached by value, only the K_C-dependent work is redone);
* ``pid_slider`` — a PID slider: 50 values of K_P (a new loop shape every call);
* ``cold`` — the K_C sweep with every cache cleared before each call (all work from
  scratch, the worst case).

``--tuner`` adds the tuner's pattern: the same plant, 1000 designs = 50 PIDs × 20 K_C
(PID-major, as :mod:`afmcore.autotune.gain` sweeps K_C per candidate), ours with the
caches, ours with them cleared per call, and python-control.

    python bench/loop_analysis_speed.py [--rounds 7] [--calls 50] [--tuner]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import control
import numpy as np

from afmcore import loop_analysis
from afmcore.feedback import ControllerDesign, PidParams, paper_design
from afmcore.loop_analysis import analyze_loop, default_freq_hz
from afmcore.models import paper_scanner_model


def ours(plant, designs):
    for d in designs:
        analyze_loop(plant, d)


def ours_cold(plant, designs):
    for d in designs:
        loop_analysis._cache_clear()
        analyze_loop(plant, d)


def baseline(plant_ct, designs, w):
    for d in designs:
        loop = d.to_control() * plant_ct
        control.stability_margins(loop, returnall=True)
        cl = control.feedback(loop, 1)
        control.frequency_response(loop, w)
        control.frequency_response(cl, w)


def _time_rounds(contenders: dict, n_calls: int, rounds: int) -> dict:
    """Median ms per call of each contender; one round runs each once, order rotating."""
    names = list(contenders)
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for i in range(len(names)):
            name = names[(i + r) % len(names)]
            t0 = time.perf_counter()
            contenders[name]()
            times[name].append((time.perf_counter() - t0) / n_calls * 1e3)
    return {n: statistics.median(v) for n, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--tuner", action="store_true", help="add the tuner micro-bench")
    ap.add_argument("--json", action="store_true", help="(default) print JSON")
    a = ap.parse_args(argv)
    load_before = os.getloadavg()
    plant = paper_scanner_model()
    plant_ct = plant.to_control()
    w = 2 * np.pi * default_freq_hz()
    base = paper_design()
    # a slider sweep: K_C values across the stable range, new design object each time
    kcs = np.logspace(-2, 0.4, a.calls)
    kc_designs = [ControllerDesign(kc=float(k), pid=base.pid, notch=base.notch) for k in kcs]
    kps = np.linspace(10.0, 30.0, a.calls)
    pid_designs = [
        ControllerDesign(
            kc=1.0, pid=PidParams(kp=float(kp), ki=1000.0, kd=6.56e-3), notch=base.notch
        )
        for kp in kps
    ]
    workloads = {"kc_slider": kc_designs, "pid_slider": pid_designs}
    # warm-up (imports, first calls)
    ours(plant, kc_designs[:3])
    baseline(plant_ct, kc_designs[:3], w)
    results = {}
    for name, designs in workloads.items():
        med = _time_rounds(
            {
                "afmtune": lambda ds=designs: ours(plant, ds),
                "python_control": lambda ds=designs: baseline(plant_ct, ds, w),
            },
            len(designs),
            a.rounds,
        )
        results[name] = med
    med = _time_rounds(
        {
            "afmtune": lambda: ours_cold(plant, kc_designs),
            "python_control": lambda: baseline(plant_ct, kc_designs, w),
        },
        len(kc_designs),
        a.rounds,
    )
    results["cold"] = med
    out = {
        "benchmark": "loop_analysis_per_slider_move",
        "points": len(w),
        "calls_per_round": a.calls,
        "rounds": a.rounds,
        "baseline": "control.stability_margins + control.feedback + 2x frequency_response",
    }
    for name, med in results.items():
        out[name] = {
            "afmtune_ms_per_call_median": round(med["afmtune"], 3),
            "python_control_ms_per_call_median": round(med["python_control"], 3),
            "speedup_vs_python_control": round(med["python_control"] / med["afmtune"], 2),
        }
    # the headline figure: the K_C slider (what the issue measures)
    out["afmtune_ms_per_call_median"] = out["kc_slider"]["afmtune_ms_per_call_median"]
    out["python_control_ms_per_call_median"] = out["kc_slider"]["python_control_ms_per_call_median"]
    out["speedup_vs_python_control"] = out["kc_slider"]["speedup_vs_python_control"]
    if a.tuner:
        pids = [
            PidParams(kp=float(kp), ki=float(ki), kd=6.56e-3)
            for kp, ki in zip(
                np.linspace(10.0, 30.0, 50), np.linspace(500.0, 2000.0, 50), strict=True
            )
        ]
        tuner = [
            ControllerDesign(kc=float(k), pid=p, notch=base.notch)
            for p in pids
            for k in np.logspace(-1.5, 0.4, 20)
        ]
        med = _time_rounds(
            {
                "afmtune": lambda: ours(plant, tuner),
                "afmtune_no_cache": lambda: ours_cold(plant, tuner),
                "python_control": lambda: baseline(plant_ct, tuner, w),
            },
            len(tuner),
            max(1, min(a.rounds, 3)),
        )
        out["tuner_1000"] = {
            "pattern": "same plant, 50 PIDs x 20 K_C (PID-major)",
            "rounds": max(1, min(a.rounds, 3)),
            **{f"{n}_ms_per_call_median": round(v, 3) for n, v in med.items()},
            "speedup_vs_python_control": round(med["python_control"] / med["afmtune"], 2),
            "speedup_no_cache_vs_python_control": round(
                med["python_control"] / med["afmtune_no_cache"], 2
            ),
        }
    out["goal"] = "≥ 3× python-control (issue 13 item 7), aim 5×"
    out["load_average_before"] = [round(x, 2) for x in load_before]
    out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    out["note"] = "afmtune also returns the pole-verified stable K_C intervals and bandwidth"
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
