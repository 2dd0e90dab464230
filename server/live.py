"""The live configuration: active model, controller and scan settings, behind the safety gate.

Every change goes through :meth:`Live.apply`, one at a time, which evaluates the *resulting*
combination (controller × scan × model) with :func:`server.safety.evaluate`, and either
commits it (persisted, broadcast) or raises :class:`~server.errors.Refused` (409) leaving
everything unchanged. The scanner worker reads a consistent snapshot per line.

An accepted change is first written to the store (:mod:`server.persist`, a committed SQLite
transaction) and only then committed in memory and broadcast: a change acknowledged with
200 survives a SIGKILL right after, and a write that fails raises
:class:`~server.persist.NotSaved` (503) with nothing changed. The write happens outside the
lock the scanner worker takes every line.
Verdicts are cached by configuration (:class:`VerdictCache`), switch-transient checks by
switch (:class:`SwitchCache`); the broadcast messages are
the typed models of :mod:`server.schemas.stream`.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Callable

import cachetools

from afmcore.bounds import KC_BOUNDS
from afmcore.errors import ParameterError
from afmcore.loop_analysis import default_freq_hz
from afmcore.margins import margin_policy
from afmcore.models import ScannerProfile, paper_scanner_profile
from afmcore.scan_rules import FEEDBACK_MODES, min_samples_per_line, samples_per_line
from afmcore.units import db
from server.errors import Refused
from server.live_state import LiveState, config_key
from server.persist import SettingsWriter, read_settings
from server.safety import (
    SafetyLimits,
    Verdict,
    evaluate,
    large_signal_allowance,
    large_signal_basis,
    switch_reason,
)
from server.schemas.controller import ControllerConfig, paper_controller
from server.schemas.scan import ScanSettings
from server.schemas.stream import ControllerMessage, ModelMessage, ScanSettingsMessage

__all__ = [
    "Live",
    "LiveState",
    "SwitchCache",
    "VerdictCache",
    "default_scan",
    "model_bode",
    "analysis_body",
]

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
        "mag_db": db(g).tolist(),
        "phase_deg": np.degrees(np.unwrap(np.angle(g))).tolist(),
    }


class VerdictCache:
    """Verdicts by configuration key, least recently used out (a slider that goes back
    and forth, or many clients asking about the same controller, cost one analysis).

    Each key is computed once: concurrent requests for a key that is being computed wait
    for that computation (cachetools' ``cachedmethod`` with a condition) instead of
    starting their own; if it fails, the next caller computes again."""

    def __init__(self, size: int = 128):
        self._lru: cachetools.LRUCache = cachetools.LRUCache(maxsize=size)
        self._cond = threading.Condition(threading.Lock())

    @cachetools.cachedmethod(
        cache=lambda self: self._lru,
        key=lambda self, key, compute: key,
        lock=lambda self: self._cond,
        condition=lambda self: self._cond,
    )
    def get_or_compute(self, key: tuple, compute) -> Verdict:
        return compute()

    def get(self, key: tuple) -> Verdict | None:
        with self._cond:
            return self._lru.get(key)

    def put(self, key: tuple, verdict: Verdict) -> None:
        with self._cond:
            self._lru[key] = verdict

    def clear(self) -> None:
        with self._cond:
            self._lru.clear()

    def __len__(self) -> int:
        with self._cond:
            return len(self._lru)


class SwitchCache(VerdictCache):
    """Switch-transient reasons (a reason dict, or None: the switch stays in range) by
    switch key: :class:`VerdictCache`'s LRU, each key computed once; each caller gets its
    own copy of a reason."""

    def __init__(self, size: int = 64):
        super().__init__(size)

    def get_or_compute(self, key: tuple, compute: Callable[[], dict | None]) -> dict | None:
        reason = super().get_or_compute(key, compute)
        return None if reason is None else copy.deepcopy(reason)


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
        #: whether a scan runs now (the app binds it to the scanner service): a controller
        #: switch is checked for its transient only then (a scan starts from rest). Until
        #: bound it answers True, the safe side.
        self.scanning: Callable[[], bool] = lambda: True
        self._lock = threading.RLock()
        self._compute = threading.Semaphore(1)
        # the one live-state record, replaced (never mutated) under ``_lock``
        self._state = LiveState(
            profile=paper_scanner_profile(),
            profile_source="paper",
            fit=None,
            controller=paper_controller(),
            scan=default_scan(),
        )
        self._cache = VerdictCache()
        self._writer = SettingsWriter(store, self._persisted)
        # one change at a time: a change is written to the store, then committed in memory
        # (readers, e.g. the scanner worker, only ever take ``_lock``)
        self._apply_lock = threading.Lock()
        self._model_info: tuple[int, dict] | None = None
        self._policy: cachetools.LRUCache = cachetools.LRUCache(maxsize=32)
        self._switches = SwitchCache()
        self._restore()

    # --- persistence ----------------------------------------------------------------------
    def _restore(self) -> None:
        """Reload the last committed settings; anything invalid or unsafe is dropped."""
        saved = read_settings(self.store)
        if saved is None:
            return
        try:
            self.check_scan_geometry(saved.scan)
            verdict = evaluate(
                saved.profile, saved.controller, saved.scan, self.limits, n_points=ANALYSIS_POINTS
            )
        except Exception:  # noqa: BLE001 - a broken entry must not stop the server
            return
        if not verdict.ok:
            return
        self._state = saved
        self._cache.put(self._key(), verdict)

    def _persisted(self) -> tuple[int, LiveState]:
        """The version and the state to persist."""
        with self._lock:
            return self._state.version, self._state

    def flush(self) -> None:
        """Write the current settings to the store unless this (or a newer) version is
        already there (:class:`server.persist.SettingsWriter`). Returns after the commit."""
        self._writer.flush()

    def close(self) -> None:
        """Write anything not yet stored (normally nothing: every change is written)."""
        self.flush()

    # --- reading --------------------------------------------------------------------------
    def _key(self, controller=None, scan=None, profile_version=None) -> tuple:
        """The verdict cache key: model version, controller and scan (the active ones for
        those not given)."""
        st = self._state
        return config_key(
            st.profile_version if profile_version is None else profile_version,
            controller or st.controller,
            scan or st.scan,
        )

    def set_limits(self, limits: SafetyLimits) -> None:
        """Change the safety limits (cached verdicts are dropped)."""
        with self._lock:
            self.limits = limits
            self._cache.clear()
            self._policy.clear()
            self._switches.clear()

    def _evaluate(self, key, profile, controller, scan) -> Verdict:
        def compute():
            with self._compute:
                return evaluate(profile, controller, scan, self.limits, n_points=ANALYSIS_POINTS)

        return self._cache.get_or_compute(key, compute)

    def snapshot(self) -> LiveState:
        """The live state (an immutable record: model, controller, scan and versions)."""
        with self._lock:
            return self._state

    @property
    def controller(self) -> ControllerConfig:
        return self._state.controller

    @property
    def scan(self) -> ScanSettings:
        return self._state.scan

    @property
    def profile(self) -> ScannerProfile:
        return self._state.profile

    def _active(self) -> tuple[tuple, LiveState]:
        """The verdict cache key of the active state, and the state, read together."""
        with self._lock:
            return self._key(), self.snapshot()

    @property
    def version(self) -> int:
        """The state version: +1 on every committed change of model, controller or scan."""
        return self._state.version

    def verdict(self) -> Verdict:
        """The safety verdict of the active configuration (cached)."""
        key, s = self._active()
        return self._evaluate(key, s.profile, s.controller, s.scan)

    def analysis(self, bode: bool = True) -> dict:
        """GET /analysis for the active controller (the verdict is cached): with the state
        ``version`` it describes, the controller it analysed, and the margin policy's
        accepted K_C range (:func:`afmcore.margins.margin_policy`)."""
        key, s = self._active()
        v = self._evaluate(key, s.profile, s.controller, s.scan)
        policy = self.policy(s.controller, s.profile, s.profile_version, s.scan)
        return analysis_body(v, s.controller, bode, version=s.version, policy=policy)

    def propose(self, controller: ControllerConfig) -> Verdict:
        """The verdict for ``controller`` with the active scan and model (cached)."""
        with self._lock:
            key = self._key(controller=controller)
            profile, scan = self._state.profile, self._state.scan
        return self._evaluate(key, profile, controller, scan)

    def propose_body(
        self, controller: ControllerConfig, bode: bool = True, verdict: Verdict | None = None
    ) -> dict:
        """POST /analysis: the analysis of a proposal against the active state, marked with
        the state ``version`` it was evaluated on."""
        with self._lock:
            st = self._state
        version, profile, pv = st.version, st.profile, st.profile_version
        v = verdict if verdict is not None else self.propose(controller)
        pol = self.policy(controller, profile, pv, st.scan)
        return analysis_body(v, controller, bode, version=version, policy=pol)

    def policy(
        self,
        controller: ControllerConfig,
        profile=None,
        profile_version: int | None = None,
        scan: ScanSettings | None = None,
    ) -> dict:
        """The K_C range the gate accepts and the gain margin against K_C for
        ``controller``'s loop shape (K_C only selects the interval), cached per shape and
        required margin: the policy's plus the piezo's large-signal allowance for ``scan``
        (default the active scan; :func:`server.safety.large_signal_allowance`)."""
        with self._lock:
            if profile is None:
                profile, profile_version = self._state.profile, self._state.profile_version
            if scan is None:
                scan = self._state.scan
        shape_key = controller.model_copy(update={"kc": 1.0}).model_dump_json(
            include={"kc", "notch_enabled", "pid", "notch"}
        )
        lim = self.limits
        allowance_db, gain = large_signal_allowance(profile, scan.scan_size_um, lim)
        need_db = lim.min_gain_margin_db + allowance_db
        key = (profile_version, shape_key, need_db, lim.min_phase_margin_deg)
        with self._lock:
            base = self._policy.get(key)
        if base is None:
            design = controller.model_copy(update={"kc": 1.0}).design()
            with self._compute:
                base = margin_policy(
                    design.shape_model() * profile.g_sensor,
                    1.0,
                    min_gain_margin_db=need_db,
                    min_phase_margin_deg=lim.min_phase_margin_deg,
                    kc_bounds=KC_BOUNDS,
                )
            with self._lock:
                self._policy[key] = base
        out = _select_range(base, controller)
        out["policy"].update(
            policy_gain_margin_db=lim.min_gain_margin_db,
            large_signal_allowance_db=allowance_db,
            large_signal_gain=gain,
            large_signal_basis=large_signal_basis(profile, lim),
            scan_size_um=scan.scan_size_um,
        )
        return out

    def analysis_summary(self) -> dict:
        return _safety_summary(self.verdict())

    def model_info(self) -> dict:
        with self._lock:
            st = self._state
            cached = self._model_info
        version, p, source, fit = st.profile_version, st.profile, st.profile_source, st.fit
        if cached is not None and cached[0] == version:
            return {**cached[1], "state_version": st.version}
        try:
            res = p.g_sensor.resonance_hz()
        except ValueError:
            res = None
        try:
            dc = p.g_sensor.dc_gain()
        except ValueError:
            dc = None
        info = {
            "profile": p.to_dict(),
            "source": source,
            "version": version,
            "resonance_hz": res,
            "dc_gain": dc,
            "bode": model_bode(p),
            "fit": fit,
        }
        with self._lock:
            if version == self._state.profile_version:
                self._model_info = (version, info)
            return {**info, "state_version": self._state.version}

    # --- validation helpers ---------------------------------------------------------------
    def check_scan_geometry(self, scan: ScanSettings) -> None:
        """Rules between scan fields and the sample rate (ParameterError naming the field):
        a line of ``pixels`` pixels needs :func:`~afmcore.scan_rules.min_samples_per_line`
        samples of the :func:`~afmcore.scan_rules.samples_per_line` the scanner runs."""
        n = samples_per_line(self.sample_rate_hz, scan.scan_rate_hz)
        need = min_samples_per_line(scan.pixels)
        if n < need:
            raise ParameterError(
                "scan_rate_hz",
                f"at {scan.scan_rate_hz:g} Hz a line has {n} samples at "
                f"{self.sample_rate_hz:g} Hz; {scan.pixels} pixels need at least "
                f"{need} (scan_rate_hz ≤ {self.sample_rate_hz / need:.4g} Hz)",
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

        The resulting combination is evaluated outside the locks; an accepted one is
        written to the store and only then committed in memory and broadcast, one change
        at a time (``_apply_lock``) and only if the state it was evaluated on is still the
        active one (otherwise it is evaluated again). A write that fails raises
        :class:`~server.persist.NotSaved` (503) and changes nothing; a change is on disk
        before the caller can acknowledge it.
        """
        return self._apply(controller, scan, profile, profile_source, fit)[0]

    def apply_controller(self, controller: ControllerConfig, bode: bool = True) -> dict:
        """Commit ``controller`` through the gate (as :meth:`apply`) and return the analysis
        the gate computed for it (:func:`analysis_body`, at the state version the change
        committed): what PUT/PATCH /controller answer, so a client needs no GET /analysis."""
        verdict, version, profile, pv = self._apply(controller, None, None, None, None)
        pol = self.policy(controller, profile, pv)
        return analysis_body(verdict, controller, bode, version=version, policy=pol)

    def _apply(self, controller, scan, profile, profile_source, fit):
        """:meth:`apply`; returns the verdict, the state version it committed as, and the
        model (profile and its version) it was evaluated on."""
        while True:
            with self._lock:
                st = self._state
            base = st.version
            new_c = controller or st.controller
            new_s = scan or st.scan
            new_p = profile or st.profile
            new_pv = st.profile_version + (1 if profile is not None else 0)
            active = st.controller
            key = self._key(controller=new_c, scan=new_s, profile_version=new_pv)
            # a change made mid-scan: its switch must stay in range too
            lim = self.limits
            check_switch = controller is not None and new_c != active and self.scanning()
            if profile is None:
                verdict = self._evaluate(key, new_p, new_c, new_s)
            else:
                with self._compute:
                    verdict = evaluate(new_p, new_c, new_s, self.limits, n_points=ANALYSIS_POINTS)
            if verdict.ok and check_switch:
                if profile is None:
                    skey = self._switch_key(new_pv, active, new_c, new_s, lim)
                    switch = self._switch_reason(new_p, skey, active, new_c, new_s, lim)
                else:  # a new model: its version number is not yet its own, nothing kept
                    switch = switch_reason(new_p, active, new_c, new_s, lim)
                if switch is not None:
                    verdict = Verdict(verdict.analysis, dict(verdict.drive), [switch])
            if not verdict.ok:
                try:
                    pol = self.policy(new_c, new_p, new_pv, new_s) if profile is None else None
                except Exception:  # noqa: BLE001 - the refusal must not fail on extras
                    pol = None
                raise Refused(
                    f"refused: {verdict.message()}",
                    reasons=verdict.reasons,
                    analysis=analysis_body(verdict, new_c, bode=True, version=base, policy=pol),
                    active_controller=active.model_dump(),
                    version=base,
                )
            version = self._write_and_commit(
                base, verdict, controller, scan, profile, profile_source, fit
            )
            if version is not None:
                return verdict, version, new_p, new_pv
            # changed meanwhile: check against the new state

    @staticmethod
    def _switch_key(profile_version, active, controller, scan, lim) -> tuple:
        """The :class:`SwitchCache` key of the switch from ``active`` to ``controller`` in
        ``scan`` on the active model ``profile_version`` with the limits ``lim``."""
        return (
            int(profile_version),
            active.model_dump_json(),
            controller.model_dump_json(),
            float(scan.scan_size_um),
            float(scan.scan_rate_hz),
            int(scan.pixels),
            float(lim.amp_limit_v),
            float(lim.sample_rate_hz),
        )

    def _switch_reason(self, profile, key, active, controller, scan, lim) -> dict | None:
        """:func:`server.safety.switch_reason` of the switch from ``active`` to
        ``controller`` in ``scan`` on ``profile``, kept under ``key`` (:meth:`_switch_key`,
        :class:`SwitchCache`): the prediction is deterministic (the ideal twin, no noise),
        so a switch checked before (a slider moved back and forth between two values) is
        answered with the very reason a new computation gives, without its ≈ 50,000
        simulated samples. A model or limits change starts a new key."""
        return self._switches.get_or_compute(
            key, lambda: switch_reason(profile, active, controller, scan, lim)
        )

    def _write_and_commit(self, base, verdict, controller, scan, profile, profile_source, fit):
        """Write the change evaluated on state ``base`` to the store, then commit it in
        memory (one change at a time). The state version it committed as (``base`` if it
        changed nothing), or None if the state is no longer ``base``."""
        with self._apply_lock:
            with self._lock:
                st = self._state
                if st.version != base:
                    return None
                changed = self._changes(controller, scan, profile)
                if not changed:
                    return base
                new = st.evolve(version=base + 1)
                if "controller" in changed:
                    new = new.evolve(controller=controller)
                if "scan" in changed:
                    new = new.evolve(scan=scan)
                if "model" in changed:
                    new = new.evolve(
                        profile=profile,
                        profile_version=st.profile_version + 1,
                        profile_source=profile_source or "custom",
                        fit=fit,
                    )
            # to disk first (outside _lock: the scanner worker never waits for the disk;
            # only this method changes the state, so it is still ``base`` afterwards)
            self._writer.write(new.version, new)
            with self._lock:
                self._commit(changed, new, verdict)
            return new.version

    def _changes(self, controller, scan, profile) -> list[str]:
        """Under ``_lock``: the parts the given values change, in commit order."""
        changed = []
        if controller is not None and controller != self._state.controller:
            changed.append("controller")
        if scan is not None and scan != self._state.scan:
            changed.append("scan")
        if profile is not None:
            changed.append("model")
        return changed

    def _commit(self, changed: list[str], new: LiveState, verdict: Verdict) -> None:
        """Under ``_lock``: make ``new`` the live state (it differs in the ``changed``
        parts, :meth:`_changes`, not empty) and broadcast the changes, in commit order."""
        self._state = new
        if "model" in changed:
            self._cache.clear()
        self._cache.put(self._key(), verdict)
        now = time.time()
        sv = new.version
        # every change message carries the new state version; a client that has rendered
        # an older one refetches (GET /analysis carries the version it describes)
        if "controller" in changed:
            self._publish(
                ControllerMessage(
                    controller=new.controller.model_dump(),
                    safety=_safety_summary(verdict),
                    time=now,
                    state_version=sv,
                )
            )
        if "model" in changed:
            self._publish(
                ModelMessage(
                    source=new.profile_source,
                    version=new.profile_version,
                    profile=new.profile.to_dict(),
                    time=now,
                    state_version=sv,
                    safety=_safety_summary(verdict),
                )
            )
        if "scan" in changed:
            self._publish(ScanSettingsMessage(scan=new.scan.model_dump(), state_version=sv))


def _safety_summary(v: Verdict) -> dict:
    """The verdict without the Bode arrays (:class:`server.schemas.stream.SafetySummary`)."""
    a = v.analysis
    return {
        "safe": v.ok,
        "reasons": v.reasons,
        "stable": a.stable,
        "gain_margin_db": a.gain_margin_db,
        "phase_margin_deg": a.phase_margin_deg,
        "kc_range": list(a.kc_range) if a.kc_range else None,
        "drive": v.drive,
    }


def _select_range(base: dict, controller: ControllerConfig) -> dict:
    """``base`` (computed at K_C = 1) with the accepted interval that holds (or is nearest
    to) ``controller.kc`` and whether the loop rules apply in its mode."""
    import math

    kc = controller.kc
    acc = base["kc_accepted_intervals"]
    rng = None
    if acc:
        rng = next(([a, b] for a, b in acc if a <= kc <= b), None)
        if rng is None:
            a, b = min(
                acc, key=lambda iv: min(abs(math.log(iv[0] / kc)), abs(math.log(iv[1] / kc)))
            )
            rng = [a, b]
    out = dict(base)
    out["kc_accepted_range"] = rng
    out["policy"] = {**base["policy"], "applies": controller.mode in FEEDBACK_MODES}
    return out


def analysis_body(
    v: Verdict,
    controller: ControllerConfig,
    bode: bool = True,
    *,
    version: int | None = None,
    policy: dict | None = None,
) -> dict:
    """The JSON of GET/POST /analysis and of a 409: the loop analysis plus the verdict;
    with ``version`` (the state version it was evaluated on), the ``controller`` analysed,
    and the gate's accepted K_C range and gain-margin curve (``policy``)."""
    body = v.analysis.to_dict(include_arrays=bode)
    body["mode"] = controller.mode
    body["notch_enabled"] = controller.notch_enabled
    body["safety"] = {"safe": v.ok, "reasons": v.reasons, "drive": v.drive}
    body["controller"] = controller.model_dump()
    if version is not None:
        body["state_version"] = int(version)
    if policy is not None:
        body.update(policy)
    return body
