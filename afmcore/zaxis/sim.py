"""Constant-force imaging on the twin: the z engine, one line, and a frame beside the x twin.

:class:`ZEngine` owns the z loop's state (true z plant as an exact-ZOH parallel bank, the
controller Tustin-discretized as a cascade bank — :func:`afmcore.twin.engine.controller_discrete`,
the x twin's discretization — hysteresis, creep, delay line, guard) and runs the compiled
:func:`afmcore.zaxis.kernel.run_z` one line at a time; consecutive lines are one
continuous run. Its state lives in two packed vectors the named arrays are views of, so
a frame runs each block of x lines as one compiled call on them
(:func:`afmcore.zaxis.kernel.frame_block`). :class:`ConstantForceScan` drives it with the
x twin (:class:`afmcore.twin.scanner.TwinScanner`): per x line it reads the true x
position and the line's y, takes the tip-traced collagen height there
(:meth:`~afmcore.twin.sample.CollagenSample.height_at` on the dilated sample the x twin
images), adds the x→z coupling, forms the feedforward (:mod:`afmcore.zaxis.feedforward`)
and runs the z line — all lines of an x block in one call that holds no GIL, so with
``x_ahead`` the x twin plays the next block on the other core meanwhile. Constant-height
mode stays the x twin's own imaging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from afmcore.discretize import parallel_bank
from afmcore.errors import ParameterError
from afmcore.twin.creep import creep_coefficients
from afmcore.twin.engine import controller_discrete
from afmcore.twin.hysteresis import pi_operators
from afmcore.twin.imaging import pixel_bins
from afmcore.validation import check_finite_array, check_int
from afmcore.zaxis import kernel as K
from afmcore.zaxis.loop import ZLoopSettings
from afmcore.zaxis.physics import ZTwinParams, z_position_model
from afmcore.zaxis.safety import ZSafety

#: standard-normal draws each engine keeps for its noise (2^18, as the x twin's table)
NOISE_TABLE_SIZE = 1 << 18

__all__ = ["ZEngine", "ZLine", "ZFrame", "ConstantForceScan", "LineSummary", "line_metrics"]


@dataclass
class ZLine:
    """One constant-force line. Arrays per sample: ``z_nm`` (piezo extension; the
    topography is −z), ``deflection_nm`` (true, ≥ 0), ``deflection_v`` (measured),
    ``u_v`` (applied drive), ``contact`` and ``stopped`` (bool), ``surface_nm`` (the
    tip-traced true height under the tip), ``coupling_nm``, ``u_ff_v``. ``stop_index``
    is the first stopped sample (−1: none); ``counts`` this line's counters
    (:data:`afmcore.zaxis.kernel.COUNT_KEYS`)."""

    z_nm: np.ndarray
    deflection_nm: np.ndarray
    deflection_v: np.ndarray
    u_v: np.ndarray
    contact: np.ndarray
    stopped: np.ndarray
    surface_nm: np.ndarray
    coupling_nm: np.ndarray
    u_ff_v: np.ndarray
    setpoint_nm: float
    spring_constant_n_per_m: float
    deflection_v_per_nm: float
    stop_index: int
    counts: dict
    #: per-line sums for :func:`line_metrics` (:func:`afmcore.zaxis.kernel.line_stats`)
    stats: tuple = ()
    #: the kernel's (6, n) output block the arrays above are rows of
    out: np.ndarray | None = field(default=None, repr=False)

    @property
    def topography_nm(self) -> np.ndarray:
        return -self.z_nm

    @property
    def deflection_error_nm(self) -> np.ndarray:
        """δ − δ_set (true deflection)."""
        return self.deflection_nm - self.setpoint_nm

    @property
    def force_error_nn(self) -> np.ndarray:
        """k·(δ − δ_set): N/m × nm = nN."""
        return self.spring_constant_n_per_m * self.deflection_error_nm

    @property
    def measured_deflection_error_nm(self) -> np.ndarray:
        """The error image: measured deflection − set point (nm)."""
        return self.deflection_v / self.deflection_v_per_nm - self.setpoint_nm

    @property
    def height_error_nm(self) -> np.ndarray:
        """Topography − true traced surface, mean removed over the running, in-contact
        samples (the z offset is arbitrary); includes the coupling artefact."""
        d = self.topography_nm - self.surface_nm
        ok = self.contact & ~self.stopped
        return d - (d[ok].mean() if ok.any() else d.mean())

    def metrics(self) -> dict:
        return line_metrics([self])


def _metrics_from_sums(stats: np.ndarray, counts: np.ndarray) -> dict:
    """:func:`line_metrics` of lines whose :func:`afmcore.zaxis.kernel.line_stats` sums
    are the rows of ``stats`` (lines × 6) and counters the rows of ``counts`` (lines ×
    len(COUNT_KEYS)); the same arithmetic, in the same order."""
    fe_max = float(max(stats[:, 0].max(), 0.0)) if len(stats) else 0.0
    fe_sq = 0.0
    he_sq = 0.0
    for v in stats[:, 1].tolist():
        fe_sq += v
    for v in stats[:, 3].tolist():
        he_sq += v
    n_run = int(stats[:, 2].sum())
    n_he = int(stats[:, 4].sum())
    bad = int(stats[:, 5].sum())
    tot = counts.sum(axis=0).tolist() if len(counts) else [0] * len(K.COUNT_KEYS)
    c = {k: int(v) for k, v in zip(K.COUNT_KEYS, tot, strict=True)}
    stopped = int((counts[:, K.COUNT_KEYS.index("stopped_samples")] > 0).sum())
    return {
        "diverged": bad > 0,
        "force_error_max_nN": float("inf") if bad else fe_max,
        "force_error_rms_nN": float(np.sqrt(fe_sq / n_run)) if n_run else 0.0,
        "contact_lost_samples": c["contact_lost"],
        "height_error_rms_nm": float(np.sqrt(he_sq / n_he)) if n_he else 0.0,
        "stopped_lines": stopped,
        "counts": c,
    }


def _per_line_metrics(stats: np.ndarray, counts: np.ndarray) -> list[dict]:
    """:func:`line_metrics` of each line alone (rows of ``stats``/``counts``)."""
    i_stop = K.COUNT_KEYS.index("stopped_samples")
    out = []
    for st, ct in zip(stats.tolist(), counts.tolist(), strict=True):
        fe_max, fe_sq, n_run, he_sq, n_he, bad = st
        out.append(
            {
                "diverged": bad > 0,
                "force_error_max_nN": float("inf") if bad else max(0.0, fe_max),
                "force_error_rms_nN": float(np.sqrt(fe_sq / n_run)) if n_run else 0.0,
                "contact_lost_samples": int(ct[0]),
                "height_error_rms_nm": float(np.sqrt(he_sq / n_he)) if n_he else 0.0,
                "stopped_lines": int(ct[i_stop] > 0),
                "counts": dict(zip(K.COUNT_KEYS, map(int, ct), strict=True)),
            }
        )
    return out


@dataclass(frozen=True)
class LineSummary:
    """What :func:`line_metrics` reads of a line (a :class:`ZLine` without its arrays):
    the kernel's per-line sums, the counters and the first stopped sample."""

    stats: tuple
    counts: dict
    stop_index: int


