"""The driver interface: the few methods a DAQ driver implements.

A block is one raster line (or any run of samples). The bridge hands the driver three
drive waveforms sampled at ``sample_rate_hz``:

* ``x_ref_v`` — the reference x̂_ref for the scanner's feedback controller (Fig. 3),
* ``u_ff_v``  — the feedforward added at the plant input (Eq. 12),
* ``y_v``     — the slow-axis drive,

and gets back the sampled sensor x̂ (``x_hat_v``), the cantilever deflection V_z
(``v_z_v``) and, where the hardware can read it, the total x drive (``u_v``): a
:class:`BlockResult`, the one of the scan-line pipeline (:mod:`afmcore.pipeline.device`,
re-exported here): clipped samples by kind in ``saturation`` (``saturated_samples`` is
their sum), driver facts for the reply in ``info``.

Fail-safe contract: :meth:`ramp_to_zero` must bring every output to 0 V within
``duration_s`` (plus the driver's own output latency) and hold it there until the next
block; :meth:`outputs_v` reports the last values written.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from afmcore.pipeline.device import BlockResult

__all__ = ["BlockResult", "DaqDriver"]


class DaqDriver(ABC):
    """Implement these to plug a real DAQ into ``afmtune bridge``."""

    name: str = "abstract"

    @abstractmethod
    def open(self) -> dict:
        """Open the device; return its description (sample rates, output limits, channels)."""

    @abstractmethod
    def close(self) -> None:
        """Release the device (outputs must already be at 0 V)."""

    @abstractmethod
    def configure(self, sample_rate_hz: float, controller: dict | None) -> dict:
        """Set the sample rate and, where the hardware has a digital controller, its
        parameters (the server's controller JSON: kc, mode, pid, notch). Return what was
        applied."""

    @abstractmethod
    def run_block(self, x_ref_v: np.ndarray, u_ff_v: np.ndarray, y_v: np.ndarray) -> BlockResult:
        """Write the three waveforms, trigger, and return the sampled inputs (blocking)."""

    @abstractmethod
    def ramp_to_zero(self, duration_s: float) -> None:
        """Ramp every output linearly to 0 V over ``duration_s`` and hold (fail-safe)."""

    @abstractmethod
    def outputs_v(self) -> dict[str, float]:
        """The last value written on each output channel, in V."""
