"""TwinScanner: a streaming, line-by-line raster scan of the digital twin.

See the package docstring (:mod:`afmcore.twin`) for the API summary. One raster line is
one period of the x triangle (forward half imaged, return half not); lines follow one
another without a break, and the loop state (plant, controller, hysteresis, creep, delay)
is continuous across lines and frames.

The scanner is the twin device (:class:`~afmcore.twin.device.TwinDevice`) plus the one
raster runner (:class:`~afmcore.pipeline.runner.RasterRunner`: calibration, planning of
Eqs. 9–12, positioning, block play, measurement, the learned feedforward of mode "ilc")
plus the sample — the same runner the server's scanner uses.

Batches: while nothing changes, ``scan_frame`` plays up to ``batch_lines`` lines of the
same drive in one kernel call and yields them one by one. It runs ahead speculatively:
when a line-level change is requested (``update``), ``stop`` is set or the generator is
closed while a batch is being yielded, the twin is rewound exactly to the end of the last
line yielded (:meth:`TwinDevice.rewind`) and the change applies to the very next line, so
the output is bit for bit that of a line-by-line scan. With ``before_line`` the scan goes
line by line (the callback may look at the scanner before each line).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from afmcore.feedback import ControllerDesign, paper_design
from afmcore.ilc import (
    DriveLimits,
    IlcLearner,
    IlcSettings,
    IlcStatus,
    LearnedFeedforward,
    ModelUncertainty,
)
from afmcore.inversion import InversionWeights
from afmcore.metrics import TrackingMetrics, tracking_metrics
from afmcore.models import ZpkModel
from afmcore.pipeline.plan import LineDrive
from afmcore.pipeline.runner import FrameAccumulator, Played, RasterRunner
from afmcore.scan_rules import MIN_REFERENCE_FRACTION, MODES
from afmcore.trajectory import RasterScan
from afmcore.twin.amplifier import SATURATION_KEYS
from afmcore.twin.device import TwinDevice
from afmcore.twin.imaging import distortion, ground_truth_image, normalize_eq13
from afmcore.twin.profile import TwinProfile, default_twin_profile
from afmcore.twin.sample import CollagenSample, generate_collagen
from afmcore.validation import check_int, check_positive

__all__ = [
    "MODES",
    "MIN_REFERENCE_FRACTION",
    "BATCH_LINES",
    "LineResult",
    "XBlock",
    "FrameResult",
    "TwinScanner",
]

#: Lines played per kernel call while nothing changes (see the module docstring).
BATCH_LINES = 16
_LINE_KEYS = ("mode", "design", "cutoff_hz", "weights", "inverse_model", "scan_rate_hz", "ilc")


_FRAME_KEYS = ("scan_size_um", "pixels")


@dataclass(slots=True)
class LineResult:
    """One raster line (one period of the x triangle), as the scan produced it.

    Arrays cover the whole line period (forward half first): ``x_um`` (true position),
    ``sensor_v`` (the position sensor's reading x̂, V; ``x_sensor_um`` = 18.9 µm/V × x̂,
    noise and ADC included), ``x_opt_um`` (the optimal trajectory, Eq. 10; shared between lines — do
    not modify), ``error_um`` = x_opt − x (true), ``u_v`` (applied drive).
    ``deflection_row_v`` is the imaged row (forward half, ``pixels`` columns, V) or None
    without imaging. ``e_max_pct``/``e_rms_pct`` are Eqs. 14–15 for this line and
    :attr:`metrics` adds Eq. 16 (computed on first access); they use the error named by
    ``metrics_on`` — "sensor" (x_opt − x_sensor, as the paper measured) or "true".
    ``metrics_so_far`` aggregates the frame's lines (max of e_max, sample-weighted RMS).
    ``saturation`` counts clipped samples in this line, ``saturation_total`` since the
    scanner was created (dicts keyed by :data:`SATURATION_KEYS`, built on access).
    """

    frame: int
    index: int
    t0_s: float
    sample_rate_hz: float
    mode: str
    scan_rate_hz: float
    scan_size_um: float
    y_um: float
    x_um: np.ndarray
    x_opt_um: np.ndarray
    error_um: np.ndarray
    u_v: np.ndarray
    sensor_v: np.ndarray
    sensor_um_per_v: float
    deflection_row_v: np.ndarray | None
    e_max_pct: float
    e_rms_pct: float
    so_far: tuple  # (lines, e_max_pct, e_rms_pct) over the frame so far
    sat: tuple  # clipped samples in this line, in SATURATION_KEYS order
    sat_total: tuple  # … since the scanner was created
    resonance_hz: float = 486.0
    metrics_on: str = "sensor"
    #: mode "ilc": the learner's status after this line (None in the other modes)
    ilc: IlcStatus | None = None
    _metrics: TrackingMetrics | None = field(default=None, repr=False)

    @property
    def n_samples(self) -> int:
        return len(self.x_um)

    @property
    def t_s(self) -> np.ndarray:
        return self.t0_s + np.arange(self.n_samples) / self.sample_rate_hz

    @property
    def metrics_so_far(self) -> dict:
        return dict(zip(("lines", "e_max_pct", "e_rms_pct"), self.so_far, strict=True))

    @property
    def saturation(self) -> dict:
        return dict(zip(SATURATION_KEYS, self.sat, strict=True))

    @property
    def saturation_total(self) -> dict:
        return dict(zip(SATURATION_KEYS, self.sat_total, strict=True))

    @property
    def x_sensor_um(self) -> np.ndarray:
        """The position sensor's reading in µm (18.9 µm/V × x̂, noise and ADC included)."""
        return self.sensor_v * self.sensor_um_per_v

    @property
    def error_sensor_um(self) -> np.ndarray:
        """x_opt − the sensor's reading of x (what a real instrument measures)."""
        return self.x_opt_um - self.x_sensor_um

    @property
    def metrics_error_um(self) -> np.ndarray:
        """The error the metrics use: ``error_sensor_um`` or ``error_um`` (see
        ``TwinProfile.metrics_on``)."""
        return self.error_sensor_um if self.metrics_on == "sensor" else self.error_um

    @property
    def metrics(self) -> TrackingMetrics:
        if self._metrics is None:
            self._metrics = self._compute_metrics()
        return self._metrics

    def _compute_metrics(self) -> TrackingMetrics:
        return tracking_metrics(
            self.metrics_error_um,
            self.x_opt_um,
            self.scan_rate_hz,
            self.sample_rate_hz,
            self.resonance_hz,
        )

    def to_dict(self, arrays: bool = True, decimate: int = 1) -> dict:
        """JSON-friendly form; ``decimate`` > 1 keeps every n-th sample of the arrays."""
        d = {
            "frame": self.frame,
            "index": self.index,
            "t0_s": self.t0_s,
            "sample_rate_hz": self.sample_rate_hz,
            "mode": self.mode,
            "scan_rate_hz": self.scan_rate_hz,
            "scan_size_um": self.scan_size_um,
            "y_um": self.y_um,
            "e_max_pct": self.e_max_pct,
            "e_rms_pct": self.e_rms_pct,
            "metrics_on": self.metrics_on,
            "metrics": self.metrics.to_dict(),
            "metrics_so_far": dict(self.metrics_so_far),
            "saturation": dict(self.saturation),
            "saturation_total": dict(self.saturation_total),
        }
        if self.ilc is not None:
            d["ilc"] = self.ilc.to_dict()
        if arrays:
            s = slice(None, None, max(1, int(decimate)))
            for k in ("t_s", "x_um", "x_opt_um", "error_um", "u_v", "x_sensor_um"):
                d[k] = getattr(self, k)[s].tolist()
            row = self.deflection_row_v
            d["deflection_row_v"] = None if row is None else row.tolist()
        return d


