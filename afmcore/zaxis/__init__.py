"""The z axis of the twin (issue 21): constant-force imaging beside the x twin's scan.

* :mod:`afmcore.zaxis.physics` — z piezo (resonance, hysteresis, creep, amplifier range
  and slew), cantilever (0.03 N/m) and deflection sensor, loss of contact, x→z coupling,
  and their provenance rows (:func:`~afmcore.zaxis.physics.z_parameter_provenance`);
* :mod:`afmcore.zaxis.loop` — the PI/PID (+ notch) loop on the deflection error, its
  transfer function, margins and exact stable gain set (the x axis's loop analysis);
* :mod:`afmcore.zaxis.kernel` — the compiled per-sample z loop (numba);
* :mod:`afmcore.zaxis.sim` — :class:`~afmcore.zaxis.sim.ZEngine` (one line at a time)
  and :class:`~afmcore.zaxis.sim.ConstantForceScan` (a frame on the x twin);
* :mod:`afmcore.zaxis.feedforward` — previous-line height and x→z coupling cancellation
  by the optimal inverse;
* :mod:`afmcore.zaxis.safety` — force limit and crash guard;
* :mod:`afmcore.zaxis.device` — :class:`~afmcore.zaxis.device.TwinZAxis`, the z loop a
  twin device runs beside its x lines (a :class:`afmcore.pipeline.device.ZAxisDevice`:
  approach, guard, image rows and line/frame metrics for the live scanner);
* :mod:`afmcore.zaxis.tune` — gains for a line rate and sample, and the certificate;
* :mod:`afmcore.zaxis.certify` — tune + set point + certificate in one call (what the CLI,
  the reproduce table and the generated-case study share);
* :mod:`afmcore.zaxis.generate` — generated z scanners, levers and samples, and the
  end-to-end check of one case (bench/zaxis_seeds.py);
* :mod:`afmcore.zaxis.identify` — the z plant (drive → deflection, in contact) identified
  by a multisine through :mod:`afmcore.identification`;
* :mod:`afmcore.zaxis.coupling_id` — the x→z coupling (nm of z per nm of x, the
  feedforward's model) identified by an x multisine with the z loop held in contact.

Typical use (what a server or CLI layer calls)::

    from afmcore.twin.scanner import TwinScanner
    from afmcore.zaxis.loop import ZLoopSettings, analyze_z_loop
    from afmcore.zaxis.physics import ZTwinParams
    from afmcore.zaxis.sim import ConstantForceScan, ZEngine
    from afmcore.zaxis.tune import frame_spectrum, tune_z, z_certificate

    p = ZTwinParams()
    xs = TwinScanner(mode="inv", scan_rate_hz=150.0, scan_size_um=2.4)
    spec = frame_spectrum(xs.sample(), xs.scan, p.coupling.ratio)
    tuned = tune_z(p, spec, setpoint_nm=20.0)          # ≥ 5 dB / 30°, bandwidth ≥ ¼ f_z
    sp = 1.2 * tuned.certificate["min_setpoint_nm"]     # keep contact with a margin
    cert = z_certificate(p, tuned.design, spec, sp)      # margins, bandwidth, bounds
    analysis = analyze_z_loop(p, tuned.design)          # Bode, margins, K_C set
    eng = ZEngine(p, ZLoopSettings(tuned.design, setpoint_nm=sp, feedforward="both"))
    frame = ConstantForceScan(xs, eng).scan_frame()
    frame.topography_nm, frame.error_nm, frame.force_error_nn, frame.metrics

``frame.metrics`` has ``force_error_max_nN``, ``force_error_rms_nN``,
``contact_lost_samples``, ``height_error_rms_nm`` (against the true traced sample),
``stopped_lines`` and the counters (guard trips, clipping, slew).
"""
