"""The live configuration: active model, controller and scan settings, behind the safety gate.

Every change goes through :meth:`Live.apply`, which evaluates the *resulting* combination
(controller × scan × model) with :func:`server.safety.evaluate` under one lock, and
either commits it (persisted, broadcast) or raises :class:`~server.errors.Refused` (409)
leaving everything unchanged. The scanner worker reads a consistent snapshot per line.

A committed change is written to the store (a committed SQLite transaction) before
:meth:`Live.apply` returns, so a change acknowledged with 200 survives a SIGKILL right
after; the write happens outside the lock the scanner worker takes every line.
"""

from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field

from afmcore.loop_analysis import default_freq_hz
from afmcore.models import ScannerProfile, paper_scanner_profile
from server.errors import Refused
from server.safety import SafetyLimits, Verdict, clean_json, evaluate
from server.schemas.controller import ControllerConfig, paper_controller
from server.schemas.scan import ScanSettings

__all__ = ["Live", "Snapshot", "default_scan", "model_bode"]

ANALYSIS_POINTS = 400


def default_scan() -> ScanSettings:
    """The paper's Table 1 conditions at a moderate rate: 2.4 µm, 30 Hz; 256 × 256 pixels."""
    return ScanSettings(scan_rate_hz=30.0, scan_size_um=2.4, pixels=256, seed=0)


def model_bode(profile: ScannerProfile, n_points: int = ANALYSIS_POINTS) -> dict:
    import numpy as np

    f = default_freq_hz(n_points, 1.0, 10e3)
    g = profile.g_sensor.freqresp(f)
    return {
        "freq_hz": f.tolist(),
        "mag_db": (20 * np.log10(np.abs(g))).tolist(),
        "phase_deg": np.degrees(np.unwrap(np.angle(g))).tolist(),
    }


@dataclass(frozen=True)
class Snapshot:
    profile: ScannerProfile
    profile_version: int
    profile_source: str
    controller: ControllerConfig
    scan: ScanSettings
    version: int


@dataclass
class _Entry:
    verdict: Verdict
    analysis_json: dict[bool, bytes] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Lru:
    """Verdicts (and their encoded /analysis bodies) by configuration: a slider that goes
    back and forth, or many clients asking about the same controller, cost one analysis.
    Concurrent requests for the same configuration wait for the one computation."""

    def __init__(self, size: int = 128):
        self.size = size
        self._d: OrderedDict[tuple, _Entry] = OrderedDict()
        self._inflight: dict[tuple, Future] = {}
        self._lock = threading.Lock()

    def get(self, key: tuple) -> _Entry | None:
        with self._lock:
            e = self._d.get(key)
            if e is not None:
                self._d.move_to_end(key)
            return e

    def put(self, key: tuple, verdict: Verdict) -> _Entry:
        with self._lock:
            e = self._d.get(key)
            if e is None or e.verdict is not verdict:
                e = _Entry(verdict)
                self._d[key] = e
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)
            return e

    def get_or_compute(self, key: tuple, compute) -> _Entry:
        with self._lock:
            e = self._d.get(key)
            if e is not None:
                self._d.move_to_end(key)
                return e
            fut = self._inflight.get(key)
            owner = fut is None
            if owner:
                fut = self._inflight[key] = Future()
        if not owner:
            return fut.result()
        try:
            e = self.put(key, compute())
        except BaseException as exc:
            fut.set_exception(exc)
            raise
        finally:
            with self._lock:
                self._inflight.pop(key, None)
        fut.set_result(e)
        return e

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


