"""The learner's plain value objects: settings, drive limits, model uncertainty, the key a
learned drive belongs to, the status and the snapshot (all frozen; JSON-able by
``to_dict``; the snapshot also as arrays for ``numpy.savez``)."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field

import numpy as np

from afmcore.errors import ParameterError
from afmcore.validation import check_finite_array, check_finite_scalar, check_int, check_range

__all__ = [
    "GAIN_MAX",
    "MAX_UNCERTAINTY",
    "SETTINGS_BOUNDS",
    "STATES",
    "DriveLimits",
    "IlcKey",
    "IlcSettings",
    "IlcSnapshot",
    "IlcStatus",
    "ModelUncertainty",
]

#: Largest learning gain ρ the settings accept. For a disk uncertainty |P/P̂ − 1| ≤ δ the
#: worst-case contraction |1 − ρ| + ρδ is smallest at ρ = 1; a larger ρ never helps.
GAIN_MAX = 1.0
#: Bins whose closed-loop relative uncertainty δ_P reaches this are not learned
#: (|1 − ρ·P/P̂| < 1 is guaranteed for every plant of the uncertainty disk only if δ_P < 1).
MAX_UNCERTAINTY = 0.9
#: (lo, hi) of IlcSettings' numeric fields, inclusive (``gain``: lo exclusive); the server's
#: schema takes its bounds from here
SETTINGS_BOUNDS = {
    "gain": (0.0, GAIN_MAX),
    "band_hz": (1.0, 20_000.0),
    "diverge_lines": (1, 50),
    "limit_margin": (0.1, 1.0),
    "converge_pct": (1e-4, 10.0),
}
#: learning: updating the drive every line; converged: the learnable error is at its floor
#: (still updating, to follow drift); held: learning stopped, the current (good) drive is
#: kept because the next one would near the amplifier's limits; fallback: learning stopped
#: and the best drive seen is played, because the error grew or the scanner saturated.
STATES = ("learning", "converged", "held", "fallback")


def _check_bool(v, name: str) -> bool:
    if not isinstance(v, bool):
        raise ParameterError(name, f"expected true or false, got {type(v).__name__}")
    return v


@dataclass(frozen=True)
class IlcSettings:
    """Settings of the learning feedforward (bounds are inclusive; the server mirrors them).

    * ``gain`` ρ — 0 < ρ ≤ 1 (:data:`GAIN_MAX`); the per-bin gain is ρ where the bin is
      learned, 0 elsewhere;
    * ``band_hz`` — highest frequency learned, 1 … 20 000 Hz (also ≤ Nyquist); bins above
      it, and bins whose model uncertainty is too large (:data:`MAX_UNCERTAINTY`), are not
      learned;
    * ``diverge_lines`` — 1 … 50: the error above 1.5 × its best for this many lines in a row
      stops learning (fallback to the best drive);
    * ``limit_margin`` — 0.1 … 1: the fraction of the amplifier's half range (about its
      centre) and of its slew limit the learned feedforward may use;
    * ``converge_pct`` — 1e-4 … 10 (% of A_x,opt): the learnable (in-band, RMS) error at
      which the learning counts as converged (it also converges when that error stops
      falling for 3 lines);
    * ``transient_model`` — remove the model-predicted transient that a drive change
      excites before the update (see :mod:`afmcore.ilc`); False gives the plain per-line
      FFT law (which the lightly damped closed-loop mode near the resonance destabilises).
    """

    gain: float = 0.5
    band_hz: float = 950.0
    diverge_lines: int = 3
    limit_margin: float = 0.9
    converge_pct: float = 0.05
    transient_model: bool = True

    def __post_init__(self) -> None:
        b = SETTINGS_BOUNDS
        g = check_finite_scalar(self.gain, "gain")
        if not (b["gain"][0] < g <= b["gain"][1]):
            raise ParameterError("gain", f"must be in (0, {GAIN_MAX}], got {g}")
        check_range(self.band_hz, "band_hz", *b["band_hz"])
        check_int(self.diverge_lines, "diverge_lines", *b["diverge_lines"])
        check_range(self.limit_margin, "limit_margin", *b["limit_margin"])
        check_range(self.converge_pct, "converge_pct", *b["converge_pct"])
        _check_bool(self.transient_model, "transient_model")

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> IlcSettings:
        known = set(cls.__dataclass_fields__)
        extra = set(d) - known
        if extra:
            raise ParameterError(sorted(extra)[0], "not an ILC setting")
        return cls(**d)


@dataclass(frozen=True)
class DriveLimits:
    """The amplifier's range [``v_min``, ``v_max``] (V) and slew limit (V/s, inf: none)."""

    v_min: float = -10.0
    v_max: float = 10.0
    slew_v_per_s: float = math.inf

    def __post_init__(self) -> None:
        lo = check_finite_scalar(self.v_min, "v_min")
        hi = check_finite_scalar(self.v_max, "v_max")
        if not hi > lo:
            raise ParameterError("v_max", f"must exceed v_min ({lo}), got {hi}")
        s = self.slew_v_per_s
        if isinstance(s, bool) or not isinstance(s, int | float) or not (s > 0):
            raise ParameterError("slew_v_per_s", f"must be > 0 (inf: no limit), got {s}")

    @property
    def centre_v(self) -> float:
        return 0.5 * (self.v_min + self.v_max)

    @property
    def half_range_v(self) -> float:
        return 0.5 * (self.v_max - self.v_min)

    def headroom(self, u_v: np.ndarray, sample_rate_hz: float) -> tuple[float, float]:
        """(range used, slew used) by the periodic drive ``u_v``, as fractions of the limits."""
        u = np.asarray(u_v, dtype=float)
        rng = float(np.max(np.abs(u - self.centre_v))) / self.half_range_v if u.size else 0.0
        if math.isinf(self.slew_v_per_s) or u.size < 2:
            return rng, 0.0
        d = np.abs(np.diff(u, append=u[:1])) * sample_rate_hz  # periodic: the wrap too
        return rng, float(np.max(d)) / self.slew_v_per_s

    def to_dict(self) -> dict:
        s = self.slew_v_per_s
        return {
            "v_min": self.v_min,
            "v_max": self.v_max,
            "slew_v_per_s": None if math.isinf(s) else s,
        }