def line_metrics(lines) -> dict:
    """``force_error_max_nN``, ``force_error_rms_nN`` (over running samples),
    ``contact_lost_samples``, ``height_error_rms_nm`` (running, in-contact samples, each
    line's mean removed), ``stopped_lines`` (lines with any stopped sample: after a guard
    trip every line stays stopped until re-armed), ``diverged`` (non-finite samples: the
    loop blew up) and the summed counters of ``lines``."""
    fe_max, fe_sq, n_run, he_sq, n_he, bad = 0.0, 0.0, 0, 0.0, 0, 0
    counts = dict.fromkeys(K.COUNT_KEYS, 0)
    stopped = 0
    for ln in lines:
        a, b, c, d, e, f = ln.stats
        fe_max = max(fe_max, a)
        fe_sq += b
        n_run += c
        he_sq += d
        n_he += e
        bad += f
        for k in K.COUNT_KEYS:
            counts[k] += ln.counts[k]
        stopped += ln.counts["stopped_samples"] > 0
    return {
        "diverged": bad > 0,
        "force_error_max_nN": float("inf") if bad else fe_max,
        "force_error_rms_nN": float(np.sqrt(fe_sq / n_run)) if n_run else 0.0,
        "contact_lost_samples": counts["contact_lost"],
        "height_error_rms_nm": float(np.sqrt(he_sq / n_he)) if n_he else 0.0,
        "stopped_lines": int(stopped),
        "counts": counts,
    }


