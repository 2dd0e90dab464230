"""The per-sample closed loop of Fig. 3, compiled with numba (the state it runs on is
owned by :class:`afmcore.twin.engine.TwinEngine`).

One call of :func:`run_loop` simulates a segment (one raster line, or any run of samples)
sample by sample, one call of :func:`run_lines` several raster lines of the same drive back
to back (each line at its own slow-axis position y and noise offsets, exactly as that many
:func:`run_loop` calls would, without a Python round trip per line); all state (plant, controller, play operators, creep, delay line, last drive) lives
in arrays that persist across calls, so consecutive segments are one continuous run.
Per sample k, at t_k = k/f_s:

1. true position x[k] = Σ C_i·ξ_i (µm; the true scanner as a parallel bank of exactly
   ZOH-discretized 2-state sections);
2. sensor x̂[k] = g_s·x[k] + σ_s·n[k], ADC-quantized and clipped (counted);
3. cantilever deflection on the imaged part of the line: the tip-dilated topography at
   the *actual* (x[k], y[k]), V_z = g_z·(h + setpoint) + σ_z·n[k], quantized/clipped and
   averaged into the row's pixel bins (equal time bins of the forward half);
4. feedback (modes "fb", "inv"): e = x̂_ref[k] − x̂[k] (x̂_ref = 0.053·x_opt, the loop's
   reference in V, as the planner forms it) through the cascade of Tustin-discretized
   sections of C₀·D, times K_C;
5. drive u = u_ff[k] + u_fb → DAC quantization → slew limit → rails (each counted);
6. delay line (integer + linear-interpolated fractional samples);
7. Prandtl–Ishlinskii hysteresis, creep elements, then the plant sections advance.

Parameters, coefficients and states travel in a few packed vectors, laid out by the
named slots of :mod:`afmcore.twin.loop_layout`, to keep the per-line call cheap. ``nogil=True`` lets a server thread run it without holding the GIL.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from afmcore.twin import loop_layout as L

__all__ = ["run_lines", "run_loop"]

_VIEW_ACC = 12  # index of ``acc`` in the tuple :func:`_views` returns


@njit(cache=True, nogil=True)
def _views(int_params, coefs, states):  # pragma: no cover - compiled
    """The named blocks of the packed ``coefs``/``states`` (views, no copies)."""
    ip = int_params
    nps = ip[L.I_NPS]
    ncs = ip[L.I_NCS]
    nh = ip[L.I_NH]
    ncr = ip[L.I_NCR]
    nbuf = ip[L.I_NBUF]
    o = ip[L.I_O_PSEC]
    psec = coefs[o : o + nps * L.PSEC_COLS].reshape((nps, L.PSEC_COLS))
    o = ip[L.I_O_CSEC]
    csec = coefs[o : o + ncs * L.CSEC_COLS].reshape((ncs, L.CSEC_COLS))
    h_r = coefs[ip[L.I_O_HR] : ip[L.I_O_HR] + nh]
    h_w = coefs[ip[L.I_O_HW] : ip[L.I_O_HW] + nh]
    c_a = coefs[ip[L.I_O_CA] : ip[L.I_O_CA] + ncr]
    c_b = coefs[ip[L.I_O_CB] : ip[L.I_O_CB] + ncr]
    pst = states[ip[L.I_O_PST] : ip[L.I_O_PST] + nps * 2].reshape((nps, 2))
    cst = states[ip[L.I_O_CST] : ip[L.I_O_CST] + ncs * 2].reshape((ncs, 2))
    h_y = states[ip[L.I_O_HY] : ip[L.I_O_HY] + nh]
    c_z = states[ip[L.I_O_CZ] : ip[L.I_O_CZ] + ncr]
    dbuf = states[ip[L.I_O_DBUF] : ip[L.I_O_DBUF] + nbuf]
    fstate = states[ip[L.I_O_FSTATE] : ip[L.I_O_FSTATE] + L.N_FSTATE]
    acc = states[ip[L.I_O_ACC] : ip[L.I_O_ACC] + L.N_ACC]
    return psec, pst, csec, cst, h_r, h_w, h_y, c_a, c_b, c_z, dbuf, fstate, acc


@njit(cache=True, nogil=True)
def run_loop(
    x_ref, u_ff, float_params, int_params, coefs, states, noise, topo, out, row
):  # pragma: no cover
    """Simulate ``len(x_ref)`` samples (see the module docstring); returns that count, or
    −1 without touching anything when ``int_params[I_LAYOUT_SIG]`` is not the layout
    this code was compiled against (a stale numba cache).

    Packed arguments keep the call cheap (slots: :mod:`afmcore.twin.loop_layout`):
    ``x_ref`` the loop's reference x̂_ref (V), ``u_ff`` the feedforward (V),
    ``float_params`` float parameters, ``int_params`` integer parameters, block sizes and
    offsets, delay index and counters, ``coefs`` all coefficients, ``states`` all states,
    ``out`` a (4, n) block receiving x (µm), x_opt − x (µm, x_opt = x̂_ref/ref_scale), the
    drive (V) and the sensor reading (V); ``row`` the pixel row."""
    if int_params[L.I_LAYOUT_SIG] != L.LAYOUT_SIG:
        return -1
    views = _views(int_params, coefs, states)
    ctx = (x_ref, u_ff, float_params, int_params, noise, topo, views)
    return _loop_core(ctx, out[0], out[1], out[2], out[3], row)


@njit(cache=True, nogil=True)
def run_lines(
    x_ref,
    u_ff,
    float_params,
    int_params,
    coefs,
    states,
    noise,
    topo,
    y_um,
    noise_offsets,
    out,
    rows,
    line_acc,
    line_counts,
):  # pragma: no cover
    """Simulate ``len(y_um)`` lines of the drive (``x_ref``, ``u_ff``, one line each) back
    to back; line j is read at slow-axis position ``y_um[j]`` with the noise offsets
    ``noise_offsets[j]`` (sensor, deflection) — bit for bit what that many
    :func:`run_loop` calls with ``F_Y_UM``/``I_NOISE_OFF_*`` set per line would give.

    ``out`` is (4, lines, n) (the rows of :func:`run_loop`'s ``out``, per line), ``rows``
    (lines, pixels) the pixel rows, ``line_acc`` (lines, N_ACC) the per-line accumulators
    and ``line_counts`` (lines, N_COUNTS) the clipped samples of each line. Returns the
    samples simulated, or −1 (touching nothing) for a stale layout."""
    if int_params[L.I_LAYOUT_SIG] != L.LAYOUT_SIG:
        return -1
    views = _views(int_params, coefs, states)
    ctx = (x_ref, u_ff, float_params, int_params, noise, topo, views)
    acc = views[_VIEW_ACC]
    n_lines = y_um.shape[0]
    before = np.empty(L.N_COUNTS, np.int64)
    total = 0
    for j in range(n_lines):
        float_params[L.F_Y_UM] = y_um[j]
        int_params[L.I_NOISE_OFF_S] = noise_offsets[j, 0]
        int_params[L.I_NOISE_OFF_D] = noise_offsets[j, 1]
        for m in range(L.N_COUNTS):
            before[m] = int_params[L.I_CNT_DRIVE + m]
        total += _loop_core(ctx, out[0, j], out[1, j], out[2, j], out[3, j], rows[j])
        for m in range(L.N_ACC):
            line_acc[j, m] = acc[m]
        for m in range(L.N_COUNTS):
            line_counts[j, m] = int_params[L.I_CNT_DRIVE + m] - before[m]
    return total


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _convert(v, lsb, inv_lsb, lo, hi):  # pragma: no cover - compiled
    """One converter reading (the sensor ADC, the deflection ADC): ``v`` rounded to the
    nearest multiple of ``lsb`` (``inv_lsb`` = 1/lsb; none when ``lsb`` <= 0), then
    clipped to [lo, hi]; returns (reading, 1 if clipped else 0)."""
    if lsb > 0.0:
        v = np.floor(v * inv_lsb + 0.5) * lsb
    if v > hi:
        return hi, 1
    if v < lo:
        return lo, 1
    return v, 0


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _actuate(ud, w0, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst):  # pragma: no cover - compiled
    """One sample of the piezo actuator after the delay: the Prandtl–Ishlinskii
    hysteresis (play operators ``h_r``/``h_w``/``h_y`` plus the linear weight ``w0``),
    the creep sections (``c_a``/``c_b``/``c_z``), then the plant sections' state update
    (``psec``/``pst``, layout :mod:`afmcore.twin.loop_layout`) driven by the result.
    Updates the states in place; returns the plant input v (V). Shared by the x loop and
    the z axis's (:mod:`afmcore.zaxis.kernel`)."""
    vh = w0 * ud
    for i in range(h_r.shape[0]):
        yi = min(max(h_y[i], ud - h_r[i]), ud + h_r[i])
        h_y[i] = yi
        vh += h_w[i] * yi
    v = vh
    for j in range(c_a.shape[0]):
        v += c_z[j]
        c_z[j] = c_a[j] * c_z[j] + c_b[j] * vh
    for i in range(pst.shape[0]):
        s1 = pst[i, 0]
        s2 = pst[i, 1]
        pst[i, 0] = psec[i, L.SEC_A11] * s1 + psec[i, L.SEC_A12] * s2 + psec[i, L.SEC_B1] * v
        pst[i, 1] = psec[i, L.SEC_A21] * s1 + psec[i, L.SEC_A22] * s2 + psec[i, L.SEC_B2] * v
    return v


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _grid_cell(p, p0, inv_dx, n):  # pragma: no cover - compiled
    """The topography grid cell of position ``p`` (µm) on a grid of ``n`` points from
    ``p0`` at spacing 1/``inv_dx``: (index i, fraction t in [0, 1)) with p clamped to the
    grid, so that points i and i + 1 both exist (bilinear interpolation)."""
    f = (p - p0) * inv_dx
    if f < 0.0:
        f = 0.0
    if f > n - 1.000001:
        f = n - 1.000001
    i = int(f)
    return i, f - i


@njit(cache=True, nogil=True, fastmath=True)
def _loop_core(ctx, out_x, out_e, out_u, out_s, row):  # pragma: no cover - compiled
    """Simulate ``len(x_ref)`` samples; see the module docstring for the per-sample order.

    ``ctx`` is what both entry points pass alike, the tuple (x_ref, u_ff, float_params,
    int_params, noise, topo, views) with ``views`` the named blocks :func:`_views`
    returns (numba unpacks the tuples at no cost).

    ``psec`` is the plant's parallel bank, rows (a11, a12, a21, a22, b1, b2, c1, c2, d,
    ca1, ca2, cb) with (ca1, ca2) = C·A and cb = C·B of the section (so the next output
    is C·A·ξ + C·B·v: one multiply-add once v is known); ``csec`` the controller's cascade
    bank, rows (a11, a12, a21, a22, b1, b2, c1, c2, d). ``pst``/``cst`` are their (n, 2)
    states. Mutated in place: ``pst``, ``cst``, ``h_y`` (play operators), ``c_z`` (creep),
    ``dbuf`` and ``int_params[I_WIDX]`` (delay line, write index), ``fstate`` = [last
    drive, last plant input, current true position], ``int_params[I_CNT_*]`` (+=
    saturations). Outputs: ``out_x`` (µm), ``out_e`` = x_opt − x (µm, x_opt = x_ref /
    ref_scale), ``out_u`` (V),
    ``out_s`` (sensor reading, V), ``row`` (pixel means, V), ``acc`` = [max |e|, Σ e²] of
    the true or (``err_sensor``) the sensor-measured error.
    """
    x_ref, u_ff, float_params, int_params, noise, topo, views = ctx
    psec, pst, csec, cst, h_r, h_w, h_y, c_a, c_b, c_z, dbuf, fstate, acc = views
    n = x_ref.shape[0]
    nps = psec.shape[0]
    ncs = csec.shape[0]
    nbuf = dbuf.shape[0]
    mask = noise.shape[0] - 1

    ref_scale = float_params[L.F_REF_SCALE]
    u_lo = float_params[L.F_U_LO]
    u_hi = float_params[L.F_U_HI]
    slew = float_params[L.F_SLEW_PER_SAMPLE]
    dac_lsb = float_params[L.F_DAC_LSB]
    sens_gain = float_params[L.F_SENS_GAIN]
    sens_sigma = float_params[L.F_SENS_SIGMA]
    adc_lsb = float_params[L.F_ADC_LSB]
    adc_lo = float_params[L.F_ADC_LO]
    adc_hi = float_params[L.F_ADC_HI]
    defl_gain = float_params[L.F_DEFL_GAIN]
    defl_offset = float_params[L.F_DEFL_OFFSET]
    defl_sigma = float_params[L.F_DEFL_SIGMA]
    defl_lsb = float_params[L.F_DEFL_LSB]
    defl_lo = float_params[L.F_DEFL_LO]
    defl_hi = float_params[L.F_DEFL_HI]
    dfrac = float_params[L.F_DELAY_FRAC]
    tx0 = float_params[L.F_TOPO_X0]
    ty0 = float_params[L.F_TOPO_Y0]
    tinv = float_params[L.F_TOPO_INV_DX]
    y0 = float_params[L.F_Y_UM]
    w0 = float_params[L.F_HYST_W0]
    p_direct = float_params[L.F_PLANT_DIRECT]
    c_gain = float_params[L.F_CTRL_GAIN]
    inv_ref = 1.0 / ref_scale if ref_scale != 0.0 else 0.0
    dac_inv = 1.0 / dac_lsb if dac_lsb > 0.0 else 0.0
    adc_inv = 1.0 / adc_lsb if adc_lsb > 0.0 else 0.0
    defl_inv = 1.0 / defl_lsb if defl_lsb > 0.0 else 0.0

    fb = int_params[L.I_FB]
    dint = int_params[L.I_DELAY_INT]
    n_img = int_params[L.I_N_IMG]
    pixels = int_params[L.I_PIXELS]
    off_s = int_params[L.I_NOISE_OFF_S]
    off_d = int_params[L.I_NOISE_OFF_D]
    err_sensor = int_params[L.I_ERR_SENSOR]
    um_per_v = 1.0 / sens_gain if sens_gain != 0.0 else 0.0

    nyt = topo.shape[0]
    nxt = topo.shape[1]
    widx = int_params[L.I_WIDX]
    u_prev = fstate[L.FS_U_PREV]
    v_prev = fstate[L.FS_V_PREV]
    e_max = 0.0
    e_ss = 0.0
    n_drive = 0
    n_slew = 0
    n_adc = 0
    n_defl = 0
    use_delay = dint > 0 or dfrac > 0.0
    # a whole-sample delay of one (the twin's 10 µs at 100 kHz): the delayed drive is the
    # one written the sample before, kept in a register instead of read back from the
    # line (the same value: (1 − 0)·a + 0·b is a for the finite drives the DAC gives)
    delay_one = dint == 1 and dfrac == 0.0 and nbuf >= 2
    u_w = dbuf[widx - 1 if widx > 0 else nbuf - 1] if delay_one else 0.0
    cb_tot = p_direct
    for i in range(nps):
        cb_tot += psec[i, L.PSEC_CB]
    pre_c = np.empty(ncs)

    # imaging: y is constant over the imaged (forward) part
    iy = 0
    ty = 0.0
    pix = -1
    next_edge = 0
    if n_img > 0:
        for j in range(pixels):
            row[j] = 0.0
        iy, ty = _grid_cell(y0, ty0, tinv, nyt)

    # 1. true position at the segment start (carried over exactly from the last sample of
    # the previous segment, so that segmenting a run does not change a single bit)
    x = fstate[L.FS_X]

    for k in range(n):
        # part of the next output that does not depend on this sample's input
        x_next = 0.0
        for i in range(nps):
            x_next += psec[i, L.PSEC_CA1] * pst[i, 0] + psec[i, L.PSEC_CA2] * pst[i, 1]
        # 2. sensor
        xs = x * sens_gain
        if sens_sigma > 0.0:
            xs += sens_sigma * noise[(off_s + k) & mask]
        xs, clipped = _convert(xs, adc_lsb, adc_inv, adc_lo, adc_hi)
        n_adc += clipped
        # 3. deflection at the tip's actual position
        if k < n_img:
            ix, tx = _grid_cell(x, tx0, tinv, nxt)
            h = (1.0 - ty) * ((1.0 - tx) * topo[iy, ix] + tx * topo[iy, ix + 1]) + ty * (
                (1.0 - tx) * topo[iy + 1, ix] + tx * topo[iy + 1, ix + 1]
            )
            vz = defl_gain * h + defl_offset
            if defl_sigma > 0.0:
                vz += defl_sigma * noise[(off_d + k) & mask]
            vz, clipped = _convert(vz, defl_lsb, defl_inv, defl_lo, defl_hi)
            n_defl += clipped
            # pixel bin (k·pixels)//n_img without a division per sample
            while k >= next_edge:
                pix += 1
                next_edge = ((pix + 1) * n_img + pixels - 1) // pixels
            row[pix] += vz
        # error against the optimal trajectory (true position; the accumulators use the
        # sensor reading instead when err_sensor is set). The scanner's metrics are formed
        # after the loop (afmcore.pipeline.measure_line); these serve the raw engine.
        xr = x_ref[k]
        x_opt_k = xr * inv_ref
        e = x_opt_k - x
        out_x[k] = x
        out_e[k] = e
        out_s[k] = xs
        if err_sensor != 0:
            e = x_opt_k - xs * um_per_v
        ae = abs(e)
        if ae > e_max:
            e_max = ae
        e_ss += e * e
        # 4. feedback: section outputs split into a state part and the feedthrough
        u = u_ff[k]
        if fb != 0:
            for i in range(ncs):
                pre_c[i] = csec[i, L.SEC_C1] * cst[i, 0] + csec[i, L.SEC_C2] * cst[i, 1]
            sig = xr - xs
            for i in range(ncs):
                s1 = cst[i, 0]
                s2 = cst[i, 1]
                cst[i, 0] = (
                    csec[i, L.SEC_A11] * s1 + csec[i, L.SEC_A12] * s2 + csec[i, L.SEC_B1] * sig
                )
                cst[i, 1] = (
                    csec[i, L.SEC_A21] * s1 + csec[i, L.SEC_A22] * s2 + csec[i, L.SEC_B2] * sig
                )
                sig = pre_c[i] + csec[i, L.SEC_D] * sig
            u += c_gain * sig
        # 5. DAC, slew, rails
        if dac_lsb > 0.0:
            u = np.floor(u * dac_inv + 0.5) * dac_lsb
        du = u - u_prev
        if du > slew:
            u = u_prev + slew
            n_slew += 1
        elif du < -slew:
            u = u_prev - slew
            n_slew += 1
        if u > u_hi:
            u = u_hi
            n_drive += 1
        elif u < u_lo:
            u = u_lo
            n_drive += 1
        u_prev = u
        out_u[k] = u
        # 6. delay line
        if delay_one:
            dbuf[widx] = u
            ud = u_w
            u_w = u
            widx += 1
            if widx == nbuf:
                widx = 0
        elif use_delay:
            dbuf[widx] = u
            j0 = widx - dint
            if j0 < 0:
                j0 += nbuf
            j1 = j0 - 1
            if j1 < 0:
                j1 += nbuf
            ud = (1.0 - dfrac) * dbuf[j0] + dfrac * dbuf[j1]
            widx += 1
            if widx == nbuf:
                widx = 0
        else:
            ud = u
        # 7. hysteresis, creep, plant
        v = _actuate(ud, w0, h_r, h_w, h_y, c_a, c_b, c_z, psec, pst)
        x = x_next + cb_tot * v
        v_prev = v

    if n_img > 0:
        # mean per pixel bin: bin j holds samples k with (k·pixels)//n_img == j
        for j in range(pixels):
            k_lo = (j * n_img + pixels - 1) // pixels
            k_hi = ((j + 1) * n_img + pixels - 1) // pixels
            cnt = k_hi - k_lo
            if cnt > 0:
                row[j] /= cnt
    int_params[L.I_WIDX] = widx
    fstate[L.FS_U_PREV] = u_prev
    fstate[L.FS_V_PREV] = v_prev
    fstate[L.FS_X] = x
    int_params[L.I_CNT_DRIVE] += n_drive
    int_params[L.I_CNT_SLEW] += n_slew
    int_params[L.I_CNT_ADC] += n_adc
    int_params[L.I_CNT_DEFL] += n_defl
    acc[L.ACC_E_MAX] = e_max
    acc[L.ACC_E_SUMSQ] = e_ss
    return n
