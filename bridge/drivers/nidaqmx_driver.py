"""National Instruments DAQ driver (nidaqmx). UNTESTED: written without hardware.

Channels (configurable): ao0 = x̂_ref, ao1 = u_ff, ao2 = y drive; ai0 = x̂ sensor,
ai1 = V_z deflection. Analog output and input tasks share the sample clock and the AO
start trigger, so each block is written and read sample-synchronously (finite
acquisition). The feedback controller is assumed analog (as in the paper, §4.2), so
:meth:`configure` only stores the controller parameters.

Install ``nidaqmx`` and NI-DAQmx on the bridge machine; this module imports nidaqmx only
when the driver is opened.
"""

from __future__ import annotations

import numpy as np

from bridge.drivers.base import BlockResult, DaqDriver


class NidaqmxDriver(DaqDriver):
    name = "nidaqmx"

    def __init__(
        self,
        device: str = "Dev1",
        ao_channels: tuple[str, str, str] = ("ao0", "ao1", "ao2"),
        ai_channels: tuple[str, str] = ("ai0", "ai1"),
        limit_v: float = 10.0,
    ) -> None:
        self.device = device
        self.ao_channels = ao_channels
        self.ai_channels = ai_channels
        self.limit_v = float(limit_v)
        self.sample_rate_hz = 100e3
        self.controller: dict | None = None
        self._last = {"x_ref": 0.0, "u_ff": 0.0, "y": 0.0}
        self._nidaqmx = None

    def open(self) -> dict:
        import nidaqmx  # noqa: F401  (only on a machine with NI-DAQmx)

        self._nidaqmx = nidaqmx
        return {"driver": self.name, "device": self.device, "limit_v": self.limit_v}

    def close(self) -> None:
        self._nidaqmx = None

    def configure(self, sample_rate_hz: float, controller: dict | None) -> dict:
        self.sample_rate_hz = float(sample_rate_hz)
        self.controller = controller
        return {"sample_rate_hz": self.sample_rate_hz, "controller": "analog (stored only)"}

    def _tasks(self, n: int):
        nidaqmx = self._nidaqmx
        from nidaqmx.constants import AcquisitionType

        ao = nidaqmx.Task()
        ai = nidaqmx.Task()
        for ch in self.ao_channels:
            ao.ao_channels.add_ao_voltage_chan(
                f"{self.device}/{ch}", min_val=-self.limit_v, max_val=self.limit_v
            )
        for ch in self.ai_channels:
            ai.ai_channels.add_ai_voltage_chan(f"{self.device}/{ch}")
        for t in (ao, ai):
            t.timing.cfg_samp_clk_timing(
                self.sample_rate_hz, sample_mode=AcquisitionType.FINITE, samps_per_chan=n
            )
        ai.triggers.start_trigger.cfg_dig_edge_start_trig(f"/{self.device}/ao/StartTrigger")
        return ao, ai

    def run_block(self, x_ref_v, u_ff_v, y_v) -> BlockResult:
        data = np.vstack([x_ref_v, u_ff_v, y_v]).astype(float)
        clipped = np.clip(data, -self.limit_v, self.limit_v)
        saturated = int(np.count_nonzero(clipped != data))
        n = data.shape[1]
        ao, ai = self._tasks(n)
        try:
            ao.write(clipped, auto_start=False)
            ai.start()
            ao.start()
            raw = np.asarray(
                ai.read(number_of_samples_per_channel=n, timeout=10.0 + n / self.sample_rate_hz)
            )
            ao.wait_until_done()
        finally:
            ao.close()
            ai.close()
        self._last = {
            "x_ref": float(clipped[0, -1]),
            "u_ff": float(clipped[1, -1]),
            "y": float(clipped[2, -1]),
        }
        return BlockResult(x_hat_v=raw[0], v_z_v=raw[1], saturation={"output_clip": saturated})

    def ramp_to_zero(self, duration_s: float) -> None:
        if self._nidaqmx is None:
            return
        n = max(2, int(duration_s * self.sample_rate_hz))
        ramp = np.linspace(1.0, 0.0, n)
        data = np.vstack(
            [self._last["x_ref"] * ramp, self._last["u_ff"] * ramp, self._last["y"] * ramp]
        )
        ao, ai = self._tasks(n)
        ai.close()
        try:
            ao.write(data, auto_start=True)
            ao.wait_until_done(timeout=5.0 + duration_s)
        finally:
            ao.close()
        self._last = {k: 0.0 for k in self._last}

    def outputs_v(self) -> dict[str, float]:
        return dict(self._last)
