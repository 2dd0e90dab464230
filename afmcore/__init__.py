"""afmcore — the numeric core of AFMTune.

Scanner models and identification, notch + PID loop design and analysis, the
optimal-inverse feedforward (Eqs. 8–10), raster trajectories, the paper's error metrics
(Eqs. 14–16) and a digital-twin scanner. Pure numerics: no web or UI imports.
"""

from afmcore import models
from afmcore.models import *  # noqa: F403  (the package exports the models' public names)

__version__ = "0.1.0"

__all__ = list(models.__all__)
