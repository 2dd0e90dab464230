"""The constant-force table of ``afmtune reproduce --twin`` (issue 21): line rates × z
feedforward on the 3-axis twin, each number measured in the run that prints it.

Per line rate (150 Hz, the paper's, with x by inversion; 300 and 500 Hz with x by ILC) the
z loop is tuned for that rate on the default twin's collagen frame
(:func:`afmcore.zaxis.certify.tune_and_certify`); every row runs at one set point — the one
certified at 150 Hz (1.2 × its deflection-error bound) — so the rows compare like for like
(the operator's set point, scanned faster). Each row is one constant-force frame
(:class:`afmcore.zaxis.sim.ConstantForceScan`) on the same x twin seed and sample, with z
feedforward "none" (feedback alone) or "both" (x→z coupling cancellation and the previous
line's height; the coupling predicted with the twin's stated ratio, ``COUPLING_SOURCE``):
height error rms (nm, against the true traced sample), force error max
and rms (nN), contact-lost samples, guard-stopped lines, and the certificate's bound at
that rate and set point (for feedback alone; feedforward is outside it).

Where each parameter comes from (``parameters`` of the result): the z twin's defaults and
their provenance (:func:`afmcore.zaxis.physics.z_parameter_provenance`), the x twin's
(``afmcore.twin``), the gains from the tuner at each rate, the set point from the 150 Hz
certificate, the x modes and the seed stated here.
"""

from __future__ import annotations

import math

__all__ = [
    "CF_RATES_HZ",
    "CF_MODES",
    "constant_force_table",
    "format_constant_force",
    "write_constant_force_csv",
]

CSV_COLUMNS = (
    "scan_rate_hz", "x_mode", "feedforward", "lines", "height_error_rms_nm",
    "force_error_max_nN", "force_error_rms_nN", "force_error_bound_nN",
    "contact_lost_samples", "stopped_lines", "diverged",
)  # fmt: skip

#: line rates: the paper's 150 Hz, twice it, and 500 Hz (issue 21's "beyond")
CF_RATES_HZ = (150.0, 300.0, 500.0)
#: z feedforward compared: feedback alone and coupling cancellation + previous line
CF_MODES = ("none", "both")
#: x tracking per rate: the paper's inversion at 150 Hz, ILC above (issue 21's goal)
X_MODE = {150.0: "inv", 300.0: "ilc", 500.0: "ilc"}
#: lines (= pixels) per frame: 256 where 2 samples per pixel allow it at the 100 kHz loop
PIXELS = {150.0: 256, 300.0: 128, 500.0: 64}
PIXELS_FAST = {150.0: 64, 300.0: 64, 500.0: 32}
SEED = 1
SCAN_SIZE_UM = 2.4
#: which x→z coupling the "both" rows' feedforward predicts with (the provenance line)
COUPLING_SOURCE = (
    "nominal: the stated z.coupling.ratio (not an identified one; on the twin the stated "
    "ratio is its truth, and afmcore.zaxis.coupling_id identifies it within 1 %, "
    "tests/test_zaxis_coupling_id.py; the server's feedforward uses the identified one "
    "after POST /zaxis/identify with activate)"
)


def _frame(params, certified, rate, x_mode, pixels, setpoint_nm, feedforward, traced):
    from afmcore.twin.scanner import TwinScanner
    from afmcore.zaxis.loop import ZLoopSettings
    from afmcore.zaxis.sim import ConstantForceScan, ZEngine

    xs = TwinScanner(
        mode=x_mode,
        scan_rate_hz=rate,
        scan_size_um=SCAN_SIZE_UM,
        pixels=pixels,
        seed=SEED,
        imaging=False,
    )
    settings = ZLoopSettings(certified.design, setpoint_nm=setpoint_nm, feedforward=feedforward)
    scan = ConstantForceScan(xs, ZEngine(params, settings), traced=traced)
    return scan.scan_frame().metrics