@dataclass(frozen=True, eq=False)
class ModelUncertainty:
    """A stated relative uncertainty of the nominal model G_x: |G/Ĝ − 1| ≤ δ_G(f), given at
    ``freq_hz`` (ascending) and interpolated linearly; beyond the last frequency δ_G is
    ``beyond`` (default 1: unknown, so not learned)."""

    freq_hz: tuple
    rel: tuple
    beyond: float = 1.0
    source: str = ""

    def __post_init__(self) -> None:
        f = check_finite_array(self.freq_hz, "freq_hz", ndim=1, min_len=1).astype(float)
        r = check_finite_array(self.rel, "rel", ndim=1, min_len=1).astype(float)
        if f.shape != r.shape:
            raise ParameterError("rel", f"{r.size} values for {f.size} frequencies")
        if np.any(np.diff(f) <= 0) or f[0] < 0:
            raise ParameterError("freq_hz", "must be ascending and >= 0")
        if np.any(r < 0):
            raise ParameterError("rel", "must be >= 0")
        b = check_finite_scalar(self.beyond, "beyond")
        if b < 0:
            raise ParameterError("beyond", "must be >= 0")
        object.__setattr__(self, "freq_hz", tuple(f.tolist()))
        object.__setattr__(self, "rel", tuple(r.tolist()))

    @classmethod
    def constant(cls, rel: float, up_to_hz: float, source: str = "") -> ModelUncertainty:
        """δ_G = ``rel`` from 0 to ``up_to_hz``, unknown above."""
        return cls((0.0, float(up_to_hz)), (float(rel), float(rel)), source=source)

    @classmethod
    def from_fit(cls, freq_hz, e_mag, phase_deg, source: str = "fit") -> ModelUncertainty:
        """From a fit's magnitude error E_mag (Eq. 2, fraction) and phase error (degrees):
        the disk bound |(1 + m)e^{jφ} − 1| with m = |E_mag|, φ = |phase| (the largest
        relative complex error the two stated errors allow)."""
        m = np.abs(np.asarray(e_mag, dtype=float))
        ph = np.radians(np.minimum(np.abs(np.asarray(phase_deg, dtype=float)), 180.0))
        rel = np.sqrt((1 + m) ** 2 + 1 - 2 * (1 + m) * np.cos(ph))
        return cls(tuple(np.asarray(freq_hz, float).tolist()), tuple(rel.tolist()), source=source)

    def at(self, freq_hz) -> np.ndarray:
        f = np.asarray(freq_hz, dtype=float)
        out = np.interp(f, self.freq_hz, self.rel)
        return np.where(f > self.freq_hz[-1], self.beyond, out)

    def to_dict(self) -> dict:
        return {
            "freq_hz": list(self.freq_hz),
            "rel": list(self.rel),
            "beyond": self.beyond,
            "source": self.source,
        }


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()[:20]


