"""The per-sample constant-force loop, compiled with numba (the x twin's pattern:
:mod:`afmcore.twin.loop` — parallel ZOH plant bank, cascade Tustin controller bank,
play operators, creep elements, all state in arrays that persist across calls).

Per sample k (state owned by :class:`afmcore.zaxis.sim.ZEngine`):

1. z[k] = the z piezo's extension (nm), the plant bank's output (strictly proper);
2. δ* = surface[k] + coupling[k] + z[k] + offset; contact iff δ* ≥ 0, else δ = 0 (free
   cantilever, force 0) and the sample is counted contact-lost;
3. the deflection sensor: v = g_d·(δ + σ·n[k]), ADC-quantized and clipped (counted);
4. safety (when on and not yet tripped): a measured deflection above the force limit,
   or the previous drive at or past the drive guard, trips the guard (counted by cause);
   from then on the line is *stopped*: the controller is frozen and the drive ramps
   towards ``v_min`` (retract) at the safe rate;
5. otherwise e = v_set − v through the controller's cascade, u = u_ff[k] + K·C(e);
6. DAC quantization → slew limit → rails (counted); the loop delay (whole samples);
7. Prandtl–Ishlinskii hysteresis, creep, then the plant sections advance.

``out`` rows: z (nm), δ (nm, ≥ 0), measured deflection (V), applied drive (V),
contact (1/0), stopped (1/0).

Arithmetic (:data:`FMA_ONLY`): a·b + c is contracted into fused multiply-adds, the
converters multiply by 1/LSB (as the x loop does) instead of dividing by the LSB, and the
actuator's sums are split (:func:`_actuate_z`): rounding-level differences from the
plain-order arithmetic of the 3c918ac/s23-int kernel (measured ≤ 5e-15 relative on a
150 Hz frame, the same counters and stopped lines: ``bench/zaxis_speed.py``), never
NaN/inf assumptions.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from rocket_fft import c2r, r2c  # DUCC0's transforms in numba: the feedforward's inverse

__all__ = [
    "run_z",
    "frame_line",
    "frame_block",
    "inverse_line",
    "FF_CODES",
    "F_SLOTS",
    "S_SLOTS",
    "COUNT_KEYS",
    "N_OUT",
    "LAYOUT_SLOTS",
    "N_WORK",
]

#: float parameter slots
F_SLOTS = (
    "setpoint_v",
    "defl_v_per_nm",
    "noise_nm",
    "adc_lsb",
    "adc_range",
    "dac_lsb",
    "slew_per_sample",
    "v_min",
    "v_max",
    "w0",
    "force_limit_nm",
    "guard_v_min",
    "guard_v_max",
    "retract_per_sample",
    "c_gain",
    "p_gain",
    "safety_on",
    "spring_constant_n_per_m",
)
(
    F_SP,
    F_GD,
    F_NOISE,
    F_ADC_LSB,
    F_ADC_RANGE,
    F_DAC_LSB,
    F_SLEW,
    F_VMIN,
    F_VMAX,
    F_W0,
    F_FLIM,
    F_GVMIN,
    F_GVMAX,
    F_RETRACT,
    F_CGAIN,
    F_PGAIN,
    F_SAFETY,
    F_KN,
) = range(len(F_SLOTS))
#: persistent scalar state slots
S_SLOTS = ("u_prev", "offset_nm", "stopped", "dpos")
S_UPREV, S_OFFSET, S_STOPPED, S_DPOS = range(len(S_SLOTS))
#: counters, in order
COUNT_KEYS = (
    "contact_lost",
    "force_limit_trips",
    "crash_guard_trips",
    "drive_clip",
    "drive_slew",
    "deflection_adc_clip",
    "stopped_samples",
)
N_OUT = 6
#: numba's fastmath flags of the per-sample kernel: FMA contraction only (a·b + c in one
#: rounding: the dependent chains of the sections, controller and creep get shorter). No
#: reassociation and no NaN/inf assumptions, so the guards (np.isfinite, comparisons)
#: still see NaN and inf.
FMA_ONLY = {"contract"}


@njit(cache=True, nogil=True, fastmath=FMA_ONLY, inline="always")
def _actuate_z(ud, w0, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst):  # pragma: no cover - compiled
    """The x loop's actuator step (:func:`afmcore.twin.loop._actuate`: Prandtl–Ishlinskii
    hysteresis, creep, the plant sections' update) in fewer instructions and a shorter
    dependency chain: the play operators in a loop of their own (independent of each
    other: numba vectorizes it), their weighted sum in four partial sums added pairwise
    (the z twin has 16 operators: 4 + 2 dependent additions, not 16), the creep outputs
    summed before they join the hysteresis output. The same terms, added in another
    order (rounding-level differences from the x loop's step). Section rows as
    :func:`afmcore.discretize._pack` writes them (a11, a12, a21, a22, b1, b2, c1, c2, d),
    by column number as in :func:`run_z`: the compiled z loop reads nothing from another
    file, so numba's on-disk cache (keyed on this file) never serves a stale build.
    Returns the plant input v (V)."""
    nh = h_r.shape[0]
    # the play operators first (independent of each other: vectorizable), then their
    # weighted sum in four partial sums
    for i in range(nh):
        h_y[i] = min(max(h_y[i], ud - h_r[i]), ud + h_r[i])
    a0 = w0 * ud
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    i = 0
    while i + 4 <= nh:
        a0 += h_w[i] * h_y[i]
        a1 += h_w[i + 1] * h_y[i + 1]
        a2 += h_w[i + 2] * h_y[i + 2]
        a3 += h_w[i + 3] * h_y[i + 3]
        i += 4
    while i < nh:
        a0 += h_w[i] * h_y[i]
        i += 1
    vh = (a0 + a1) + (a2 + a3)
    cz = 0.0
    for j in range(c_a.shape[0]):
        cz += c_z[j]
        c_z[j] = c_a[j] * c_z[j] + c_b[j] * vh
    v = vh + cz
    for i in range(pst.shape[0]):
        s1 = pst[i, 0]
        s2 = pst[i, 1]
        pst[i, 0] = psec[i, 0] * s1 + psec[i, 1] * s2 + psec[i, 4] * v
        pst[i, 1] = psec[i, 2] * s1 + psec[i, 3] * s2 + psec[i, 5] * v
    return v


@njit(cache=True, nogil=True, fastmath=FMA_ONLY)
def run_z(
    surface_nm,
    coupling_nm,
    u_ff,
    noise,
    fp,
    psec,
    pst,
    csec,
    cst,
    h_r,
    h_w,
    h_y,
    c_a,
    c_b,
    c_z,
    dbuf,
    st,
    counts,
    out,
    stats,
):  # pragma: no cover - compiled
    """Simulate ``len(surface_nm)`` samples (module docstring); mutates the states,
    ``counts``, ``out`` and ``stats`` (this line's sums for the metrics, as
    :func:`line_stats` computes them from ``out``); returns the index of the first
    stopped sample or −1."""
    n = surface_nm.shape[0]
    nps = psec.shape[0]
    ncs = csec.shape[0]
    nbuf = dbuf.shape[0]
    sp = fp[F_SP]
    gd = fp[F_GD]
    sig_n = fp[F_NOISE]
    adc_lsb = fp[F_ADC_LSB]
    adc_inv = 1.0 / adc_lsb if adc_lsb > 0.0 else 0.0
    adc_rng = fp[F_ADC_RANGE]
    dac_lsb = fp[F_DAC_LSB]
    dac_inv = 1.0 / dac_lsb if dac_lsb > 0.0 else 0.0
    slew = fp[F_SLEW]
    vmin = fp[F_VMIN]
    vmax = fp[F_VMAX]
    w0 = fp[F_W0]
    flim = fp[F_FLIM]
    gvmin = fp[F_GVMIN]
    gvmax = fp[F_GVMAX]
    retract = fp[F_RETRACT]
    cgain = fp[F_CGAIN]
    pgain = fp[F_PGAIN]
    safety = fp[F_SAFETY] > 0.5
    u_prev = st[S_UPREV]
    offset = st[S_OFFSET]
    stopped = st[S_STOPPED] > 0.5
    dpos = int(st[S_DPOS])
    first_stop = -1
    k_n = fp[F_KN]
    sp_nm = sp / gd
    fe_max = 0.0
    fe_sq = 0.0
    n_run = 0
    bad = 0
    h1 = 0.0
    h2 = 0.0
    n_he = 0
    for k in range(n):
        # 1. plant output
        z = 0.0
        for i in range(nps):
            z += psec[i, 6] * pst[i, 0] + psec[i, 7] * pst[i, 1]
        z *= pgain
        # 2. contact
        d = surface_nm[k] + coupling_nm[k] + z + offset
        contact = 1.0
        if d < 0.0:
            d = 0.0
            contact = 0.0
            counts[0] += 1
        # 3. sensor
        v = gd * (d + sig_n * noise[k])
        if adc_lsb > 0.0:
            v = np.floor(v * adc_inv + 0.5) * adc_lsb
        if v > adc_rng:
            v = adc_rng
            counts[5] += 1
        elif v < -adc_rng:
            v = -adc_rng
            counts[5] += 1
        # 4. safety
        if safety and not stopped:
            if v > flim * gd:
                stopped = True
                counts[1] += 1
            elif u_prev >= gvmax or u_prev <= gvmin:
                stopped = True
                counts[2] += 1
            if stopped and first_stop < 0:
                first_stop = k
        # 5. controller or retract
        if stopped:
            u = u_prev - retract
            if u < vmin:
                u = vmin
            counts[6] += 1
        else:
            sig = sp - v
            for i in range(ncs):
                s1 = cst[i, 0]
                s2 = cst[i, 1]
                y = csec[i, 6] * s1 + csec[i, 7] * s2 + csec[i, 8] * sig
                cst[i, 0] = csec[i, 0] * s1 + csec[i, 1] * s2 + csec[i, 4] * sig
                cst[i, 1] = csec[i, 2] * s1 + csec[i, 3] * s2 + csec[i, 5] * sig
                sig = y
            u = u_ff[k] + cgain * sig
            # 6. DAC, slew, rails
            if dac_lsb > 0.0:
                u = np.floor(u * dac_inv + 0.5) * dac_lsb
            du = u - u_prev
            if du > slew:
                u = u_prev + slew
                counts[4] += 1
            elif du < -slew:
                u = u_prev - slew
                counts[4] += 1
            if u > vmax:
                u = vmax
                counts[3] += 1
            elif u < vmin:
                u = vmin
                counts[3] += 1
        u_prev = u
        out[0, k] = z
        out[1, k] = d
        out[2, k] = v
        out[3, k] = u
        out[4, k] = contact
        out[5, k] = 1.0 if stopped else 0.0
        if not stopped:
            fe = k_n * (d - sp_nm)
            if np.isfinite(fe):
                a = abs(fe)
                if a > fe_max:
                    fe_max = a
                fe_sq += fe * fe
                n_run += 1
                if contact > 0.5:
                    hd = -z - surface_nm[k]
                    h1 += hd
                    h2 += hd * hd
                    n_he += 1
            else:
                bad += 1
        # delay line (whole samples)
        if nbuf > 0:
            ud = dbuf[dpos]
            dbuf[dpos] = u
            dpos += 1
            if dpos >= nbuf:
                dpos = 0
        else:
            ud = u
        # 7. hysteresis, creep, plant (the x loop's actuator step, short sums)
        _actuate_z(ud, w0, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst)
    st[S_UPREV] = u_prev
    st[S_STOPPED] = 1.0 if stopped else 0.0
    st[S_DPOS] = dpos
    stats[0] = fe_max
    stats[1] = fe_sq
    stats[2] = n_run
    stats[3] = max(h2 - h1 * h1 / n_he, 0.0) if n_he > 0 else 0.0
    stats[4] = n_he
    stats[5] = bad
    return first_stop


@njit(cache=True, nogil=True)
def surface_line(h, x0, y0, dx, x_um, y_um, out):  # pragma: no cover - compiled
    """Bilinear height of the grid ``h[iy, ix]`` (at x0 + ix·dx, y0 + iy·dx, µm) at the
    points (``x_um[k]``, ``y_um``), edge values outside — the same interpolation as
    :meth:`afmcore.twin.sample.CollagenSample.height_at`, one line without temporaries."""
    ny, nx = h.shape
    fy = (y_um - y0) / dx
    fy = min(max(fy, 0.0), ny - 1.000001)
    iy = int(fy)
    ty = fy - iy
    for k in range(x_um.shape[0]):
        fx = (x_um[k] - x0) / dx
        fx = min(max(fx, 0.0), nx - 1.000001)
        ix = int(fx)
        tx = fx - ix
        out[k] = (1.0 - ty) * ((1.0 - tx) * h[iy, ix] + tx * h[iy, ix + 1]) + ty * (
            (1.0 - tx) * h[iy + 1, ix] + tx * h[iy + 1, ix + 1]
        )
    return out


@njit(cache=True, nogil=True)
def surface_coupling_line(h, x0, y0, dx, x_um, y_um, ratio, surf, coup):
    # pragma: no cover - compiled
    """:func:`surface_line` into ``surf`` and the x→z coupling ratio·x·1000 (nm, x in µm)
    into ``coup``, in one call (a frame's per-line sampling)."""
    surface_line(h, x0, y0, dx, x_um, y_um, surf)
    for k in range(x_um.shape[0]):
        coup[k] = ratio * x_um[k] * 1e3


@njit(cache=True, nogil=True)
def line_stats(out, surface_nm, setpoint_nm, k_n_per_m):  # pragma: no cover - compiled
    """Per-line sums for the metrics from a :func:`run_z` ``out`` block: (max |force
    error| nN, Σ force error², running samples, Σ height error², in-contact running
    samples, non-finite samples). The height error is −z − surface with its mean over the
    in-contact running samples removed."""
    n = surface_nm.shape[0]
    fe_max = 0.0
    fe_sq = 0.0
    n_run = 0
    bad = 0
    s1 = 0.0
    s2 = 0.0
    n_he = 0
    for k in range(n):
        if out[5, k] > 0.5:
            continue
        fe = k_n_per_m * (out[1, k] - setpoint_nm)
        if not np.isfinite(fe):
            bad += 1
            continue
        a = abs(fe)
        if a > fe_max:
            fe_max = a
        fe_sq += fe * fe
        n_run += 1
        if out[4, k] > 0.5:
            d = -out[0, k] - surface_nm[k]
            s1 += d
            s2 += d * d
            n_he += 1
    he_sq = s2 - s1 * s1 / n_he if n_he > 0 else 0.0
    return fe_max, fe_sq, n_run, max(he_sq, 0.0), n_he, bad


@njit(cache=True, nogil=True)
def bin_images(out, n_fwd, idx, inv_cnt, setpoint_nm, k_n, topo, err, force, row):
    # pragma: no cover - compiled
    """Row ``row`` of the three images from a :func:`run_z` ``out`` block: the mean per
    pixel bin ``idx`` (the x twin's equal-time bins, ``inv_cnt`` = 1/count) over the
    first ``n_fwd`` samples of −z (``topo``, nm), the measured deflection (``err``, V:
    the caller converts to the error in nm) and k·(δ − δ_set) (``force``, nN)."""
    npix = topo.shape[1]
    for j in range(npix):
        topo[row, j] = 0.0
        err[row, j] = 0.0
        force[row, j] = 0.0
    for k in range(n_fwd):
        j = idx[k]
        topo[row, j] -= out[0, k]
        err[row, j] += out[2, k]
        force[row, j] += out[1, k]
    for j in range(npix):
        c = inv_cnt[j]
        topo[row, j] *= c
        err[row, j] = err[row, j] * c
        force[row, j] = k_n * (force[row, j] * c - setpoint_nm)


#: the engine's packed layout (:meth:`afmcore.zaxis.sim.ZEngine._pack`): block sizes, then
#: the offsets of each block in ``coefs`` (fp, psec, csec, h_r, h_w, c_a, c_b) and in
#: ``states`` (pst, cst, h_y, c_z, dbuf, st)
LAYOUT_SLOTS = (
    "nps", "ncs", "nh", "ncr", "nbuf",
    "o_fp", "o_psec", "o_csec", "o_hr", "o_hw", "o_ca", "o_cb",
    "o_pst", "o_cst", "o_hy", "o_cz", "o_dbuf", "o_st",
)  # fmt: skip
(
    L_NPS, L_NCS, L_NH, L_NCR, L_NBUF,
    L_FP, L_PSEC, L_CSEC, L_HR, L_HW, L_CA, L_CB,
    L_PST, L_CST, L_HY, L_CZ, L_DBUF, L_ST,
) = range(len(LAYOUT_SLOTS))  # fmt: skip
#: rows of the frame path's per-line work block (:func:`frame_line`): the :func:`run_z`
#: ``out`` rows, then the sampled surface and coupling, the coupling predicted from the
#: planned x (feedforward), the previous-line estimate minus that coupling, and that
#: estimate with the coupling added back (the next line's feedforward disturbance); then
#: :func:`frame_block`'s: the line's drive, the "coupling" mode's drive (one per plan)
#: and the "both" mode's disturbance after a plan change
W_SURF, W_COUP, W_COUP_PRED, W_PREV, W_NEXT, W_U, W_UCOUP, W_D = range(N_OUT, N_OUT + 8)
N_WORK = N_OUT + 8


@njit(cache=True, nogil=True)
def frame_line(
    lay, coefs, states, counts, noise, h, geo, x_um, y_um, u_ff, work, learn,
    stats_all, counts_all, idx, inv_cnt, images, row,
):  # fmt: skip  # pragma: no cover - compiled
    """One line of a constant-force frame (:func:`frame_block` runs it per line): the traced
    surface and x→z coupling along ``x_um`` at ``y_um`` (:func:`surface_coupling_line`;
    ``geo`` = x0, y0, dx, coupling ratio, sensor V/nm, set point nm, spring constant N/m),
    :func:`run_z` on the engine's packed ``coefs``/``states`` (layout ``lay``,
    :data:`LAYOUT_SLOTS`) with the noise draws ``noise`` and feedforward ``u_ff``, this
    line's counters into ``counts_all[row]`` and sums into ``stats_all[row]``; when
    ``learn``, the previous-line estimate (``work[W_PREV]`` = δ̂ − z − coupling predicted,
    :meth:`afmcore.zaxis.feedforward.FeedforwardState.learn_arrays`' arithmetic, and
    ``work[W_NEXT]`` = that + the same coupling); row ``row`` of the three images
    (``images`` = topography, measured deflection V, force error; :func:`bin_images` over
    the forward half). ``work`` is (N_WORK, n). Returns the first stopped sample (−1:
    none)."""
    n = x_um.shape[0]
    nps, ncs, nh, ncr, nbuf = lay[L_NPS], lay[L_NCS], lay[L_NH], lay[L_NCR], lay[L_NBUF]
    fp = coefs[lay[L_FP] : lay[L_FP] + len(F_SLOTS)]
    psec = coefs[lay[L_PSEC] : lay[L_PSEC] + 9 * nps].reshape((nps, 9))
    csec = coefs[lay[L_CSEC] : lay[L_CSEC] + 9 * ncs].reshape((ncs, 9))
    h_r = coefs[lay[L_HR] : lay[L_HR] + nh]
    h_w = coefs[lay[L_HW] : lay[L_HW] + nh]
    c_a = coefs[lay[L_CA] : lay[L_CA] + ncr]
    c_b = coefs[lay[L_CB] : lay[L_CB] + ncr]
    pst = states[lay[L_PST] : lay[L_PST] + 2 * nps].reshape((nps, 2))
    cst = states[lay[L_CST] : lay[L_CST] + 2 * ncs].reshape((ncs, 2))
    h_y = states[lay[L_HY] : lay[L_HY] + nh]
    c_z = states[lay[L_CZ] : lay[L_CZ] + ncr]
    dbuf = states[lay[L_DBUF] : lay[L_DBUF] + nbuf]
    st = states[lay[L_ST] : lay[L_ST] + len(S_SLOTS)]
    surf = work[W_SURF, :n]
    coup = work[W_COUP, :n]
    surface_coupling_line(h, geo[0], geo[1], geo[2], x_um, y_um, geo[3], surf, coup)
    line_counts = counts_all[row]
    for j in range(counts.shape[0]):
        line_counts[j] = counts[j]
    out = work[:N_OUT, :n]
    stop = run_z(
        surf, coup, u_ff, noise, fp, psec, pst, csec, cst, h_r, h_w, h_y, c_a, c_b, c_z,
        dbuf, st, counts, out, stats_all[row],
    )  # fmt: skip
    for j in range(counts.shape[0]):
        line_counts[j] = counts[j] - line_counts[j]
    if learn:
        gd = geo[4]
        for k in range(n):
            prev = (out[2, k] / gd - out[0, k]) - work[W_COUP_PRED, k]
            work[W_PREV, k] = prev
            work[W_NEXT, k] = prev + work[W_COUP_PRED, k]
    bin_images(out, n // 2, idx, inv_cnt, geo[5], geo[6], images[0], images[1], images[2], row)
    return stop


@njit(cache=True, nogil=True)
def inverse_line(d, neg_g, out):  # pragma: no cover - compiled
    """``out`` = irfft(neg_g·rfft(d), n), n = len(d): the feedforward's inverse filter
    (:func:`afmcore.zaxis.feedforward.inverse_drive_v` with ``neg_g`` = −G_opt on the rfft
    grid of n samples) in compiled code — DUCC0's real transforms (the successor of the
    pocketfft SciPy runs: the same algorithms, rounding-level differences from scipy.fft,
    ~3e-16 relative) through rocket-fft's low-level calls, which write into our buffers
    and scale by exactly 1/n on the way back, as numpy.fft.irfft does (the same bits as
    rocket-fft's numpy.fft overloads, a fifth of their compile time). The product is the
    plain complex multiply (no FMA contraction), −G_opt first, as NumPy's. ``out`` may not
    be ``d``."""
    _inverse_into(d, neg_g, out, np.empty(d.shape[0] // 2 + 1, np.complex128))


@njit(cache=True, nogil=True)
def _inverse_into(d, neg_g, out, y):  # pragma: no cover - compiled
    """:func:`inverse_line` with the spectrum's buffer ``y`` (n // 2 + 1 complex) given:
    :func:`frame_block` allocates it once per call, not per line."""
    axes = np.zeros(1, np.int64)
    r2c(d, y, axes, True, 1.0, 1)
    for i in range(y.shape[0]):
        y[i] = neg_g[i] * y[i]
    c2r(y, out, axes, False, 1.0 / d.shape[0], 1)


#: feedforward modes as :func:`frame_block` takes them (the names of
#: :data:`afmcore.zaxis.loop.FEEDFORWARD_MODES` → code)
FF_CODES = {"none": 0, "coupling": 1, "previous_line": 2, "both": 3}


@njit(cache=True, nogil=True)
def frame_block(
    lay, coefs, states, counts, table, offs, h, geo, x_lines, ys, mode, new_plan, have_prev,
    first_u, neg_g, cp, work, stats_all, counts_all, idx, inv_cnt, images, row0,
):  # fmt: skip  # pragma: no cover - compiled
    """The lines of one x block of a constant-force frame in one call, holding no GIL:
    per line (``x_lines[j]``, ``ys[j]``) the feedforward drive, then :func:`frame_line`
    (sampling, the z loop, counters, sums, the previous-line estimate, the image row
    ``row0 + j``) — :meth:`afmcore.zaxis.sim.ConstantForceScan.scan_frame`'s per-line
    steps with the same arithmetic in the same order. The noise of line j is
    ``table[offs[j] : offs[j] + n]``.

    The drive (``mode`` :data:`FF_CODES`; ``cp`` the coupling predicted from the block's
    planned x, ``neg_g`` −G_opt for the line length, :func:`inverse_line`):

    * ``first_u`` of length n: line 0's drive as given (the frame's first line, after
      the settle lines the caller ran);
    * "none": 0; "coupling": inverse(cp), once per block;
    * no previous line in ``work`` (``have_prev`` false: the frame's start or a new line
      length): 0 ("previous_line") or inverse(cp) ("both");
    * "previous_line", or "both" with the plan of the previous line: inverse of the
      previous line's estimate ``work[W_NEXT]``;
    * "both" on line 0 when the block brings a new plan (``new_plan``):
      inverse(``work[W_PREV]`` + cp) — and then ``cp`` becomes the predicted coupling
      (``work[W_COUP_PRED]``) the estimates subtract.

    ``work`` is (N_WORK, n); the rows of ``work`` the estimate lives in carry over
    between calls. Returns the number of lines run (all of them: a tripped guard stops
    the z loop, not the frame — the lines after it run stopped, as line by line)."""
    k = x_lines.shape[0]
    n = x_lines.shape[1]
    learn = mode >= 2
    u = work[W_U]
    y = np.empty(n // 2 + 1, np.complex128)  # the FFTs' spectrum, for all lines
    if mode == 1:
        _inverse_into(cp, neg_g, work[W_UCOUP], y)
    for j in range(k):
        if j == 0 and first_u.shape[0] == n:
            u[:] = first_u
        elif mode == 0:
            u[:] = 0.0
        elif mode == 1:
            u[:] = work[W_UCOUP]
        elif not have_prev:
            if mode == 2:
                u[:] = 0.0
            else:
                _inverse_into(cp, neg_g, u, y)
        elif mode == 2 or not (j == 0 and new_plan):
            _inverse_into(work[W_NEXT], neg_g, u, y)
        else:
            d = work[W_D]
            for i in range(n):
                d[i] = work[W_PREV, i] + cp[i]
            _inverse_into(d, neg_g, u, y)
        if learn and j == 0 and new_plan:
            work[W_COUP_PRED, :] = cp
        o = offs[j]
        frame_line(
            lay, coefs, states, counts, table[o : o + n], h, geo, x_lines[j], ys[j], u,
            work, learn, stats_all, counts_all, idx, inv_cnt, images, row0 + j,
        )  # fmt: skip
        have_prev = learn
    return k
