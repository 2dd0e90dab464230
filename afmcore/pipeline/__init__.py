"""One scan-line pipeline for every device: plan → device → measure.

::

    LinePlanner.plan(model, mode, weights, scan, k_dc)  → LineDrive   (Eqs. 9–12, cached)
        │   x_d, x_opt, x̂_ref = reference_scale · x_opt, u_ff per mode
        ▼
    device.run_block(x̂_ref, u_ff, y)                      → BlockResult (x̂, V_z, saturation)
        │   the twin in-process, the bridge client, or a bridge driver (DAQ / sim)
        ▼
    measure_line(drive, block, …)                         → LineMeasurement (Eqs. 14–16)

Lines of one drive (only y moves between them) may be played as one batch where the device
can (the twin: :meth:`afmcore.twin.device.TwinDevice.run_lines`, one kernel call) and
measured together (:func:`measure_batch` / :func:`measure_lines`, the same quantities per
line).

The planner is the only place where the optimal inverse (Eqs. 8–10), the DC-gain input
(Eq. 11) and the feedforward of each mode (Eq. 12) are applied; a device only plays a block
and reads its inputs; the metrics are formed once, after the device.
"""

from afmcore.pipeline.device import BlockResult, ScanDevice
from afmcore.pipeline.measure import (
    LineMeasurement,
    LinesMeasurement,
    bin_row,
    bin_rows,
    measure_batch,
    measure_line,
    measure_lines,
)
from afmcore.pipeline.plan import MODES, LineDrive, LinePlanner, model_fingerprint

__all__ = [
    "MODES",
    "BlockResult",
    "LineDrive",
    "LineMeasurement",
    "LinePlanner",
    "LinesMeasurement",
    "ScanDevice",
    "bin_row",
    "bin_rows",
    "measure_batch",
    "measure_line",
    "measure_lines",
    "model_fingerprint",
]
