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
TABLE1 = [
    {
        "scan_rate_hz": 5.0,
        "f_n_hz": 485.0,
        "dc": {"e_max_pct": 2.01, "e_rms_pct": 1.07, "e_s_db": -29.66, "e_n_db": -66.44},
        "inv": {"e_max_pct": 0.95, "e_rms_pct": 0.26, "e_s_db": -48.17, "e_n_db": -83.8},
    },
    {
        "scan_rate_hz": 30.0,
        "f_n_hz": 450.0,
        "dc": {"e_max_pct": 5.65, "e_rms_pct": 3.41, "e_s_db": -20.12, "e_n_db": -33.42},
        "inv": {"e_max_pct": 1.00, "e_rms_pct": 0.31, "e_s_db": -43.92, "e_n_db": -57.91},
    },
    {
        "scan_rate_hz": 50.0,
        "f_n_hz": 450.0,
        "dc": {"e_max_pct": 9.20, "e_rms_pct": 5.60, "e_s_db": -15.96, "e_n_db": -24.40},
        "inv": {"e_max_pct": 1.14, "e_rms_pct": 0.35, "e_s_db": -42.79, "e_n_db": -52.52},
    },
    {
        "scan_rate_hz": 90.0,
        "f_n_hz": 450.0,
        "dc": {"e_max_pct": 18.7, "e_rms_pct": 11.2, "e_s_db": -10.94, "e_n_db": -13.28},
        "inv": {"e_max_pct": 1.45, "e_rms_pct": 0.56, "e_s_db": -39.64, "e_n_db": -40.38},
    },
    {
        "scan_rate_hz": 150.0,
        "f_n_hz": 450.0,
        "dc": {"e_max_pct": 33.0, "e_rms_pct": 18.7, "e_s_db": -6.76, "e_n_db": -7.74},
        "inv": {"e_max_pct": 2.64, "e_rms_pct": 0.98, "e_s_db": -33.41, "e_n_db": -35.77},
    },
]

# Table 2 (32 µm).
TABLE2 = [
    {
        "scan_rate_hz": 5.0,
        "dc": {"e_max_pct": 5.9, "e_rms_pct": 4.25},
        "inv": {"e_max_pct": 1.12, "e_rms_pct": 0.60},
    },
    {
        "scan_rate_hz": 30.0,
        "dc": {"e_max_pct": 9.0, "e_rms_pct": 6.20},
        "inv": {"e_max_pct": 1.14, "e_rms_pct": 0.64},
    },
    {
        "scan_rate_hz": 50.0,
        "dc": {"e_max_pct": 13.1, "e_rms_pct": 8.30},
        "inv": {"e_max_pct": 1.46, "e_rms_pct": 0.73},
    },
    {
        "scan_rate_hz": 90.0,
        "dc": {"e_max_pct": 25.5, "e_rms_pct": 15.2},
        "inv": {"e_max_pct": 3.51, "e_rms_pct": 1.73},
    },
    {
        "scan_rate_hz": 150.0,
        "dc": {"e_max_pct": 43.1, "e_rms_pct": 23.8},
        "inv": {"e_max_pct": 3.36, "e_rms_pct": 1.67},
    },
]

SCAN_SIZE_TABLE1_UM = 2.4
SCAN_SIZE_TABLE2_UM = 32.0
INVERSION_CUTOFF_HZ = 650.0