class Live:
    """Locks: ``_lock`` guards the fields and is only ever held briefly (the scanner
    worker snapshots under it every line); analyses run outside it, one at a time
    (``_compute``), so that they do not starve the worker of the GIL; a change commits
    only if nothing else changed meanwhile (else it is evaluated again on the new state)."""

    def __init__(self, limits: SafetyLimits, store=None, publish=None, sample_rate_hz=1e5):
        self.limits = limits
        self.store = store
        self._publish = publish or (lambda msg: None)
        self.sample_rate_hz = float(sample_rate_hz)
        self._lock = threading.RLock()
        self._save_lock = threading.Lock()  # persistence only; never held with _lock waiting
        self._saved_version = 0  # the newest ``_version`` known to be in the store
        self._compute = threading.Semaphore(1)
        self._profile = paper_scanner_profile()
        self._profile_source = "paper"
        self._profile_version = 0
        self._fit: dict | None = None
        self._controller = paper_controller()
        self._scan = default_scan()
        self._version = 0
        self._cache = _Lru()
        self._model_info: tuple[int, dict] | None = None
        self._restore()

    # --- persistence ----------------------------------------------------------------------
    def _restore(self) -> None:
        """Reload the last committed settings; anything invalid or unsafe is dropped."""
        if self.store is None:
            return
        try:
            saved = self.store.get_kv("live")
        except Exception:  # noqa: BLE001 - a broken entry must not stop the server
            saved = None
        if not saved:
            return
        try:
            profile = ScannerProfile.from_dict(saved["profile"])
            controller = ControllerConfig.model_validate(saved["controller"])
            scan = ScanSettings.model_validate(saved["scan"])
            self.check_scan_geometry(scan)
            verdict = evaluate(profile, controller, scan, self.limits, n_points=ANALYSIS_POINTS)
        except Exception:  # noqa: BLE001
            return
        if not verdict.ok:
            return
        self._profile, self._controller, self._scan = profile, controller, scan
        self._profile_source = str(saved.get("profile_source", "restored"))
        self._fit = saved.get("fit")
        self._cache.put(self._key(), verdict)

    def flush(self) -> None:
        """Write the current settings to the store unless a write of this (or a newer)
        version already committed. Returns after the commit.

        Writers take ``_save_lock`` and read the current state under ``_lock`` only long
        enough to copy references (the models are immutable), then serialize and commit
        outside it: the scanner worker never waits for a disk write. Each writer writes the
        *newest* state, so concurrent changes can never leave an older one on disk."""
        if self.store is None:
            return
        with self._save_lock:
            with self._lock:
                version = self._version
                if version <= self._saved_version:
                    return  # a concurrent writer already stored this state (or a newer one)
                profile, source, fit = self._profile, self._profile_source, self._fit
                controller, scan = self._controller, self._scan
            data = {
                "profile": clean_json(profile.to_dict()),
                "profile_source": source,
                "fit": fit,
                "controller": controller.model_dump(),
                "scan": scan.model_dump(),
            }
            self.store.put_kv("live", data)
            self._saved_version = version

    def close(self) -> None:
        """Write anything not yet stored (normally nothing: every change is written)."""
        self.flush()

    # --- reading --------------------------------------------------------------------------
    def _key(self, controller=None, scan=None, profile_version=None) -> tuple:
        return (
            self._profile_version if profile_version is None else profile_version,
            (controller or self._controller).model_dump_json(),
            (scan or self._scan).model_dump_json(),
        )

    def set_limits(self, limits: SafetyLimits) -> None:
        """Change the safety limits (cached verdicts are dropped)."""
        with self._lock:
            self.limits = limits
            self._cache.clear()

    def _evaluate(self, key, profile, controller, scan) -> Verdict:
        def compute():
            with self._compute:
                return evaluate(profile, controller, scan, self.limits, n_points=ANALYSIS_POINTS)

        return self._cache.get_or_compute(key, compute).verdict

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(
                self._profile,
                self._profile_version,
                self._profile_source,
                self._controller,
                self._scan,
                self._version,
            )

    @property
    def controller(self) -> ControllerConfig:
        return self._controller

    @property
    def scan(self) -> ScanSettings:
        return self._scan

    @property
    def profile(self) -> ScannerProfile:
        return self._profile

    def _active(self):
        with self._lock:
            return self._key(), self._profile, self._controller, self._scan

    def verdict(self) -> Verdict:
        """The safety verdict of the active configuration (cached)."""
        key, profile, controller, scan = self._active()
        return self._evaluate(key, profile, controller, scan)

    def analysis_json(self, bode: bool = True) -> bytes:
        """GET /analysis for the active controller, encoded once per configuration."""
        key, profile, controller, scan = self._active()
        self._evaluate(key, profile, controller, scan)
        entry = self._cache.get(key)
        if entry is None:  # evicted meanwhile (very unlikely): encode without caching
            entry = _Entry(self._evaluate(key, profile, controller, scan))
        with entry.lock:  # one encode per entry, the other requests wait for it
            cached = entry.analysis_json.get(bode)
            if cached is None:
                body = analysis_body(entry.verdict, controller, bode)
                cached = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
                entry.analysis_json[bode] = cached
        return cached

    def propose(self, controller: ControllerConfig) -> Verdict:
        """The verdict for ``controller`` with the active scan and model (cached)."""
        with self._lock:
            key = self._key(controller=controller)
            profile, scan = self._profile, self._scan
        return self._evaluate(key, profile, controller, scan)

    def analysis_summary(self) -> dict:
        return _safety_summary(self.verdict())

    def model_info(self) -> dict:
        with self._lock:
            version, p, source, fit = (
                self._profile_version,
                self._profile,
                self._profile_source,
                self._fit,
            )
            cached = self._model_info
        if cached is not None and cached[0] == version:
            return cached[1]
        try:
            res = p.g_sensor.resonance_hz()
        except ValueError:
            res = None
        try:
            dc = p.g_sensor.dc_gain()
        except ValueError:
            dc = None
        info = clean_json(
            {
                "profile": p.to_dict(),
                "source": source,
                "version": version,
                "resonance_hz": res,
                "dc_gain": dc,
                "bode": model_bode(p),
                "fit": fit,
            }
        )
        with self._lock:
            if version == self._profile_version:
                self._model_info = (version, info)
        return info

    # --- validation helpers ---------------------------------------------------------------
    def check_scan_geometry(self, scan: ScanSettings) -> None:
        """Rules between scan fields and the sample rate (ValueError naming the field)."""
        n = round(self.sample_rate_hz / scan.scan_rate_hz)
        if n < 2 * scan.pixels:
            raise ValueError(
                f"scan_rate_hz: at {scan.scan_rate_hz:g} Hz a line has {n} samples at "
                f"{self.sample_rate_hz:g} Hz; {scan.pixels} pixels need at least "
                f"{2 * scan.pixels} (scan_rate_hz ≤ "
                f"{self.sample_rate_hz / (2 * scan.pixels):.4g} Hz)"
            )

    # --- changing -------------------------------------------------------------------------
    def apply(
        self,
        *,
        controller: ControllerConfig | None = None,
        scan: ScanSettings | None = None,
        profile: ScannerProfile | None = None,
        profile_source: str | None = None,
        fit: dict | None = None,
    ) -> Verdict:
        """Commit the given parts if the resulting configuration is safe, else 409.

        The resulting combination is evaluated outside the lock; it is committed only if
        the state it was evaluated on is still the active one (otherwise it is evaluated
        again), so a commit is always of a checked combination.
        """
        while True:
            with self._lock:
                base = self._version
                new_c = controller or self._controller
                new_s = scan or self._scan
                new_p = profile or self._profile
                new_pv = self._profile_version + (1 if profile is not None else 0)
                active = self._controller
            key = self._key(controller=new_c, scan=new_s, profile_version=new_pv)
            if profile is None:
                verdict = self._evaluate(key, new_p, new_c, new_s)
            else:
                with self._compute:
                    verdict = evaluate(new_p, new_c, new_s, self.limits, n_points=ANALYSIS_POINTS)
            if not verdict.ok:
                raise Refused(
                    f"refused: {verdict.message()}",
                    reasons=verdict.reasons,
                    analysis=analysis_body(verdict, new_c, bode=True),
                    active_controller=active.model_dump(),
                )
            with self._lock:
                if self._version != base:
                    continue  # changed meanwhile: check against the new state
                changed = self._commit(controller, scan, profile, profile_source, fit, verdict)
            if changed:
                self.flush()  # committed to disk before the caller can acknowledge it
            return verdict

    def _commit(self, controller, scan, profile, profile_source, fit, verdict) -> list[str]:
        """Under ``_lock``: set the fields and broadcast, in commit order."""
        changed = []
        if controller is not None and controller != self._controller:
            self._controller = controller
            changed.append("controller")
        if scan is not None and scan != self._scan:
            self._scan = scan
            changed.append("scan")
        if profile is not None:
            self._profile = profile
            self._profile_version += 1
            self._profile_source = profile_source or "custom"
            self._fit = fit
            changed.append("model")
        if not changed:
            return changed
        self._version += 1
        if "model" in changed:
            self._cache.clear()
        self._cache.put(self._key(), verdict)
        now = time.time()
        if "controller" in changed:
            self._publish(
                {
                    "type": "controller",
                    "controller": self._controller.model_dump(),
                    "safety": _safety_summary(verdict),
                    "time": now,
                }
            )
        if "model" in changed:
            self._publish(
                {
                    "type": "model",
                    "source": self._profile_source,
                    "version": self._profile_version,
                    "profile": clean_json(self._profile.to_dict()),
                    "time": now,
                }
            )
        if "scan" in changed:
            self._publish({"type": "scan_settings", "scan": self._scan.model_dump()})
        return changed


def _safety_summary(v: Verdict) -> dict:
    a = v.analysis
    return clean_json(
        {
            "safe": v.ok,
            "reasons": v.reasons,
            "stable": a.stable,
            "gain_margin_db": a.gain_margin_db,
            "phase_margin_deg": a.phase_margin_deg,
            "kc_range": list(a.kc_range) if a.kc_range else None,
            "drive": v.drive,
        }
    )


def analysis_body(v: Verdict, controller: ControllerConfig, bode: bool = True) -> dict:
    """The JSON of GET/POST /analysis and of a 409: the loop analysis plus the verdict."""
    body = clean_json(v.analysis.to_dict(include_arrays=bode))
    body["mode"] = controller.mode
    body["notch_enabled"] = controller.notch_enabled
    body["safety"] = {"safe": v.ok, "reasons": v.reasons, "drive": v.drive}
    return body
