"""Values printed in the reference paper, for side-by-side reports (never used to tune)."""

from __future__ import annotations

SCAN_RATES_HZ = (5.0, 30.0, 50.0, 90.0, 150.0)

SECTION_3_1 = {
    "scanner": {"gain_margin_db": -17.05, "resonance_hz": 486.0, "peak_db": 28.8},
    "notch_only": {"gain_margin_db": 30.86},
    "pid_only": {
        "kc": 0.00685,
        "kc_max": 0.0069,
        "gain_margin_db": -43.22,
        "closed_loop_dc_gain": 0.773,
        "bandwidth_hz": 0.46,
    },
    "pid_notch": {
        "kc": 1.0,
        "kc_max": 2.70,
        "gain_margin_db": 8.62,
        "closed_loop_dc_gain": 0.998,
        "bandwidth_hz": 456.8,
    },
}

# Table 1 (2.4 µm): per scan rate, DC and INV columns.
_TABLE1_COLUMNS = ("e_max_pct", "e_rms_pct", "e_s_db", "e_n_db")
_TABLE1_ROWS = (
    # scan_rate_hz, f_n_hz, DC (e_max %, e_rms %, E_s dB, E_n dB), INV (same)
    (5.0, 485.0, (2.01, 1.07, -29.66, -66.44), (0.95, 0.26, -48.17, -83.8)),
    (30.0, 450.0, (5.65, 3.41, -20.12, -33.42), (1.00, 0.31, -43.92, -57.91)),
    (50.0, 450.0, (9.20, 5.60, -15.96, -24.40), (1.14, 0.35, -42.79, -52.52)),
    (90.0, 450.0, (18.7, 11.2, -10.94, -13.28), (1.45, 0.56, -39.64, -40.38)),
    (150.0, 450.0, (33.0, 18.7, -6.76, -7.74), (2.64, 0.98, -33.41, -35.77)),
)

# Table 2 (32 µm).
_TABLE2_COLUMNS = ("e_max_pct", "e_rms_pct")
_TABLE2_ROWS = (
    # scan_rate_hz, DC (e_max %, e_rms %), INV (same)
    (5.0, (5.9, 4.25), (1.12, 0.60)),
    (30.0, (9.0, 6.20), (1.14, 0.64)),
    (50.0, (13.1, 8.30), (1.46, 0.73)),
    (90.0, (25.5, 15.2), (3.51, 1.73)),
    (150.0, (43.1, 23.8), (3.36, 1.67)),
)


def _columns(names: tuple[str, ...], values: tuple[float, ...]) -> dict[str, float]:
    return dict(zip(names, values, strict=True))


TABLE1 = [
    {
        "scan_rate_hz": rate,
        "f_n_hz": f_n,
        "dc": _columns(_TABLE1_COLUMNS, dc),
        "inv": _columns(_TABLE1_COLUMNS, inv),
    }
    for rate, f_n, dc, inv in _TABLE1_ROWS
]

TABLE2 = [
    {
        "scan_rate_hz": rate,
        "dc": _columns(_TABLE2_COLUMNS, dc),
        "inv": _columns(_TABLE2_COLUMNS, inv),
    }
    for rate, dc, inv in _TABLE2_ROWS
]


SCAN_SIZE_TABLE1_UM = 2.4
SCAN_SIZE_TABLE2_UM = 32.0
INVERSION_CUTOFF_HZ = 650.0
