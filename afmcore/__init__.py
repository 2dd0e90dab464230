"""afmcore — the numeric core of AFMTune.

Scanner models and identification, notch + PID loop design and analysis, the
optimal-inverse feedforward (Eqs. 8–10), raster trajectories, the paper's error metrics
(Eqs. 14–16) and a digital-twin scanner. Pure numerics: no web or UI imports.
"""

from afmcore.models import (
    PAPER_REFERENCE_SCALE,
    PAPER_SENSOR_UM_PER_V,
    ScannerProfile,
    ZpkModel,
    paper_scanner_model,
    paper_scanner_profile,
)

__version__ = "0.1.0"

__all__ = [
    "ZpkModel",
    "ScannerProfile",
    "paper_scanner_model",
    "paper_scanner_profile",
    "PAPER_SENSOR_UM_PER_V",
    "PAPER_REFERENCE_SCALE",
]