@dataclass
class FrameResult:
    """A (possibly partial) frame. ``image_v`` is the raw deflection image (V), rows not
    scanned are NaN; ``truth_v``, ``normalized`` (Eq. 13 over this frame) and
    ``distortion`` are computed on first access."""

    index: int
    scan: RasterScan
    image_v: np.ndarray
    lines: int
    complete: bool
    modes: list[str]
    metrics: dict
    saturation: dict
    _traced: CollagenSample | None = field(default=None, repr=False)
    _imaging: object = field(default=None, repr=False)

    @cached_property
    def truth_v(self) -> np.ndarray | None:
        if self._traced is None:
            return None
        return ground_truth_image(self._traced, self.scan, self._imaging)

    @cached_property
    def normalized(self) -> np.ndarray:
        return normalize_eq13([self.image_v])[0]

    @cached_property
    def distortion(self) -> dict | None:
        if self.truth_v is None:
            return None
        pixel_nm = self.scan.scan_size_um * 1e3 / self.scan.pixels
        return distortion(self.image_v, self.truth_v, pixel_nm)


@dataclass(frozen=True, slots=True)
class XBlock:
    """A batch of raster lines as :meth:`TwinScanner.scan_frame_blocks` yields it:
    ``first_line`` (the frame row of its first line), ``x_um`` (lines × samples, the true
    x of each line — row j is :attr:`LineResult.x_um` of line ``first_line + j``; a new
    array per batch), ``y_um`` (each line's y, a list), ``x_opt_um`` (the optimal
    trajectory shared by the lines — do not modify) and ``scan_rate_hz`` (the line rate
    run)."""

    first_line: int
    x_um: np.ndarray
    y_um: list
    x_opt_um: np.ndarray
    scan_rate_hz: float

    @property
    def lines(self) -> int:
        return int(self.x_um.shape[0])