class ZEngine:
    """The z loop's state and the compiled kernel (module docstring). ``params`` the
    z twin, ``settings`` the loop (design, set point), ``safety`` the guard, ``rng`` the
    noise Generator (default seeded 0)."""

    def __init__(
        self,
        params: ZTwinParams | None = None,
        settings: ZLoopSettings | None = None,
        safety: ZSafety | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        from afmcore.zaxis.loop import z_pi_design

        self.params = p = params or ZTwinParams()
        if not isinstance(p, ZTwinParams):
            raise ParameterError("params", "expected a ZTwinParams")
        self.safety = safety or ZSafety()
        if not isinstance(self.safety, ZSafety):
            raise ParameterError("safety", "expected a ZSafety")
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.fs = p.sample_rate_hz
        dt = 1.0 / self.fs
        bank = parallel_bank(z_position_model(p.piezo, true=True), dt)
        if bank.direct != 0.0 or np.any(bank.coef[:, 8] != 0.0):
            raise ParameterError("z_piezo", "the z plant must be strictly proper")
        self.psec = np.ascontiguousarray(bank.coef)
        self.p_gain = float(bank.gain)
        self.pst = np.zeros((bank.n_sections, 2))
        self.h_r, self.h_w, self.w0 = pi_operators(p.hysteresis)
        self.h_y = np.zeros(len(self.h_r))
        self.c_a, self.c_b = creep_coefficients(p.creep, self.fs)
        self.c_z = np.zeros(len(self.c_a))
        self.dbuf = np.zeros(p.delay_samples)
        self.st = np.zeros(len(K.S_SLOTS))
        self.counts = np.zeros(len(K.COUNT_KEYS), np.int64)
        self.fp = np.zeros(len(K.F_SLOTS))
        self.samples = 0
        self._noise_table = self.rng.standard_normal(NOISE_TABLE_SIZE)
        self.set_settings(settings or ZLoopSettings(z_pi_design(ki=3000.0, notch_hz=8000.0)))

    def _pack(self) -> None:
        """Lay the coefficients and states out in two vectors (``self.coefs``,
        ``self.states``, offsets in ``self.layout``: :data:`afmcore.zaxis.kernel.LAYOUT_SLOTS`)
        and make every named array (``fp``, ``psec``, ``pst``, …) a view into them, so
        :func:`~afmcore.zaxis.kernel.run_z` (named arrays) and the frame path's
        :func:`~afmcore.zaxis.kernel.frame_line` (three packed arguments: a cheap call)
        run on the same state. Called whenever an array is replaced (values are kept)."""
        c_names = ("fp", "psec", "csec", "h_r", "h_w", "c_a", "c_b")
        s_names = ("pst", "cst", "h_y", "c_z", "dbuf", "st")
        lay = [len(self.psec), len(self.csec), len(self.h_r), len(self.c_a), len(self.dbuf)]
        for names, attr in ((c_names, "coefs"), (s_names, "states")):
            arrays = [np.asarray(getattr(self, k), float) for k in names]
            sizes = [a.size for a in arrays]
            offsets = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(int).tolist()
            packed = np.concatenate([a.ravel() for a in arrays])
            for k, a, o, m in zip(names, arrays, offsets, sizes, strict=True):
                setattr(self, k, packed[o : o + m].reshape(a.shape))
            setattr(self, attr, packed)
            lay += offsets
        self.layout = np.array(lay, np.int64)

    # --- settings -------------------------------------------------------------------
    def set_settings(self, settings: ZLoopSettings) -> None:
        """New loop settings; the controller state is kept when its shape is unchanged."""
        if not isinstance(settings, ZLoopSettings):
            raise ParameterError("settings", "expected a ZLoopSettings")
        bank = controller_discrete(settings.design, self.fs)
        old = getattr(self, "cst", None)
        self.csec = np.ascontiguousarray(bank.coef)
        if old is None or old.shape[0] != bank.n_sections:
            self.cst = np.zeros((bank.n_sections, 2))
        self.settings = settings
        p, s, fp = self.params, self.safety, self.fp
        cant, pz = p.cantilever, p.piezo
        k_n = cant.spring_constant_n_per_m
        fp[K.F_SP] = cant.deflection_v_per_nm * settings.setpoint_nm
        fp[K.F_GD] = cant.deflection_v_per_nm
        fp[K.F_NOISE] = cant.noise_nm
        fp[K.F_ADC_LSB] = cant.adc_lsb_v
        fp[K.F_ADC_RANGE] = cant.adc_range_v
        fp[K.F_DAC_LSB] = pz.dac_lsb_v
        fp[K.F_SLEW] = pz.slew_v_per_s / self.fs
        fp[K.F_VMIN] = pz.v_min
        fp[K.F_VMAX] = pz.v_max
        fp[K.F_W0] = self.w0
        fp[K.F_FLIM] = s.force_limit_nn / k_n
        mid, half = 0.5 * (pz.v_max + pz.v_min), 0.5 * (pz.v_max - pz.v_min)
        fp[K.F_GVMIN] = mid - s.drive_guard_frac * half
        fp[K.F_GVMAX] = mid + s.drive_guard_frac * half
        fp[K.F_RETRACT] = s.retract_rate_nm_per_s / pz.sensitivity_nm_per_v / self.fs
        fp[K.F_CGAIN] = bank.gain
        fp[K.F_PGAIN] = self.p_gain
        fp[K.F_SAFETY] = 1.0 if s.enabled else 0.0
        fp[K.F_KN] = k_n
        self._pack()

    def approach(self, surface_nm: float, coupling_nm: float = 0.0) -> None:
        """Land at the set point: the base offset so that δ = δ_set at the present z."""
        z = self.p_gain * float(
            np.sum(self.psec[:, 6] * self.pst[:, 0] + self.psec[:, 7] * self.pst[:, 1])
        )
        self.st[K.S_OFFSET] = self.settings.setpoint_nm - surface_nm - coupling_nm - z

    def rearm(self) -> None:
        """Clear a tripped guard (the controller resumes from its frozen state)."""
        self.st[K.S_STOPPED] = 0.0

    @property
    def stopped(self) -> bool:
        return bool(self.st[K.S_STOPPED] > 0.5)

    @property
    def last_drive_v(self) -> float:
        return float(self.st[K.S_UPREV])

    def counts_total(self) -> dict:
        return {k: int(v) for k, v in zip(K.COUNT_KEYS, self.counts, strict=True)}

    # --- running --------------------------------------------------------------------
    def run_line(self, surface_nm, coupling_nm=None, u_ff_v=None) -> ZLine:
        """Run ``len(surface_nm)`` samples on the tip-traced heights ``surface_nm`` (nm),
        with ``coupling_nm`` (default 0) and the feedforward ``u_ff_v`` (default 0)."""
        s = check_finite_array(surface_nm, "surface_nm", ndim=1, min_len=1).astype(float)
        n = len(s)
        c = np.zeros(n) if coupling_nm is None else self._arr(coupling_nm, "coupling_nm", n)
        ff = np.zeros(n) if u_ff_v is None else self._arr(u_ff_v, "u_ff_v", n)
        return self._run(s, c, ff)

    def _run(self, s: np.ndarray, c: np.ndarray, ff: np.ndarray) -> ZLine:
        """:meth:`run_line` on checked, float, contiguous arrays of one length."""
        n = len(s)
        noise = self._noise(n)
        out = np.empty((K.N_OUT, n))
        stats = np.zeros(6)
        before = self.counts.copy()
        stop = K.run_z(
            s, c, ff, noise, self.fp, self.psec, self.pst, self.csec, self.cst,
            self.h_r, self.h_w, self.h_y, self.c_a, self.c_b, self.c_z, self.dbuf,
            self.st, self.counts, out, stats,
        )  # fmt: skip
        self.samples += n
        cant = self.params.cantilever
        dc = self.counts - before
        return ZLine(
            z_nm=out[0],
            deflection_nm=out[1],
            deflection_v=out[2],
            u_v=out[3],
            out=out,
            contact=out[4] > 0.5,
            stopped=out[5] > 0.5,
            surface_nm=s,
            coupling_nm=c,
            u_ff_v=ff,
            setpoint_nm=self.settings.setpoint_nm,
            spring_constant_n_per_m=cant.spring_constant_n_per_m,
            deflection_v_per_nm=cant.deflection_v_per_nm,
            stop_index=int(stop),
            counts={k: int(v) for k, v in zip(K.COUNT_KEYS, dc.tolist(), strict=True)},
            stats=(
                float(stats[0]),
                float(stats[1]),
                int(stats[2]),
                float(stats[3]),
                int(stats[4]),
                int(stats[5]),
            ),  # fmt: skip
        )

    def _noise(self, n: int) -> np.ndarray:
        """``n`` standard-normal draws: a slice of the engine's table at a fresh random
        offset per line (as the x twin's loop reads its noise), or fresh draws for a line
        longer than the table."""
        size = len(self._noise_table)
        if n * 4 > size:
            return self.rng.standard_normal(n)
        off = int(self.rng.integers(0, size - n))
        return self._noise_table[off : off + n]

    @staticmethod
    def _arr(a, name: str, n: int) -> np.ndarray:
        v = check_finite_array(a, name, ndim=1).astype(float)
        if len(v) != n:
            raise ParameterError(name, f"length {len(v)}, expected {n}")
        return v


class _FrameNoise:
    """The noise slices of a frame's lines (:meth:`ZEngine._noise`, bit for bit), their
    offsets drawn in one call: ``Generator.integers(0, m, k)`` gives the ``k`` values and
    the generator state of ``k`` scalar draws, so the offsets of all the lines left are
    drawn when a line length is first seen; a length change, a long line (fresh draws)
    or the frame's end (:meth:`close`) puts the unused draws back (the state before the
    block, then the used ones drawn again): the engine's generator ends as after the
    line-by-line draws."""

    def __init__(self, engine: ZEngine, lines: int) -> None:
        self.eng, self.left = engine, lines
        self.offs: np.ndarray | None = None
        self.used = 0
        self.bound = 0
        self.state = None

    def take(self, n: int) -> np.ndarray:
        """The next line's ``n`` draws."""
        eng = self.eng
        if n * 4 > len(eng._noise_table):
            self.close()
            self.left -= 1
            return eng._noise(n)
        off = self._offset(n)
        return eng._noise_table[off : off + n]

    def _offset(self, n: int) -> int:
        """The next line's offset into the table (a line of at most a quarter of it)."""
        eng = self.eng
        bound = len(eng._noise_table) - n
        if self.offs is None or self.bound != bound:
            self.close()
            self.state = eng.rng.bit_generator.state
            self.offs = eng.rng.integers(0, bound, self.left)
            self.used, self.bound = 0, bound
        self.left -= 1
        if self.used >= len(self.offs):  # more lines than announced: one at a time
            self.close()
            return int(eng.rng.integers(0, bound))
        self.used += 1
        return int(self.offs[self.used - 1])

    def block(self, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The draws of the next ``k`` lines of ``n`` samples as (``buffer``,
        ``offsets``): line j's are ``buffer[offsets[j] : offsets[j] + n]`` — :meth:`take`
        ``k`` times, the same draws and the same generator afterwards."""
        table = self.eng._noise_table
        if n * 4 > len(table):  # fresh draws per line, side by side
            return np.concatenate([self.take(n) for _ in range(k)]), np.arange(k) * n
        offs = self.offs
        if offs is not None and self.bound == len(table) - n and self.used + k <= len(offs):
            out = offs[self.used : self.used + k]
            self.used += k
            self.left -= k
            return table, out
        return table, np.array([self._offset(n) for _ in range(k)], np.int64)

    def close(self) -> None:
        """Put the unused draws back."""
        if self.offs is not None and self.used < len(self.offs):
            rng = self.eng.rng
            rng.bit_generator.state = self.state
            if self.used:
                rng.integers(0, self.bound, self.used)
        self.offs = None


@dataclass
class ZFrame:
    """A constant-force frame: images ``topography_nm``, ``error_nm`` (measured
    deflection error) and ``force_error_nn`` (true), each (lines, pixels) from the forward
    halves; ``metrics`` over all lines and ``per_line`` for each (:func:`line_metrics`);
    ``feedforward`` the mode; ``lines`` each line's :class:`ZLine` when kept."""

    topography_nm: np.ndarray
    error_nm: np.ndarray
    force_error_nn: np.ndarray
    metrics: dict
    feedforward: str
    line_rate_hz: float
    lines: list[ZLine] = field(default_factory=list, repr=False)
    #: the kernel's per-line sums and counters (rows of (lines × 6), (lines ×
    #: len(COUNT_KEYS))) :attr:`per_line` is formed from, on first access
    line_sums: tuple = field(default=(), repr=False)
    _per_line: list | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def per_line(self) -> list[dict]:
        """:func:`line_metrics` of each line (force error, contact lost, height error, …),
        built from :attr:`line_sums` when first read (256 dicts cost a frame ~1 ms)."""
        if self._per_line is None:
            self._per_line = _per_line_metrics(*self.line_sums) if self.line_sums else []
        return self._per_line


@dataclass(frozen=True)
class _XLine:
    """What the z loop reads of an x line (copied off the x twin's batch buffers)."""

    x_um: np.ndarray
    y_um: float
    x_opt_um: np.ndarray
    scan_rate_hz: float


#: x lines the frame groups into one block when the x scanner has no
#: ``scan_frame_blocks`` (line by line: lines of one length, plan and rate)
GROUP_LINES = 8


#: x lines per compiled x batch when the z loop runs in the caller's thread: fewer
#: batches, less per-batch Python (planning, checkpoint, measurement); 64 lines of 667
#: samples keep the batch's arrays (~1.4 MB each) cache-sized (at 256 they are not)
X_BLOCK_LINES = 64

#: x lines per compiled x batch with the x twin in a worker thread (``x_ahead``): the z
#: loop waits for the first block only, then runs block k while x plays block k + 1.
#: Smaller blocks shorten that wait but cost the x twin per-batch Python (and both
#: threads GIL handoffs): at 16 lines the x-ahead frame took ~15 % more CPU time than
#: the plain one, at 32 ~7 % (load ~25, medians of 5)
AHEAD_BLOCK_LINES = 32


def second_core_free() -> bool:
    """Whether a frame should run its x twin ahead on another core
    (:class:`ConstantForceScan`'s ``x_ahead=None``): this process may use two or more
    CPUs, the 1-minute load average leaves one of them free (on a loaded machine the two
    threads share a core and the frame gets slower: the class's docstring), and this is
    not a daemonic worker process (a process pool's: its siblings use the other cores).
    Either way the frame is the same, bit for bit; only its speed depends on it."""
    import multiprocessing
    import os

    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cpus = os.cpu_count() or 1
    if cpus < 2 or multiprocessing.current_process().daemon:
        return False
    try:
        load = os.getloadavg()[0]
    except OSError:  # not available: do not guess
        return False
    return load <= cpus - 1


def _stack(group) -> tuple:
    """One block from a group of lines ``(x_um, y_um, x_opt_um, rate)`` alike in length,
    plan and rate."""
    x = np.array([g[0] for g in group], dtype=float)
    return x, np.array([g[1] for g in group], dtype=float), group[0][2], group[0][3]


def _x_blocks(x_scanner, max_lines, stop=None, batch_lines=None):
    """The x twin's lines of one frame in blocks ``(x_um, y_um, x_opt_um, scan_rate_hz)``:
    ``x_um`` (lines × samples, C-contiguous: the true x of each line), ``y_um`` (each
    line's y), the drive's planned x shared by the block's lines (read-only) and the line
    rate. One block per compiled x batch of
    :meth:`~afmcore.twin.scanner.TwinScanner.scan_frame_blocks` (``batch_lines`` lines;
    a new array per batch, valid while later batches run) where the scanner has it, else
    :data:`GROUP_LINES` lines of ``scan_frame`` at a time, cut where the length, the
    plan or the rate changes (each line's x copied). ``stop`` (a threading.Event) ends a
    line-by-line scan early; an error in the x twin comes after the lines before it."""
    blocks = getattr(x_scanner, "scan_frame_blocks", None)
    if blocks is not None:
        for b in blocks(max_lines=max_lines, batch_lines=batch_lines):
            x = np.ascontiguousarray(b.x_um, dtype=float)
            yield x, np.asarray(b.y_um, dtype=float), b.x_opt_um, float(b.scan_rate_hz)
        return
    group: list = []
    try:
        for xl in x_scanner.scan_frame(stop=stop, max_lines=max_lines):
            x = np.array(xl.x_um, dtype=float)
            rate = float(xl.scan_rate_hz)
            if group and (
                len(x) != len(group[0][0]) or xl.x_opt_um is not group[0][2] or rate != group[0][3]
            ):
                yield _stack(group)
                group = []
            group.append((x, float(xl.y_um), xl.x_opt_um, rate))
            if len(group) >= GROUP_LINES:
                yield _stack(group)
                group = []
    except Exception:  # the lines before an x error first, then the error
        if group:
            yield _stack(group)
        raise
    if group:
        yield _stack(group)


def _x_blocks_ahead(x_scanner, max_lines):
    """:func:`_x_blocks` computed in a worker thread (blocks of
    :data:`AHEAD_BLOCK_LINES` lines) while the caller runs the z loop on the blocks
    already out: the x twin's compiled batches and the z loop's block call
    (:func:`afmcore.zaxis.kernel.frame_block`) release the GIL, so x and z use two cores.
    An exception in the x twin is raised here after the blocks before it; closing the
    generator stops the worker."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=4)
    stop = threading.Event()
    done = object()

    def hand_over(block) -> None:
        while not stop.is_set():
            try:
                q.put(block, timeout=0.1)
                return
            except queue.Full:
                continue

    def work():
        blocks = _x_blocks(x_scanner, max_lines, stop, AHEAD_BLOCK_LINES)
        try:
            for block in blocks:
                hand_over(block)
                if stop.is_set():
                    break
        except BaseException as exc:  # the blocks before it, then the error, to the consumer
            q.put(exc)
            return
        finally:
            blocks.close()
        q.put(done)

    t = threading.Thread(target=work, name="x-twin-ahead", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                break
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():  # drain so a blocked put returns
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        t.join()


class ConstantForceScan:
    """Constant-force imaging on the x twin: ``x_scanner`` (a
    :class:`~afmcore.twin.scanner.TwinScanner`, its mode, rate, size and sample used as
    they are) with the z loop of ``engine`` (:class:`ZEngine`). ``settle_lines`` z lines
    on the first line's heights run before a frame (the z loop settles, the previous-line
    feedforward gets its first line). ``traced`` is the tip-traced sample to scan (default
    the x twin's own, ``x_scanner.sample()``): runs that share one sample pass it once
    instead of each scanner generating and dilating it again. ``x_ahead`` runs the x twin
    in a worker thread ahead of the z loop (the same lines: x does not depend on z) in
    batches of :data:`AHEAD_BLOCK_LINES`: the z block call holds no GIL, so x plays
    block k + 1 while z runs block k, on two cores when two are free. What it gains
    depends on a free core — on the shared 2-core machine at load 14–15 the x worker's
    compiled batches ran 55 % of their wall time inside a z block call, but the two
    threads got 0.35–0.6 of a core each, and the x-ahead frame took longer than the plain
    one; at load ≤ 0.6 the x-ahead frame ran at 111–114× real time where the plain one
    ran at 71–78× (bench/zaxis_speed.py reports both, and the overlap). So the default,
    ``x_ahead=None``, decides per frame (:func:`second_core_free`); ``True``/``False``
    force it. The frame is the same bit for bit either way."""

    def __init__(
        self,
        x_scanner,
        engine: ZEngine | None = None,
        settle_lines: int = 2,
        traced=None,
        x_ahead: bool | None = None,
    ):
        self.x = x_scanner
        self.z = engine or ZEngine()
        self.settle_lines = check_int(settle_lines, "settle_lines", 1, 100)
        self.traced = traced
        self.x_ahead = None if x_ahead is None else bool(x_ahead)

    @staticmethod
    def _surface(traced, x_um, y_um) -> np.ndarray:
        """The traced height along the line (:func:`afmcore.zaxis.kernel.surface_line`,
        the interpolation of :meth:`CollagenSample.height_at`)."""
        x = np.ascontiguousarray(x_um, dtype=float)
        out = np.empty(len(x))
        h = traced.height_nm
        return K.surface_line(h, traced.x0_um, traced.y0_um, traced.dx_um, x, float(y_um), out)

    def scan_frame(self, max_lines: int | None = None, keep_lines: bool = False) -> ZFrame:
        """One frame (``max_lines`` lines, default all); ``keep_lines`` keeps each
        :class:`ZLine` in the result (memory: ~10 arrays per line).

        Without ``keep_lines`` each x block (:func:`_x_blocks`: a compiled x batch) is one
        compiled call that holds no GIL (:func:`afmcore.zaxis.kernel.frame_block`: per
        line the feedforward drive, surface and coupling sampling, the z loop, the line's
        counters and sums, the previous-line estimate, the image row) into buffers
        allocated per frame — the same arithmetic as running :meth:`ZEngine.run_line`
        line by line with :class:`FeedforwardState` (``keep_lines``), bit for bit. The
        frame's first line lands and settles in Python first (:meth:`_settle`). A tripped
        guard does not end the frame: the lines after it run stopped (retracting), as
        line by line; nothing changes the z settings during a frame."""
        from afmcore.zaxis.feedforward import FeedforwardState

        traced = self.traced if self.traced is not None else self.x.sample()
        z = self.z
        ratio = z.params.coupling.ratio if z.params.coupling.enabled else 0.0
        mode = z.settings.feedforward
        ff = FeedforwardState(z.params, mode)
        code = K.FF_CODES[mode]
        learn = mode in ("previous_line", "both")
        lines = []
        first = True
        rate = float("nan")
        idx = inv_cnt = None
        pix = self.x.scan.pixels
        n_rows = pix if max_lines is None else min(pix, max_lines)
        images = np.zeros((3, n_rows, pix))
        topo, err, force = images
        cant = z.params.cantilever
        gd = cant.deflection_v_per_nm
        sp = z.settings.setpoint_nm
        k_n = cant.spring_constant_n_per_m
        stats_all = np.zeros((n_rows, 6))
        counts_all = np.zeros((n_rows, len(K.COUNT_KEYS)), np.int64)
        h = traced.height_nm
        geo = (float(traced.x0_um), float(traced.y0_um), float(traced.dx_um))
        geo_v = np.array([*geo, ratio, gd, sp, k_n])
        work = None
        no_u = np.zeros(0)
        have_prev = False  # work holds the last line's previous-line estimate
        x_opt_last = None
        row = 0
        ahead = second_core_free() if self.x_ahead is None else self.x_ahead
        if ahead:
            blocks = _x_blocks_ahead(self.x, max_lines)
        else:
            blocks = _x_blocks(self.x, max_lines, batch_lines=X_BLOCK_LINES)
        noise = _FrameNoise(z, n_rows)
        try:
            for x_block, ys, x_opt, x_rate in blocks:
                rate = x_rate
                k, n = x_block.shape
                if idx is None or len(idx) != n // 2:
                    idx = pixel_bins(n // 2, pix)
                    inv_cnt = 1.0 / np.bincount(idx, None, pix)
                if keep_lines:
                    for x_um, y_um in zip(x_block, ys.tolist(), strict=True):
                        surf, coup = np.empty(n), np.empty(n)
                        K.surface_coupling_line(h, *geo, x_um, y_um, ratio, surf, coup)
                        if first:
                            self._settle(ff, surf, coup, x_opt)
                            first = False
                        zl = z._run(surf, coup, ff.drive_v(x_opt))
                        lines.append(zl)
                        stats_all[row] = zl.stats
                        counts_all[row] = [zl.counts[c] for c in K.COUNT_KEYS]
                        ff.learn_arrays(zl.out[2], zl.out[0], gd, x_opt)
                        K.bin_images(zl.out, n // 2, idx, inv_cnt, sp, k_n, topo, err, force, row)
                        row += 1
                    continue
                if work is None or work.shape[1] != n:  # a new line length: no previous line
                    work = np.empty((K.N_WORK, n))
                    have_prev = False
                    x_opt_last = None
                first_u = no_u
                if first:
                    surf, coup = work[K.W_SURF], work[K.W_COUP]
                    K.surface_coupling_line(h, *geo, x_block[0], float(ys[0]), ratio, surf, coup)
                    self._settle(ff, surf, coup, x_opt)
                    first_u = ff.drive_v(x_opt)
                    first = False
                cp = ff.coupling(x_opt) if code else no_u
                table, offs = noise.block(n, k)
                K.frame_block(
                    z.layout, z.coefs, z.states, z.counts, table, offs, h, geo_v, x_block, ys,
                    code, x_opt is not x_opt_last, have_prev, first_u, ff.neg_filter(n), cp,
                    work, stats_all, counts_all, idx, inv_cnt, images, row,
                )  # fmt: skip
                z.samples += k * n
                have_prev = learn
                x_opt_last = x_opt
                row += k
        finally:
            noise.close()
            blocks.close()
        stats_all, counts_all = stats_all[:row], counts_all[:row]
        return ZFrame(
            topography_nm=topo[:row],
            error_nm=err[:row] / gd - sp,
            force_error_nn=force[:row],
            metrics=_metrics_from_sums(stats_all, counts_all),
            line_sums=(stats_all, counts_all),
            feedforward=mode,
            line_rate_hz=rate,
            lines=lines,
        )

    def _settle(self, ff, surf, coup, x_opt) -> None:
        """Before the first line: land at the set point on its heights, then run
        ``settle_lines`` z lines on them (the loop settles; ``ff`` learns a line)."""
        self.z.approach(float(surf[0]), float(coup[0]))
        for _ in range(self.settle_lines):
            u = ff.drive_v(x_opt)
            ff.learn(self.z.run_line(surf, coup, u), x_opt)