def constant_force_table(fast: bool = False, params=None) -> dict:
    """The table (module docstring): ``rows`` (rate × feedforward), ``certificates`` (per
    rate, at the common set point), ``setpoint_nm`` and ``parameters``."""
    from afmcore.zaxis.certify import (
        SETPOINT_FACTOR,
        tune_and_certify,
        twin_frame_spectrum,
        twin_traced_sample,
    )
    from afmcore.zaxis.physics import ZTwinParams, z_parameter_provenance
    from afmcore.zaxis.tune import z_certificate

    params = params or ZTwinParams()
    pixels = PIXELS_FAST if fast else PIXELS
    traced = twin_traced_sample(SCAN_SIZE_UM, SEED)  # one sample for every row
    tuned = {}
    for rate in CF_RATES_HZ:
        spec = twin_frame_spectrum(params, rate, SCAN_SIZE_UM, pixels[rate], SEED, traced=traced)
        tuned[rate] = tune_and_certify(params, spec)
    setpoint = tuned[CF_RATES_HZ[0]].setpoint_nm
    rows, certs = [], []
    for rate in CF_RATES_HZ:
        t = tuned[rate]
        cert = z_certificate(params, t.design, t.spectrum, setpoint)
        certs.append(
            {
                "scan_rate_hz": rate,
                "line_rate_hz": cert["line_rate_hz"],
                "gains": cert["gains"],
                "notch_hz": cert["notch_hz"],
                "gain_margin_db": cert["gain_margin_db"],
                "phase_margin_deg": cert["phase_margin_deg"],
                "z_bandwidth_hz": cert["z_bandwidth_hz"],
                "force_error_bound_nN": cert["force_error_bound_nN"],
                "min_setpoint_nm": cert["min_setpoint_nm"],
                "contact_kept": cert["contact_kept"],
                "force_limit_kept": cert["force_limit_kept"],
            }
        )
        for ff in CF_MODES:
            m = _frame(params, t, rate, X_MODE[rate], pixels[rate], setpoint, ff, traced)
            rows.append(
                {
                    "scan_rate_hz": rate,
                    "x_mode": X_MODE[rate],
                    "feedforward": ff,
                    "lines": pixels[rate],
                    "height_error_rms_nm": m["height_error_rms_nm"],
                    "force_error_max_nN": m["force_error_max_nN"],
                    "force_error_rms_nN": m["force_error_rms_nN"],
                    "contact_lost_samples": m["contact_lost_samples"],
                    "stopped_lines": m["stopped_lines"],
                    "diverged": m["diverged"],
                    "force_error_bound_nN": cert["force_error_bound_nN"],
                }
            )
    k = params.cantilever.spring_constant_n_per_m
    return {
        "scan_size_um": SCAN_SIZE_UM,
        "seed": SEED,
        "setpoint_nm": setpoint,
        "setpoint_nN": k * setpoint,
        "rows": rows,
        "certificates": certs,
        "parameters": {
            "z_twin": "afmcore.zaxis.physics.ZTwinParams() defaults (rows below, 'z.' paths)",
            "x_twin": "afmcore.twin.default_twin_profile() (the Table 1-2 twin)",
            "gains": "afmcore.zaxis.tune.tune_z at each rate on the twin's collagen frame "
            "(>= 5 dB, 30 deg with f_z +-5 %, z bandwidth >= 1/4 f_z)",
            "setpoint": f"{SETPOINT_FACTOR:g} x the 150 Hz certificate's minimum, rounded up "
            "to a whole nm; the same for every row",
            "x_modes": "150 Hz inversion (the paper's), 300 and 500 Hz ILC (issue 21's goal)",
            "sample": f"the twin's collagen sample, seed {SEED}, {SCAN_SIZE_UM} um",
            "coupling": COUPLING_SOURCE,
            "z_provenance": z_parameter_provenance(params),
        },
    }


def _f(v, spec: str) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_constant_force(t: dict) -> list[str]:
    """The table as text lines (for :func:`afmtune.reports.twin.format_twin_report`)."""
    lines = [
        f"Constant force ({t['scan_size_um']} µm, collagen seed {t['seed']}; set point "
        f"{t['setpoint_nm']:g} nm = {t['setpoint_nN']:.2f} nN, certified at 150 Hz; z gains "
        "tuned per rate)",
        f"{'rate':>5s} {'x':>3s} {'z ff':>4s} {'lines':>5s} | {'height rms nm':>13s} | "
        f"{'F err max nN':>12s} {'F err rms nN':>12s} {'bound nN':>8s} | {'contact lost':>12s} "
        f"{'stopped':>7s}",
    ]
    for r in t["rows"]:
        lines.append(
            f"{r['scan_rate_hz']:5.0f} {r['x_mode']:>3s} {r['feedforward']:>4s} "
            f"{r['lines']:5d} | {_f(r['height_error_rms_nm'], '13.2f')} | "
            f"{_f(r['force_error_max_nN'], '12.3f')} {_f(r['force_error_rms_nN'], '12.3f')} "
            f"{_f(r['force_error_bound_nN'], '8.3f')} | {r['contact_lost_samples']:12d} "
            f"{r['stopped_lines']:7d}"
        )
    for c in t["certificates"]:
        lines.append(
            f"  {c['scan_rate_hz']:g} Hz z loop: K_I {c['gains']['ki']:.4g} V/V/s, notch "
            f"{_f(c['notch_hz'], '.0f')} Hz, {c['gain_margin_db']:.1f} dB / "
            f"{c['phase_margin_deg']:.1f}°, bandwidth {_f(c['z_bandwidth_hz'], '.0f')} Hz; "
            f"bound {c['force_error_bound_nN']:.3f} nN (feedback alone), contact "
            f"{'certified' if c['contact_kept'] else 'NOT certified'} at the set point, "
            f"force limit {'kept' if c['force_limit_kept'] else 'NOT kept'}"
        )
    p = t["parameters"]
    lines.append(
        "  (bound: the certificate for feedback alone; parameters: z twin defaults with the "
        f"provenance rows 'z.*' below; x: {p['x_modes']}; set point: {p['setpoint']}; "
        f"x→z coupling of the feedforward: {p['coupling']})"
    )
    return lines


def write_constant_force_csv(path, t: dict) -> None:
    """The table's rows as CSV (:data:`CSV_COLUMNS`)."""
    import csv

    with open(path, "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(CSV_COLUMNS)
        for r in t["rows"]:
            wr.writerow([r[k] for k in CSV_COLUMNS])