class TwinScanner:
    """The digital-twin scanner, scanning line by line.

    Parameters: ``profile`` (default :func:`default_twin_profile`), ``design`` (notch +
    PID, default the paper's), ``mode`` ("dc" | "fb" | "inv" | "ilc"), ``scan_size_um``,
    ``scan_rate_hz`` (line rate; the rate run is ``sample_rate/round(sample_rate/rate)``),
    ``pixels``, ``cutoff_hz`` (optimal-inverse cutoff, §4.2; ``update(weights=...)`` sets
    full :class:`InversionWeights`, ``update(inverse_model=...)`` the model G_x (V → µm)
    the feedforward inverts, default the profile's nominal one), ``seed`` or ``rng`` (a
    :class:`numpy.random.Generator`; split into independent streams for the noise and
    the sample), ``sample`` (a :class:`CollagenSample` to image; default a generated one
    for the scan size), ``imaging`` (False skips the deflection channel), ``settle_s``
    (time the loop runs before the first imaged line, at least two lines), ``preroll_s``
    (duration of the smooth move from the last commanded position to the raster start),
    ``batch_lines`` (lines per kernel call while nothing changes, 1–256; the output does
    not depend on it), ``ilc`` (:class:`~afmcore.ilc.IlcSettings` of mode "ilc";
    ``update(ilc=...)`` changes them, keeping what was learned), ``ilc_uncertainty`` (the
    nominal model's stated uncertainty, :class:`~afmcore.ilc.ModelUncertainty`, e.g.
    ``ModelUncertainty.from_fit`` of the fit that gave it; default the paper's Fig. 2).

    Mode "ilc" (:mod:`afmcore.ilc`): feedback + a feedforward learned line by line, seeded
    with u_opt; ``ilc_learner`` (:class:`~afmcore.ilc.IlcLearner`, limits from the
    profile's amplifier; ``ilc_uncertainty``, the model's stated uncertainty — never the
    twin's true response) learns after every
    line from the sensor-measured error; ``ilc_status`` and ``LineResult.ilc`` report it.
    Its drive changes every line, so in this mode lines are played one by one (no batch).

    ``runner`` (:class:`RasterRunner`) plans, plays and measures; ``planner`` is its
    planner, ``device`` the :class:`TwinDevice`, ``engine`` the device's engine.
    """

    def __init__(
        self,
        profile: TwinProfile | None = None,
        design: ControllerDesign | None = None,
        *,
        mode: str = "inv",
        scan_size_um: float = 2.4,
        scan_rate_hz: float = 30.0,
        pixels: int = 256,
        cutoff_hz: float = 650.0,
        seed: int | None = 0,
        rng: np.random.Generator | None = None,
        sample: CollagenSample | None = None,
        imaging: bool = True,
        settle_s: float = 0.2,
        preroll_s: float = 0.02,
        batch_lines: int = BATCH_LINES,
        ilc: IlcSettings | None = None,
        ilc_uncertainty: ModelUncertainty | None = None,
    ) -> None:
        self.profile = prof = profile or default_twin_profile()
        if rng is None:
            seqs = np.random.SeedSequence(seed).spawn(2)
            rng_engine, self._rng_sample = (np.random.default_rng(s) for s in seqs)
        else:
            rng_engine, self._rng_sample = rng.spawn(2)
        # y in µm (y_um_per_v = 1): the slow axis of the in-process twin has no V stage
        self.device = TwinDevice(prof, rng_engine, y_um_per_v=1.0)
        self.engine = self.device.engine
        self.fs = prof.sample_rate_hz
        self.batch_lines = check_int(batch_lines, "batch_lines", 1, 256)
        self.imaging = bool(imaging)
        self.resonance_hz = prof.scanner.g_sensor.resonance_hz()
        self._nominal = prof.scanner.g_position  # (a property that builds a new model)
        amp = prof.amplifier
        self.ilc_learner = IlcLearner(
            self._validate({"ilc": ilc})["ilc"] if ilc is not None else None,
            DriveLimits(amp.v_min, amp.v_max, amp.slew_v_per_s),
            ilc_uncertainty,  # the model's stated uncertainty, never the twin's truth
        )
        self.runner = RasterRunner(
            self.device,
            settle_s=check_positive(settle_s, "settle_s"),
            preroll_s=check_positive(preroll_s, "preroll_s"),
            calibrate_dc_gain=prof.calibrate_dc_gain,
            calibration_rate_hz=prof.calibration_rate_hz,
            use_true_position=prof.metrics_on == "true",
            feedforward=LearnedFeedforward(
                self.ilc_learner,
                sensor_um_per_v=prof.scanner.sensor_um_per_v,
                prewarp_hz=prof.prewarp_hz,
            ),
        )
        self.planner = self.runner.planner
        self._t_yield: float | None = None  # scanner time at the yielded line's end
        self._lock = threading.Lock()
        self._pending: dict = {}
        self._raster: tuple = (None, None)
        self._design = design or paper_design()
        self._weights = InversionWeights(cutoff_hz=650.0)
        self._inv_model: ZpkModel | None = None
        self._mode, self._rate, self._size, self._pixels = "inv", 30.0, 2.4, 256
        first = dict(mode=mode, cutoff_hz=cutoff_hz, scan_rate_hz=scan_rate_hz, pixels=pixels)
        self._apply(self._validate(dict(first, scan_size_um=scan_size_um)))
        RasterScan(self._size, self._rate, self._pixels, self.fs)  # validates the combination
        self._sample_given = sample
        self._samples: dict[float, CollagenSample] = {}
        self.frame_index = 0
        self.last_frame: FrameResult | None = None

    # --- parameters ---------------------------------------------------------------
    @staticmethod
    def _validate(changes: dict) -> dict:
        out = {}
        for k, v in changes.items():
            if k == "mode":
                if v not in MODES:
                    raise ValueError(f"mode: must be one of {MODES}, got {v!r}")
            elif k == "design":
                if not isinstance(v, ControllerDesign):
                    raise ValueError("design: expected a ControllerDesign")
            elif k == "cutoff_hz":
                if not (isinstance(v, int | float) and v > 0) or v != v:
                    raise ValueError(f"cutoff_hz: must be > 0 (inf allowed), got {v}")
                v = float(v)
            elif k == "weights":
                if not isinstance(v, InversionWeights):
                    raise ValueError("weights: expected an InversionWeights")
            elif k == "inverse_model":
                if v is not None:
                    if not isinstance(v, ZpkModel):
                        raise ValueError("inverse_model: expected a ZpkModel (V → µm) or None")
                    if not v.is_stable():
                        raise ValueError("inverse_model: the model must be stable")
                    v.dc_gain()  # raises for a pole at s = 0
            elif k == "ilc":
                if not isinstance(v, IlcSettings):
                    raise ValueError("ilc: expected an IlcSettings")
            elif k in ("scan_rate_hz", "scan_size_um"):
                v = check_positive(v, k)
            elif k == "pixels":
                v = check_int(v, "pixels", 2, 8192)
            else:
                raise ValueError(f"{k}: not a scanner setting ({_LINE_KEYS + _FRAME_KEYS})")
            out[k] = v
        return out

    def update(self, **changes) -> None:
        """Request changes (thread-safe). ``mode``, ``design``, ``cutoff_hz``, ``weights``
        (:class:`InversionWeights`; ``cutoff_hz`` changes only its cutoff),
        ``inverse_model`` (:class:`ZpkModel` V → µm, or None for the nominal model) and
        ``scan_rate_hz`` take effect at the start of the next line; ``scan_size_um`` and
        ``pixels`` at the start of the next frame. Invalid values raise here."""
        valid = self._validate(changes)
        with self._lock:
            merged = {
                "scan_size_um": self._size,
                "scan_rate_hz": self._rate,
                "pixels": self._pixels,
                **self._pending,
                **valid,
            }
            RasterScan(
                merged["scan_size_um"], merged["scan_rate_hz"], merged["pixels"], self.fs
            )  # raises if the combination is impossible
            self._pending.update(valid)

    def _apply(self, changes: dict) -> None:
        for k, v in changes.items():
            if k == "cutoff_hz":
                self._weights = replace(self._weights, cutoff_hz=v)
            elif k == "ilc":
                self.ilc_learner.configure(settings=v)
            elif k == "scan_size_um":
                if v != self._size:
                    self.runner.positioned = False
                self._size = v
            else:
                attr = {"inverse_model": "_inv_model", "scan_rate_hz": "_rate"}.get(k, "_" + k)
                setattr(self, attr, v)

    def _apply_pending(self, frame_start: bool) -> None:
        if not self._pending:  # racy read is fine: a change seen late applies next line
            return
        with self._lock:
            now = {k: v for k, v in self._pending.items() if k in _LINE_KEYS or frame_start}
            for k in now:
                del self._pending[k]
        if now:
            self._apply(now)

    def _line_change_pending(self) -> bool:
        """A change that applies at the next line is waiting (racy read, see above)."""
        p = self._pending
        return bool(p) and any(k in p for k in _LINE_KEYS)

    mode = property(lambda self: self._mode, lambda self, v: self.update(mode=v))
    design = property(lambda self: self._design, lambda self, v: self.update(design=v))
    cutoff_hz = property(
        lambda self: self._weights.cutoff_hz, lambda self, v: self.update(cutoff_hz=v)
    )
    weights = property(lambda self: self._weights, lambda self, v: self.update(weights=v))
    inverse_model = property(
        lambda self: self._inv_model, lambda self, v: self.update(inverse_model=v)
    )
    scan_rate_hz = property(lambda self: self._rate, lambda self, v: self.update(scan_rate_hz=v))
    scan_size_um = property(lambda self: self._size, lambda self, v: self.update(scan_size_um=v))
    pixels = property(lambda self: self._pixels, lambda self, v: self.update(pixels=v))

    ilc_settings = property(
        lambda self: self.ilc_learner.settings, lambda self, v: self.update(ilc=v)
    )

    ilc_status = property(lambda self: self.ilc_learner.status, doc="The learner's IlcStatus.")

    @property
    def scan(self) -> RasterScan:
        """The raster currently run."""
        key = (self._size, self._rate, self._pixels)
        if self._raster[0] != key:
            self._raster = (key, RasterScan(*key, self.fs))
        return self._raster[1]

    @property
    def t_s(self) -> float:
        """Scanner time (s) since creation (while a line of a batch is being yielded: at
        the end of that line)."""
        t = self._t_yield
        return self.engine.t_s if t is None else t

    # --- derived quantities -------------------------------------------------------
    def dc_gain_um_per_v(self, scan_size_um: float | None = None) -> float:
        """k of Eq. 11: calibrated on a slow scan of this size (§4.2, the runner's one
        calibration) when the profile says so, else the nominal model's DC gain."""
        size = self._size if scan_size_um is None else scan_size_um
        return self.runner.dc_gain(self._model(), size)

    def sample(self, scan_size_um: float | None = None) -> CollagenSample:
        """The (tip-dilated) sample the deflection reads for this scan size."""
        size = self._size if scan_size_um is None else scan_size_um
        if size not in self._samples:
            raw = self._sample_given
            if raw is None or abs(raw.scan_size_um - size) > 1e-12:
                raw = generate_collagen(size, self._rng_sample, self.profile.sample)
            self._samples[size] = raw.dilated(self.profile.imaging.tip_radius_nm)
        return self._samples[size]

    def _model(self) -> ZpkModel:
        """The model the feedforward inverts (V → µm): ``inverse_model`` or the nominal."""
        return self._inv_model if self._inv_model is not None else self._nominal

    def line_drive(self) -> LineDrive:
        """The drive the current settings plan for a line (Eqs. 9–12; mode "ilc": its
        seed u_opt), as the next line would play it — without playing anything."""
        return self.runner.plan(
            model=self._model(),
            reference_scale=self.profile.scanner.reference_scale,
            mode=self._mode,
            weights=self._weights,
            raster=self.scan,
        )

    # --- running ------------------------------------------------------------------
    def _run(self, raster: RasterScan, line: int, lines: int, image: bool) -> Played:
        return self.runner.run(
            model=self._model(),
            reference_scale=self.profile.scanner.reference_scale,
            mode=self._mode,
            weights=self._weights,
            design=self._design,
            raster=raster,
            line=line,
            lines=lines,
            image=image,
            resonance_hz=self.resonance_hz,
        )

    def _line(self, p: Played, j: int, index: int, y_um: float, so_far: tuple, tot) -> LineResult:
        d, m = p.drive, p.measured
        x = p.x_true_um[j]
        return LineResult(
            frame=self.frame_index,
            index=index,
            t0_s=float(p.t0_s[j]),
            sample_rate_hz=self.fs,
            mode=d.mode,
            scan_rate_hz=d.line_rate_hz,
            scan_size_um=d.scan_size_um,
            y_um=y_um,
            x_um=x,
            x_opt_um=d.x_opt_um,
            error_um=d.x_opt_um - x,
            u_v=p.u_v[j],
            sensor_v=p.x_hat_v[j],
            sensor_um_per_v=self.device.sensor_um_per_v,
            deflection_row_v=None if m.row_v is None else m.row_v[j],
            e_max_pct=float(m.e_max_pct[j]),
            e_rms_pct=float(m.e_rms_pct[j]),
            so_far=so_far,
            sat=tuple(p.sat[j].tolist()),
            sat_total=tot,
            resonance_hz=self.resonance_hz,
            metrics_on=self.profile.metrics_on,
            ilc=p.learned,
        )

    def steady_state_line(self) -> LineResult:
        """Position and settle (if needed), then run and return one line without imaging
        — the steady-state period the paper's Tables 1–2 are measured on."""
        self._apply_pending(frame_start=True)
        p = self._run(self.scan, 0, 1, False)
        m = p.measured
        tot = tuple(self.engine.counts.tolist())
        return self._line(p, 0, -1, 0.0, (1, float(m.e_max_pct[0]), float(m.e_rms_pct[0])), tot)

    def scan_frame(
        self,
        stop: threading.Event | None = None,
        before_line: Callable[[int, TwinScanner], dict | None] | None = None,
        max_lines: int | None = None,
    ) -> Iterator[LineResult]:
        """Scan one frame, yielding a :class:`LineResult` per raster line.

        Stops early when ``stop`` is set (checked before each line, and again after
        ``before_line``) or when the generator is closed; ``before_line(index, scanner)``
        may return a dict of changes (as for :meth:`update`) applied to that line. When the
        generator finishes or is closed, :attr:`last_frame` holds the :class:`FrameResult`.

        Without ``before_line``, lines are played in batches of up to ``batch_lines`` and
        yielded one by one; a change, a stop or a close while a batch is being yielded
        rewinds the twin exactly to the last line yielded (module docstring), so the
        lines, the state afterwards and :attr:`t_s` are those of a line-by-line scan.
        """
        return self._frame(stop, before_line, max_lines, None)

    def scan_frame_blocks(
        self, max_lines: int | None = None, batch_lines: int | None = None
    ) -> Iterator[XBlock]:
        """Scan one frame as :meth:`scan_frame` does, yielding each kernel batch as one
        :class:`XBlock` (the true x of its lines, their y, the drive) instead of a
        :class:`LineResult` per line: the same lines, the same twin state afterwards and
        the same :attr:`last_frame`, without a per-line Python object. For consumers that
        read only x (the 3-axis twin's z loop: x does not depend on z). ``batch_lines``
        (default the scanner's) caps the lines per batch, 1–256 (the lines do not depend
        on it). A change requested with :meth:`update` while a block is being consumed
        applies from the next block (the block's lines were all played); closing the
        generator after a block leaves the twin at that block's end; :attr:`t_s` while a
        block is consumed is the time at its end."""
        batch = (
            self.batch_lines
            if batch_lines is None
            else check_int(batch_lines, "batch_lines", 1, 256)
        )
        return self._frame(None, None, max_lines, batch)

    def _frame(self, stop, before_line, max_lines, block_lines):
        """The frame loop of :meth:`scan_frame` (``block_lines`` None: a LineResult per
        line) and :meth:`scan_frame_blocks` (an XBlock per batch of up to
        ``block_lines`` lines)."""
        self._apply_pending(frame_start=True)
        raster = self.scan
        traced = self.sample() if self.imaging else None
        self.device.set_topography(traced)
        frame = FrameAccumulator(raster)
        ys = raster.pixel_y_um().tolist()
        limit = 8192 if max_lines is None else check_int(max_lines, "max_lines", 0, 8192)
        n_lines = min(raster.pixels, limit)
        blocks = block_lines is not None
        if blocks:
            batch = block_lines
        else:
            batch = 1 if before_line is not None else self.batch_lines
        fs = self.fs
        p: Played | None = None
        kept = 0
        try:
            i = 0
            while i < n_lines:
                if stop is not None and stop.is_set():
                    break
                if before_line is not None:
                    ch = before_line(i, self)
                    if ch:
                        self.update(**ch)
                    if stop is not None and stop.is_set():
                        break
                self._apply_pending(frame_start=False)
                p = self._run(self.scan, i, min(batch, n_lines - i), traced is not None)
                k, n = p.lines, p.drive.samples_per_line
                if blocks:  # the whole batch, one object
                    frame.add_block(p, k)
                    kept = k
                    d = p.drive
                    yield XBlock(i, p.x_true_um, ys[i : i + k], d.x_opt_um, d.line_rate_hz)
                    p.keep(kept)
                    p = None
                    i += kept
                    continue
                s_end = self.engine.samples
                # clipped samples since creation at each line's end
                after = np.cumsum(p.sat[::-1], axis=0)[::-1] - p.sat
                tot_l = (self.engine.counts - after).tolist()
                kept = 0
                for j in range(k):
                    if j > 0 and (
                        (stop is not None and stop.is_set()) or self._line_change_pending()
                    ):
                        break
                    frame.add(p, j)
                    kept = j + 1
                    self._t_yield = (s_end - (k - j - 1) * n) / fs if k > 1 else None
                    so_far = (frame.lines, frame.e_max_pct, frame.e_rms_pct)
                    yield self._line(p, j, i + j, ys[i + j], so_far, tuple(tot_l[j]))
                self._t_yield = None
                p.keep(kept)
                p = None
                i += kept
        finally:
            self._t_yield = None
            if p is not None:
                p.keep(kept)
            sat = frame.saturation
            self.last_frame = FrameResult(
                index=self.frame_index,
                scan=raster,
                image_v=frame.image,
                lines=frame.lines,
                complete=frame.lines == raster.pixels,
                modes=frame.modes,
                metrics=frame.metrics,
                saturation={k: sat.get(k, 0) for k in SATURATION_KEYS},
                _traced=traced,
                _imaging=self.profile.imaging,
            )
            self.frame_index += 1

    def acquire_frame(
        self,
        stop: threading.Event | None = None,
        before_line: Callable | None = None,
        max_lines: int | None = None,
    ) -> FrameResult:
        """Run :meth:`scan_frame` to the end and return the frame."""
        for _ in self.scan_frame(stop, before_line, max_lines):
            pass
        assert self.last_frame is not None
        return self.last_frame
