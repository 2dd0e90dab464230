"""TwinDevice: the digital twin as a scan device (:class:`afmcore.pipeline.ScanDevice`).

It plays the role of the rig of Fig. 3: an analog-equivalent notch + PID controller
(installed by :meth:`TwinDevice.configure`), the piezo with its mismatch, hysteresis and
creep, the x sensor, and the cantilever reading a collagen-like sample in constant-height
contact mode. A block's drive maps onto the twin as on the real rig:

* ``x_ref_v`` is x̂_ref (V); the twin's loop tracks it (x_opt = x_ref_v / reference_scale);
* ``u_ff_v`` is added at the plant input (Eq. 12); with the loop open (mode "dc") u = u_ff
  (Eq. 11);
* ``y_v`` moves the slow axis (``y_um_per_v``); the twin's y axis is not dynamic, so a
  block is imaged at the y of its first sample;
* ``v_z_v`` is the deflection at every sample; ``x_true_um`` the true position.

Consecutive blocks continue one another exactly (plant, controller, hysteresis, creep and
delay states carry over).
"""

from __future__ import annotations

import numpy as np

from afmcore.errors import ParameterError
from afmcore.feedback import ControllerDesign
from afmcore.pipeline.device import BlockResult
from afmcore.twin.engine import TwinEngine
from afmcore.twin.profile import TwinProfile
from afmcore.twin.sample import CollagenSample

__all__ = ["TwinDevice", "Y_UM_PER_V"]

#: Slow-axis calibration of the simulated stage (µm/V).
Y_UM_PER_V = 3.2


class TwinDevice:
    """The twin behind the device contract. ``rng`` seeds its noise (see TwinEngine)."""

    def __init__(
        self,
        profile: TwinProfile,
        rng: np.random.Generator | None = None,
        *,
        y_um_per_v: float = Y_UM_PER_V,
    ) -> None:
        self.profile = profile
        self.engine = TwinEngine(
            profile, None, rng if rng is not None else np.random.default_rng(0)
        )
        self.sample_rate_hz = float(profile.sample_rate_hz)
        self.sensor_um_per_v = float(profile.scanner.sensor_um_per_v)
        self.y_um_per_v = float(y_um_per_v)
        self._ref_scale = float(profile.scanner.reference_scale)
        self.closed_loop = False

    # --- ScanDevice -----------------------------------------------------------------------
    def configure(self, design: ControllerDesign | None, closed_loop: bool) -> None:
        if design is not None:
            self.engine.set_design(design)
        if closed_loop and self.engine.design is None:
            raise ParameterError("design", "closing the loop needs a controller")
        self.closed_loop = bool(closed_loop)

    def run_block(self, x_ref_v: np.ndarray, u_ff_v: np.ndarray, y_v: np.ndarray) -> BlockResult:
        x_ref = np.asarray(x_ref_v, dtype=float)
        u_ff = np.ascontiguousarray(u_ff_v, dtype=float)
        y = np.asarray(y_v, dtype=float)
        n = x_ref.shape[0]
        if u_ff.shape[0] != n or y.shape[0] != n:
            raise ParameterError("u_ff_v", "x_ref_v, u_ff_v and y_v must have equal lengths")
        x_opt = np.ascontiguousarray(x_ref / self._ref_scale)
        y_um = float(y[0]) * self.y_um_per_v if n else 0.0
        seg = self.engine.run_unchecked(x_opt, u_ff, self.closed_loop, y_um, n, n)
        return BlockResult(
            x_hat_v=seg.sensor_v,
            v_z_v=seg.row_v if seg.row_v is not None else np.zeros(n),
            u_v=seg.u_v,
            saturation=seg.saturation,
            t0_s=seg.t0_s,
            x_true_um=seg.x_um,
        )

    def ramp_to_zero(self, duration_s: float) -> None:
        """Open the loop and ramp the drive linearly to 0 V over ``duration_s``."""
        n = max(2, int(round(float(duration_s) * self.sample_rate_hz)))
        u = self.engine.last_drive_v * np.linspace(1.0, 0.0, n)
        self.engine.run(np.zeros(n), u, fb=False)
        self.closed_loop = False

    # --- twin extras ----------------------------------------------------------------------
    def set_topography(self, traced: CollagenSample | None) -> None:
        """The (tip-dilated) sample the deflection reads (None: a flat surface)."""
        self.engine.set_topography(traced)

    def position_um(self) -> float:
        """True position now."""
        return self.engine.position_um()

    @property
    def t_s(self) -> float:
        return self.engine.t_s

    def saturation_total(self) -> dict:
        return self.engine.saturation_total()
