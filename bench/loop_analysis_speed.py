"""What one slider move triggers: loop analysis with 2000-point open/closed-loop responses
and the pole-verified stable K_C range.

Baseline, on the same loop: python-control's ``stability_margins`` + ``feedback`` + the
open- and closed-loop frequency responses on the same 2000 points. Prints JSON with the
median ms per call of each (several rounds, interleaved) and their ratio. Goal: ≤ 2 ms.

    python bench/loop_analysis_speed.py [--rounds 15] [--calls 50] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import control
import numpy as np

from afmcore.feedback import ControllerDesign, paper_design
from afmcore.loop_analysis import analyze_loop, default_freq_hz
from afmcore.models import paper_scanner_model


def ours(plant, designs):
    for d in designs:
        analyze_loop(plant, d)


def baseline(plant_ct, designs, w):
    for d in designs:
        loop = d.to_control() * plant_ct
        control.stability_margins(loop, returnall=True)
        cl = control.feedback(loop, 1)
        control.frequency_response(loop, w)
        control.frequency_response(cl, w)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--json", action="store_true", help="(default) print JSON")
    a = ap.parse_args(argv)
    plant = paper_scanner_model()
    plant_ct = plant.to_control()
    w = 2 * np.pi * default_freq_hz()
    # a slider sweep: K_C values across the stable range, new design object each time
    kcs = np.logspace(-2, 0.4, a.calls)
    base = paper_design()
    designs = [ControllerDesign(kc=float(k), pid=base.pid, notch=base.notch) for k in kcs]
    ours(plant, designs[:3])
    baseline(plant_ct, designs[:3], w)
    t_ours, t_base = [], []
    for _ in range(a.rounds):
        t0 = time.perf_counter()
        ours(plant, designs)
        t_ours.append((time.perf_counter() - t0) / a.calls * 1e3)
        t0 = time.perf_counter()
        baseline(plant_ct, designs, w)
        t_base.append((time.perf_counter() - t0) / a.calls * 1e3)
    med_o, med_b = statistics.median(t_ours), statistics.median(t_base)
    out = {
        "benchmark": "loop_analysis_per_slider_move",
        "points": len(w),
        "calls_per_round": a.calls,
        "rounds": a.rounds,
        "afmtune_ms_per_call_median": round(med_o, 3),
        "python_control_ms_per_call_median": round(med_b, 3),
        "baseline": "control.stability_margins + control.feedback + 2x frequency_response",
        "speedup_vs_python_control": round(med_b / med_o, 2),
        "goal_ms": 2.0,
        "goal_met": med_o <= 2.0,
        "note": "afmtune also returns the pole-verified stable K_C intervals and bandwidth",
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
