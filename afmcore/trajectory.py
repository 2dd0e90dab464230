"""Raster-scan trajectories (§2.1, Fig. 1b).

x is a triangle at the scan (line) rate, centred on 0: the forward half (left → right)
is imaged with y held; during the return half y steps to the next line. A line has an
integer number of samples, so the line rate actually run is ``sample_rate_hz /
samples_per_line`` (reported as ``line_rate_hz``), as on a real DAQ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmcore.errors import ParameterError
from afmcore.jsonout import fields_dict
from afmcore.validation import CheckedFields, check_int, check_positive, checked

__all__ = ["RasterScan", "triangle_wave"]


def triangle_wave(n_samples: int, amplitude_pp: float) -> np.ndarray:
    """One period of a centred triangle: rises from −A/2 to +A/2 over the first half."""
    n = check_int(n_samples, "n_samples", 4, 100_000_000)
    a = check_positive(amplitude_pp, "amplitude_pp")
    phase = np.arange(n) / n  # [0, 1)
    tri = np.where(phase < 0.5, 2 * phase, 2 - 2 * phase)  # 0 → 1 → 0
    return a * (tri - 0.5)


@dataclass(frozen=True)
class RasterScan(CheckedFields):
    """A square raster of ``pixels`` lines of ``pixels`` pixels over ``scan_size_um``."""

    scan_size_um: float = checked(2.4, check_positive)
    scan_rate_hz: float = checked(30.0, check_positive)
    pixels: int = checked(256, check_int, 2, 8192)
    sample_rate_hz: float = checked(100_000.0, check_positive)

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.samples_per_line
        if n < 2 * self.pixels:
            raise ParameterError(
                "sample_rate_hz",
                f"{self.sample_rate_hz} Hz gives {n} samples per line at "
                f"{self.scan_rate_hz} Hz; need at least 2·pixels = {2 * self.pixels}",
            )

    @property
    def samples_per_line(self) -> int:
        return max(1, int(round(self.sample_rate_hz / self.scan_rate_hz)))

    @property
    def line_rate_hz(self) -> float:
        """The line rate actually run (integer samples per line)."""
        return self.sample_rate_hz / self.samples_per_line

    @property
    def line_period_s(self) -> float:
        return self.samples_per_line / self.sample_rate_hz

    @property
    def frame_duration_s(self) -> float:
        return self.pixels * self.line_period_s

    @property
    def forward_slice(self) -> slice:
        """Samples of the forward (imaged) half of a line."""
        return slice(0, self.samples_per_line // 2)

    def t_line_s(self) -> np.ndarray:
        return np.arange(self.samples_per_line) / self.sample_rate_hz

    def x_line_um(self) -> np.ndarray:
        """Desired x over one line period (the triangle x_d), µm."""
        return triangle_wave(self.samples_per_line, self.scan_size_um)

    def pixel_x_um(self) -> np.ndarray:
        """Desired x at the centres of the image columns, µm."""
        a = self.scan_size_um
        return -a / 2 + a * (np.arange(self.pixels) + 0.5) / self.pixels

    def pixel_y_um(self) -> np.ndarray:
        """Desired y of each image row, µm (row 0 first)."""
        a = self.scan_size_um
        return -a / 2 + a * (np.arange(self.pixels) + 0.5) / self.pixels

    def y_line_um(self, line: int) -> np.ndarray:
        """Desired y over line ``line``: held on the forward half, stepping on the return."""
        i = check_int(line, "line", 0, self.pixels - 1)
        ys = self.pixel_y_um()
        n = self.samples_per_line
        half = n // 2
        y = np.full(n, ys[i])
        nxt = ys[i + 1] if i + 1 < self.pixels else ys[i]
        y[half:] = ys[i] + (nxt - ys[i]) * (np.arange(n - half) + 1) / (n - half)
        return y

    def to_dict(self) -> dict:
        return fields_dict(
            self, samples_per_line=self.samples_per_line, line_rate_hz=self.line_rate_hz
        )
