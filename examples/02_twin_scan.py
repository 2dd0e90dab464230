"""Scan collagen on the digital twin, line by line, and switch approach mid-frame.

The twin starts a 2.4 µm × 2.4 µm frame at a 90 Hz line rate with the DC-gain approach
(open loop, Eq. 11) and, half way down, switches to the inversion-based approach
(notch + PID feedback + optimal-inverse feedforward, Eq. 12) — as a user would with the
dashboard's mode switch. The top half of the image is smeared and twisted like Fig. 5(d),
the bottom half sharp like Fig. 6(c). The per-line e_max drops from ≈ 18 % to ≈ 1.5 %.

Run: ``python examples/02_twin_scan.py [OUT.png]`` (writes the image when given a path).
"""

from __future__ import annotations

import sys
import threading

import numpy as np

from afmcore.colormap import to_rgb
from afmcore.twin import TwinScanner


def main(out_png: str | None = None, pixels: int = 128, rate_hz: float = 90.0):
    sc = TwinScanner(mode="dc", scan_size_um=2.4, scan_rate_hz=rate_hz, pixels=pixels, seed=1)
    stop = threading.Event()  # a server would set this to stop mid-frame

    def switch(i: int, scanner: TwinScanner):
        return {"mode": "inv"} if i == pixels // 2 else None

    for line in sc.scan_frame(stop=stop, before_line=switch):
        if line.index % (pixels // 8) == 0 or line.index == pixels // 2:
            print(
                f"line {line.index:3d}  t = {line.t0_s:6.3f} s  mode {line.mode:3s}  "
                f"e_max {line.e_max_pct:5.2f} %  e_rms {line.e_rms_pct:5.2f} %  "
                f"frame so far e_max {line.metrics_so_far['e_max_pct']:5.2f} %  "
                f"clipped {sum(line.saturation.values())}"
            )
    fr = sc.last_frame
    top, bottom = fr.image_v[: pixels // 2], fr.image_v[pixels // 2 :]
    t_top, t_bot = fr.truth_v[: pixels // 2], fr.truth_v[pixels // 2 :]
    from afmcore.twin import distortion

    px = 2400 / pixels
    print(f"frame: {fr.lines} lines, modes {fr.modes}, complete={fr.complete}")
    print(f"  DC-gain half:         {distortion(top, t_top, px)}")
    print(f"  inversion-based half: {distortion(bottom, t_bot, px)}")
    if out_png:
        from afmtune.images import write_png  # Pillow, at the edge

        img = fr.normalized
        write_png(out_png, to_rgb(img, float(np.nanmin(img)), float(np.nanmax(img)), scale=2))
        print(f"wrote {out_png}")
    return fr


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