#: field → why a change of it re-seeds the learning (first differing field wins)
_RESEED_WHY = {
    "sample_rate_hz": "the sample rate changed: new FFT grid, re-seeded from u_opt",
    "samples_per_line": "the line rate changed: new FFT grid, re-seeded from u_opt",
    "line_rate_hz": "the line rate changed: new FFT grid, re-seeded from u_opt",
    "scan_size_um": "the scan size changed: new x_opt and another hysteresis, re-seeded from u_opt",
    "controller": "the controller changed: the closed-loop map u_ff → x (G·S) changed, re-seeded "
    "from u_opt",
    "model": "the model changed: new u_opt and Ĝ, re-seeded from u_opt",
    "sensor_um_per_v": "the sensor calibration changed, re-seeded from u_opt",
    "reference": "x_opt changed (inversion weights or cutoff), re-seeded from u_opt",
}


@dataclass(frozen=True)
class IlcKey:
    """What a learned drive belongs to (plain JSON values): the model inverted (calibrated
    G_x, by value), the controller (``ControllerDesign.to_dict``), the sample rate, the
    line (rate, samples), the scan size, the sensor calibration and a digest of x_opt and
    x̂_ref (the weights' effect)."""

    model: str
    controller: str
    sample_rate_hz: float
    samples_per_line: int
    line_rate_hz: float
    scan_size_um: float
    sensor_um_per_v: float
    reference: str

    @classmethod
    def build(cls, drive, model, design, sensor_um_per_v: float) -> IlcKey:
        mod = {
            "gain": float(model.gain),
            "zeros_hz": [[float(z.real), float(z.imag)] for z in np.asarray(model.zeros_hz)],
            "poles_hz": [[float(p.real), float(p.imag)] for p in np.asarray(model.poles_hz)],
        }
        ctl = None if design is None else design.to_dict()
        return cls(
            model=json.dumps(mod, sort_keys=True),
            controller=json.dumps(ctl, sort_keys=True),
            sample_rate_hz=float(drive.sample_rate_hz),
            samples_per_line=int(drive.samples_per_line),
            line_rate_hz=float(drive.line_rate_hz),
            scan_size_um=float(drive.scan_size_um),
            sensor_um_per_v=float(sensor_um_per_v),
            reference=_digest(drive.x_opt_um, drive.x_ref_v),
        )

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> IlcKey:
        try:
            return cls(
                model=str(d["model"]),
                controller=str(d["controller"]),
                sample_rate_hz=float(d["sample_rate_hz"]),
                samples_per_line=int(d["samples_per_line"]),
                line_rate_hz=float(d["line_rate_hz"]),
                scan_size_um=float(d["scan_size_um"]),
                sensor_um_per_v=float(d["sensor_um_per_v"]),
                reference=str(d["reference"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError("snapshot.key", f"not an ILC key ({exc})") from None

    def first_difference(self, other: IlcKey) -> str | None:
        """The first field that differs from ``other`` (None: the same key)."""
        for name in _RESEED_WHY:
            if getattr(self, name) != getattr(other, name):
                return name
        return None

    @staticmethod
    def why(field_name: str) -> str:
        return _RESEED_WHY[field_name]


@dataclass(frozen=True)
class IlcStatus:
    """The learner after its last line.

    ``state`` (:data:`STATES`) with ``reason`` (a sentence); ``lines`` measured since the
    last (re-)seed; ``lines_to_converge`` (None until converged); the last line's
    ``e_max_pct``/``e_rms_pct`` (Eqs. 14–15 on the sensor-measured error) and
    ``band_error_pct`` (RMS of its learnable, in-band part, transient removed);
    ``best_e_rms_pct``; the learned band: ``band_hz`` (highest learned bin, 0: none),
    ``learned_bins``, ``contraction_bound`` (max over the band of |1 − ρ| + ρ·δ_P, the
    worst-case per-line error ratio the stated uncertainty allows), ``gain``; the drive's
    use of the limits ``range_used``/``slew_used`` (fractions); ``seeds`` (how many times
    it was (re-)seeded) and ``seed_reason``.
    """

    state: str = "learning"
    reason: str = "not prepared yet"
    lines: int = 0
    lines_to_converge: int | None = None
    e_max_pct: float | None = None
    e_rms_pct: float | None = None
    band_error_pct: float | None = None
    best_e_rms_pct: float | None = None
    band_hz: float = 0.0
    learned_bins: int = 0
    contraction_bound: float | None = None
    gain: float = 0.0
    range_used: float = 0.0
    slew_used: float = 0.0
    seeds: int = 0
    seed_reason: str = ""

    @property
    def learning(self) -> bool:
        """True while the drive is still updated every line (learning or converged)."""
        return self.state in ("learning", "converged")

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class IlcSnapshot:
    """What was learned, for storage: the ``key`` it belongs to, the learned feedforward
    ``u_ff_v`` and the best drive seen ``best_u_ff_v`` (one line each, V), with
    ``lines``, ``state`` and ``lines_to_converge``, ``best_e_rms_pct``. ``to_dict`` is
    JSON-able; ``to_arrays`` gives arrays + a JSON ``meta`` string for ``numpy.savez``."""

    key: IlcKey
    u_ff_v: np.ndarray
    best_u_ff_v: np.ndarray
    lines: int = 0
    state: str = "learning"
    lines_to_converge: int | None = None
    best_e_rms_pct: float | None = None
    version: int = 1
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.key, IlcKey):
            raise ParameterError("snapshot.key", "expected an IlcKey")
        n = self.key.samples_per_line
        for name in ("u_ff_v", "best_u_ff_v"):
            a = check_finite_array(getattr(self, name), f"snapshot.{name}", ndim=1).astype(float)
            if a.shape[0] != n:
                raise ParameterError(f"snapshot.{name}", f"{a.shape[0]} samples, the key has {n}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if self.state not in STATES:
            raise ParameterError("snapshot.state", f"must be one of {STATES}, got {self.state!r}")
        if self.version != 1:
            raise ParameterError("snapshot.version", f"unknown version {self.version!r}")

    def _meta(self) -> dict:
        return {
            "version": self.version,
            "key": self.key.to_dict(),
            "lines": self.lines,
            "state": self.state,
            "lines_to_converge": self.lines_to_converge,
            "best_e_rms_pct": self.best_e_rms_pct,
            "extra": self.extra,
        }

    def to_dict(self) -> dict:
        d = self._meta()
        d["u_ff_v"] = self.u_ff_v.tolist()
        d["best_u_ff_v"] = self.best_u_ff_v.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> IlcSnapshot:
        if not isinstance(d, dict):
            raise ParameterError("snapshot", "expected an object")
        for k in ("key", "u_ff_v", "best_u_ff_v"):
            if k not in d:
                raise ParameterError(f"snapshot.{k}", "missing")
        return cls(
            key=IlcKey.from_dict(d["key"]),
            u_ff_v=np.asarray(d["u_ff_v"], dtype=float),
            best_u_ff_v=np.asarray(d["best_u_ff_v"], dtype=float),
            lines=int(d.get("lines", 0)),
            state=str(d.get("state", "learning")),
            lines_to_converge=d.get("lines_to_converge"),
            best_e_rms_pct=d.get("best_e_rms_pct"),
            version=d.get("version", 1),
            extra=dict(d.get("extra") or {}),
        )

    def to_arrays(self) -> dict:
        """``{"u_ff_v", "best_u_ff_v", "meta"}`` for ``numpy.savez`` (meta: a JSON string)."""
        return {
            "u_ff_v": np.array(self.u_ff_v),
            "best_u_ff_v": np.array(self.best_u_ff_v),
            "meta": np.array(json.dumps(self._meta())),
        }

    @classmethod
    def from_arrays(cls, arrays) -> IlcSnapshot:
        """From :meth:`to_arrays`' mapping (e.g. what ``numpy.load`` of the .npz gives)."""
        try:
            meta = json.loads(str(arrays["meta"]))
            u, best = arrays["u_ff_v"], arrays["best_u_ff_v"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError("snapshot", f"not an ILC snapshot ({exc})") from None
        return cls.from_dict({**meta, "u_ff_v": np.asarray(u), "best_u_ff_v": np.asarray(best)})
