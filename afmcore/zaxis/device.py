"""The z axis as a device capability: the z loop that runs beside a device's x lines.

:class:`TwinZAxis` is what the twin device (:class:`afmcore.pipeline.device.ZAxisDevice`,
e.g. the server's ``SimTwinDevice``) holds for constant-force imaging: a
:class:`~afmcore.zaxis.sim.ZEngine` and its feedforward state, run over each raster line
the x twin has just played — at the line's *true* x (where the tip went), the line's y,
on the tip-traced sample the x twin images, with the x→z coupling of the true x — as
:class:`~afmcore.zaxis.sim.ConstantForceScan` does for a notebook frame. What it adds is the
live scanner's life cycle:

* **approach**: the first z line after the z loop is switched on, a new frame, a stop
  (``ramp_to_zero``) or a change of the sample lands at the set point
  (:meth:`ZEngine.approach`) and runs ``settle_lines`` z lines on that line's heights
  first (the loop settles; the previous-line feedforward gets its first line);
* **guard**: a force-limit or crash-guard trip stops the line
  (:mod:`afmcore.zaxis.safety`); the line reports it (:attr:`ZLineResult.stop_reason`)
  and the engine stays stopped until the next approach re-arms it;
* **frame metrics**: :func:`~afmcore.zaxis.sim.line_metrics` of the line and of the
  frame so far (``frame_`` keys), reset by :meth:`begin_frame`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from afmcore.errors import ParameterError
from afmcore.twin.imaging import pixel_bins
from afmcore.zaxis import kernel as K
from afmcore.zaxis.feedforward import FeedforwardState
from afmcore.zaxis.loop import ZLoopSettings
from afmcore.zaxis.physics import ZTwinParams
from afmcore.zaxis.safety import ZSafety
from afmcore.zaxis.sim import LineSummary, ZEngine, line_metrics

__all__ = ["TwinZAxis", "ZLineResult", "Z_CHANNELS", "z_metrics"]

#: the image channels of a constant-force line: name → unit (topography −z, the measured
#: deflection error, the force error k·(δ − δ_set))
Z_CHANNELS = {"topography": "nm", "error": "nm", "force": "nN"}


def z_metrics(m: dict, prefix: str = "") -> dict:
    """The API's z metrics of :func:`line_metrics` ``m``: ``force_error_max_nN``,
    ``force_error_rms_nN``, ``contact_lost_samples``, ``height_error_rms_nm``,
    ``z_guard_trips`` (force limit + crash guard) and the two kinds, keys prefixed."""
    c = m["counts"]
    out = {
        "force_error_max_nN": m["force_error_max_nN"],
        "force_error_rms_nN": m["force_error_rms_nN"],
        "contact_lost_samples": m["contact_lost_samples"],
        "height_error_rms_nm": m["height_error_rms_nm"],
        "z_guard_trips": c["force_limit_trips"] + c["crash_guard_trips"],
        "z_force_limit_trips": c["force_limit_trips"],
        "z_crash_guard_trips": c["crash_guard_trips"],
        "z_stopped_lines": m["stopped_lines"],
        "z_drive_clip": c["drive_clip"],
    }
    return {prefix + k: v for k, v in out.items()}


@dataclass
class ZLineResult:
    """One constant-force line: ``traces`` over the whole line period
    (``topography_nm``, ``error_nm`` measured deflection error, ``force_error_nn``),
    ``rows`` the image rows (:data:`Z_CHANNELS`, forward half, equal-time bins),
    ``metrics`` this line's and the frame's so far (:func:`z_metrics`), and where the
    guard stopped it: ``stop_index`` (−1: ran to the end; 0 with ``in_approach``: in the
    settle lines before it), ``stop_reason`` ("force limit",
    "crash guard" or None), ``force_limit_nn``."""

    traces: dict
    rows: dict
    metrics: dict
    stop_index: int = -1
    stop_reason: str | None = None
    #: the guard tripped while the line landed (its settle lines), before it was recorded
    in_approach: bool = False
    force_limit_nn: float = 0.0
    samples: int = 0
    line: object = field(default=None, repr=False)  # the ZLine


class TwinZAxis:
    """The z loop of a twin device (module docstring). ``params`` the z twin, ``safety``
    its guard, ``rng`` its noise (default seeded 0), ``settle_lines`` the z lines run on
    the first line's heights at each approach."""

    def __init__(
        self,
        params: ZTwinParams | None = None,
        safety: ZSafety | None = None,
        rng: np.random.Generator | None = None,
        settle_lines: int = 2,
    ) -> None:
        self.params = params or ZTwinParams()
        self.safety = safety or ZSafety()
        self.engine = ZEngine(self.params, None, self.safety, rng)
        self.settle_lines = int(settle_lines)
        self.settings: ZLoopSettings | None = None
        self._ff: FeedforwardState | None = None
        self._approach = True
        self._frame: LineSummary | None = None  # the frame's lines folded into one
        self._frame_stopped = 0  # lines of this frame the guard stopped
        self._frame_trips = (0, 0)  # (force limit, crash guard) trips in this frame
        self._bins: tuple | None = None
        #: the z twin the feedforward predicts from: ``params`` with the coupling ratio the
        #: feedforward uses (:meth:`set_feedforward_coupling`; default the stated one)
        self.ff_params: ZTwinParams = self.params
        self._ff_pending: ZTwinParams | None = None

    def set_feedforward_coupling(self, ratio: float | None) -> None:
        """The x→z coupling ratio (nm/nm) the "coupling"/"both" feedforward predicts with:
        an identified one (:mod:`afmcore.zaxis.coupling_id`), or None: the twin's stated
        ratio. The true coupling the loop sees is unchanged. Takes effect at the next line
        (the line's thread restarts the feedforward state there)."""
        from dataclasses import replace

        if ratio is None:
            new = self.params
        else:
            if isinstance(ratio, bool) or not isinstance(ratio, int | float):
                raise ParameterError("coupling.ratio", f"expected a number, got {ratio!r}")
            cp = replace(self.params.coupling, enabled=True, ratio=float(ratio))  # checks it
            new = replace(self.params, coupling=cp)
        self._ff_pending = new

    def _take_ff_params(self) -> None:
        new, self._ff_pending = self._ff_pending, None
        if new is not None and new != self.ff_params:
            self.ff_params = new
            if self.settings is not None:
                self._ff = FeedforwardState(new, self.settings.feedforward)

    @property
    def enabled(self) -> bool:
        return self.settings is not None

    def configure(self, settings: ZLoopSettings | None) -> None:
        """Run ``settings`` from the next line (None: off). Switching on approaches; a
        change of gains keeps the loop's state, a change of feedforward restarts it."""
        if settings is not None and not isinstance(settings, ZLoopSettings):
            raise ParameterError("z", "expected a ZLoopSettings or None")
        if settings == self.settings:
            return
        if settings is None:
            self.settings, self._ff = None, None
            self._approach = True
            return
        if self.settings is None:
            self._approach = True
        if self._ff is None or self._ff.mode != settings.feedforward:
            self._ff = FeedforwardState(self.ff_params, settings.feedforward)
        self.engine.set_settings(settings)
        self.settings = settings

    def reset(self) -> None:
        """The tip leaves the surface (outputs ramped to rest, another sample): the next
        line approaches again, and the guard is re-armed there."""
        self._approach = True
        if self.settings is not None:
            self._ff = FeedforwardState(self.ff_params, self.settings.feedforward)

    def begin_frame(self) -> None:
        """A new frame: approach at its first line, frame metrics from zero."""
        self.reset()
        self._frame = None
        self._frame_stopped = 0
        self._frame_trips = (0, 0)

    def _add_to_frame(self, line: LineSummary) -> None:
        """Fold ``line`` into the frame's running summary (the max and the sums of
        :func:`line_metrics`, the counters), so a line costs the same late in a frame."""
        f = self._frame
        self._frame_stopped += line.counts["stopped_samples"] > 0
        if f is None:
            self._frame = LineSummary(tuple(line.stats), dict(line.counts), line.stop_index)
            return
        a, *rest = f.stats
        b, *more = line.stats
        stats = (max(a, b), *(x + y for x, y in zip(rest, more, strict=True)))
        counts = {k: f.counts[k] + line.counts[k] for k in K.COUNT_KEYS}
        self._frame = LineSummary(stats, counts, f.stop_index)

    def _pixel_bins(self, n_fwd: int, pixels: int) -> tuple:
        b = self._bins
        if b is None or b[0] != (n_fwd, pixels):
            idx = pixel_bins(n_fwd, pixels)
            b = self._bins = ((n_fwd, pixels), idx, 1.0 / np.bincount(idx, None, pixels))
        return b[1], b[2]

    def run_line(
        self, surface_nm: np.ndarray, x_true_um: np.ndarray, x_opt_um, n_forward: int, pixels: int
    ) -> ZLineResult | None:
        """The z line over the tip-traced heights ``surface_nm`` along the true x
        ``x_true_um`` (µm; the coupling is ratio·x), with the feedforward for the planned
        ``x_opt_um``; images binned over the first ``n_forward`` samples into ``pixels``.
        None when the z loop is off."""
        if self.settings is None:
            return None
        if self._ff_pending is not None:
            self._take_ff_params()
        eng, ff = self.engine, self._ff
        before = eng.counts.copy()
        cp = self.params.coupling
        coup = (cp.ratio if cp.enabled else 0.0) * np.asarray(x_true_um, float) * 1e3
        surf = np.ascontiguousarray(surface_nm, dtype=float)
        if self._approach:
            eng.rearm()
            eng.approach(float(surf[0]), float(coup[0]))
            for _ in range(self.settle_lines):
                ff.learn(eng.run_line(surf, coup, ff.drive_v(x_opt_um)), x_opt_um)
            self._approach = False
        zl = eng.run_line(surf, coup, ff.drive_v(x_opt_um))
        ff.learn(zl, x_opt_um)
        summary = LineSummary(zl.stats, zl.counts, zl.stop_index)
        self._add_to_frame(summary)
        k_n = self.params.cantilever.spring_constant_n_per_m
        sp = self.settings.setpoint_nm
        idx, inv_cnt = self._pixel_bins(int(n_forward), int(pixels))
        topo, err, force = (np.zeros((1, int(pixels))) for _ in range(3))
        K.bin_images(zl.out, int(n_forward), idx, inv_cnt, sp, k_n, topo, err, force, 0)
        err = err / self.params.cantilever.deflection_v_per_nm - sp
        # the guard's trips of this line and of its approach (a settle line may trip it)
        d = dict(zip(K.COUNT_KEYS, (eng.counts - before).tolist(), strict=True))
        trips = (int(d["force_limit_trips"]), int(d["crash_guard_trips"]))
        self._frame_trips = tuple(a + b for a, b in zip(self._frame_trips, trips, strict=True))
        # stopped in this line, or already in a settle line before it (then from its start)
        stop = zl.stop_index if zl.stop_index >= 0 else (0 if eng.stopped else -1)
        reason = None
        if stop >= 0:
            reason = "force limit" if trips[0] or not trips[1] else "crash guard"
        line_m = z_metrics(line_metrics([summary]))
        frame_m = z_metrics(line_metrics([self._frame]), "frame_")
        frame_m["frame_z_stopped_lines"] = self._frame_stopped
        for prefix, m, (f, c) in (("", line_m, trips), ("frame_", frame_m, self._frame_trips)):
            m.update(
                {
                    prefix + "z_guard_trips": f + c,
                    prefix + "z_force_limit_trips": f,
                    prefix + "z_crash_guard_trips": c,
                }
            )
        return ZLineResult(
            traces={
                "topography_nm": zl.topography_nm,
                "error_nm": zl.measured_deflection_error_nm,
                "force_error_nn": zl.force_error_nn,
            },
            rows={"topography": topo[0], "error": err[0], "force": force[0]},
            metrics={**line_m, **frame_m},
            stop_index=int(stop),
            in_approach=bool(zl.stop_index < 0 and stop >= 0),
            stop_reason=reason,
            force_limit_nn=float(self.safety.force_limit_nn),
            samples=len(surf),
            line=zl,
        )
