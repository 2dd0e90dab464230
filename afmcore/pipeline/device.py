"""The device contract: a device only runs a block.

A block is one raster line, or several lines back to back, sampled at the device's
``sample_rate_hz``. The device is handed three drive waveforms — x̂_ref (``x_ref_v``, the
reference of its feedback loop, Fig. 3), the feedforward u_ff (``u_ff_v``, added at the
plant input, Eq. 12) and the slow-axis drive (``y_v``) — and returns what it read: the
position sensor x̂ (``x_hat_v``), the cantilever deflection V_z (``v_z_v``), the drive
actually applied where it can read it (``u_v``) and how many samples were clipped, by kind.

Three things implement it: the in-process digital twin (:mod:`afmcore.twin.device`), the
bridge client on the server side (it ships the block to ``afmtune bridge``), and the
bridge's DAQ drivers (the real rig, or the twin again as the ``sim`` device).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from afmcore.feedback import ControllerDesign

__all__ = ["BlockResult", "ScanDevice"]


@dataclass
class BlockResult:
    """What a device read during one block (all arrays as long as the block, V).

    ``x_true_um`` is the true position where the device knows it (the twin does; hardware
    does not); ``saturation`` counts clipped samples of this block by kind; ``t0_s`` is the
    device's clock at the block's first sample.
    """

    x_hat_v: np.ndarray
    v_z_v: np.ndarray
    u_v: np.ndarray | None = None
    saturation: dict[str, int] = field(default_factory=dict)
    t0_s: float = float("nan")
    x_true_um: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def saturated_samples(self) -> int:
        return int(sum(self.saturation.values()))


@runtime_checkable
class ScanDevice(Protocol):
    """A scanner that plays blocks. Every call may block; none is made concurrently."""

    #: The sample rate of every block (Hz).
    sample_rate_hz: float
    #: Position sensor calibration: x = sensor_um_per_v · x̂ (18.9 µm/V in the paper).
    sensor_um_per_v: float
    #: Slow-axis calibration (µm/V) of ``y_v``.
    y_um_per_v: float

    def configure(self, design: ControllerDesign | None, closed_loop: bool) -> None:
        """Install the feedback controller (notch + PID, Eqs. 5–6) and open or close the
        loop for the following blocks. ``closed_loop=False`` (mode "dc") runs open loop."""

    def run_block(self, x_ref_v: np.ndarray, u_ff_v: np.ndarray, y_v: np.ndarray) -> BlockResult:
        """Play the three waveforms (equal lengths) and return what was read."""

    def ramp_to_zero(self, duration_s: float) -> None:
        """Bring every output linearly to 0 V over ``duration_s`` and hold (fail-safe)."""
