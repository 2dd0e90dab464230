"""The per-sample closed loop of Fig. 3, compiled with numba (the state it runs on is
owned by :class:`afmcore.twin.engine.TwinEngine`).

One call of :func:`run_loop` simulates a segment (usually one raster line) sample by
sample; all state (plant, controller, play operators, creep, delay line, last drive) lives
in arrays that persist across calls, so consecutive segments are one continuous run.
Per sample k, at t_k = k/f_s:

1. true position x[k] = Σ C_i·ξ_i (µm; the true scanner as a parallel bank of exactly
   ZOH-discretized 2-state sections);
2. sensor x̂[k] = g_s·x[k] + σ_s·n[k], ADC-quantized and clipped (counted);
3. cantilever deflection on the imaged part of the line: the tip-dilated topography at
   the *actual* (x[k], y[k]), V_z = g_z·(h + setpoint) + σ_z·n[k], quantized/clipped and
   averaged into the row's pixel bins (equal time bins of the forward half);
4. feedback (modes "fb", "inv"): e = 0.053·x_opt[k] − x̂[k] through the cascade of
   Tustin-discretized sections of C₀·D, times K_C;
5. drive u = u_ff[k] + u_fb → DAC quantization → slew limit → rails (each counted);
6. delay line (integer + linear-interpolated fractional samples);
7. Prandtl–Ishlinskii hysteresis, creep elements, then the plant sections advance.

Parameters, coefficients and states travel in a few packed vectors (see
:data:`I_LAYOUT`) to keep the per-line call cheap. ``nogil=True`` lets a server thread run it without holding the GIL.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["run_loop", "P_NAMES", "I_NAMES", "I_LAYOUT", "P_INDEX", "I_INDEX", "N_INTS"]

P_NAMES = (
    "ref_scale",  # x̂_ref = ref_scale · x_opt
    "u_lo",
    "u_hi",
    "slew_per_sample",  # V per sample (inf: off)
    "dac_lsb",
    "sens_gain",  # V per µm of the true sensor
    "sens_sigma",  # V rms
    "adc_lsb",
    "adc_lo",
    "adc_hi",
    "defl_gain",  # V per nm
    "defl_offset",  # V (setpoint deflection)
    "defl_sigma",  # V rms
    "defl_lsb",
    "defl_lo",
    "defl_hi",
    "delay_frac",
    "topo_x0",
    "topo_y0",
    "topo_inv_dx",
    "y_um",  # y of the imaged part of the segment
    "hyst_w0",
    "plant_direct",  # feedthrough of a biproper plant (applied one sample late)
    "ctrl_gain",  # K_C × section normalisations
)
#: Integer parameters: feedback on/off, integer delay (samples), samples imaged from the
#: segment start (0: none), pixels per row, offsets of the sensor / deflection noise in
#: the noise table, and whether the error accumulators use the sensor reading (1) or the
#: true position (0).
I_NAMES = ("fb", "delay_int", "n_img", "pixels", "noise_off_s", "noise_off_d", "err_sensor")
P_INDEX = {name: i for i, name in enumerate(P_NAMES)}
I_INDEX = {name: i for i, name in enumerate(I_NAMES)}


#: Integer-vector layout beyond the parameters above: section/operator counts, offsets of
#: each coefficient block in ``co`` and each state block in ``st``, the delay line's write
#: index and the four saturation counters (mutated by the loop).
I_LAYOUT = (
    "nps", "ncs", "nh", "ncr", "nbuf",
    "o_psec", "o_csec", "o_hr", "o_hw", "o_ca", "o_cb",
    "o_pst", "o_cst", "o_hy", "o_cz", "o_dbuf", "o_fstate", "o_acc",
    "widx", "cnt_drive", "cnt_slew", "cnt_adc", "cnt_defl",
)  # fmt: skip
I_INDEX.update({name: len(I_NAMES) + i for i, name in enumerate(I_LAYOUT)})
N_INTS = len(I_NAMES) + len(I_LAYOUT)
PSEC_COLS = 12
CSEC_COLS = 9


@njit(cache=True, nogil=True)
def run_loop(x_opt, u_ff, pf, pi, co, st, noise, topo, out, row):  # pragma: no cover
    """Simulate ``len(x_opt)`` samples (see the module docstring).

    Packed arguments keep the call cheap: ``pf`` float parameters (``P_NAMES``), ``pi``
    integer parameters, layout, delay index and counters (``I_NAMES`` + ``I_LAYOUT``),
    ``co`` all coefficients, ``st`` all states, ``out`` a (4, n) block receiving x (µm),
    x_opt − x (µm), the drive (V) and the sensor reading (V); ``row`` the pixel row."""
    b = 7
    nps = pi[b]
    ncs = pi[b + 1]
    nh = pi[b + 2]
    ncr = pi[b + 3]
    nbuf = pi[b + 4]
    psec = co[pi[b + 5] : pi[b + 5] + nps * 12].reshape((nps, 12))
    csec = co[pi[b + 6] : pi[b + 6] + ncs * 9].reshape((ncs, 9))
    h_r = co[pi[b + 7] : pi[b + 7] + nh]
    h_w = co[pi[b + 8] : pi[b + 8] + nh]
    c_a = co[pi[b + 9] : pi[b + 9] + ncr]
    c_b = co[pi[b + 10] : pi[b + 10] + ncr]
    pst = st[pi[b + 11] : pi[b + 11] + nps * 2].reshape((nps, 2))
    cst = st[pi[b + 12] : pi[b + 12] + ncs * 2].reshape((ncs, 2))
    h_y = st[pi[b + 13] : pi[b + 13] + nh]
    c_z = st[pi[b + 14] : pi[b + 14] + ncr]
    dbuf = st[pi[b + 15] : pi[b + 15] + nbuf]
    fstate = st[pi[b + 16] : pi[b + 16] + 3]
    acc = st[pi[b + 17] : pi[b + 17] + 2]
    istate = pi[b + 18 : b + 19]
    counts = pi[b + 19 : b + 23]
    return _loop_core(
        x_opt,
        u_ff,
        pf,
        pi,
        noise,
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
        istate,
        fstate,
        topo,
        out[0],
        out[1],
        out[2],
        out[3],
        row,
        counts,
        acc,
    )


@njit(cache=True, nogil=True, fastmath=True)
def _loop_core(  # pragma: no cover - compiled
    x_opt,
    u_ff,
    pf,
    pi,
    noise,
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
    istate,
    fstate,
    topo,
    out_x,
    out_e,
    out_u,
    out_s,
    row,
    counts,
    acc,
):
    """Simulate ``len(x_opt)`` samples; see the module docstring for the per-sample order.

    ``psec`` is the plant's parallel bank, rows (a11, a12, a21, a22, b1, b2, c1, c2, d,
    ca1, ca2, cb) with (ca1, ca2) = C·A and cb = C·B of the section (so the next output
    is C·A·ξ + C·B·v: one multiply-add once v is known); ``csec`` the controller's cascade
    bank, rows (a11, a12, a21, a22, b1, b2, c1, c2, d). ``pst``/``cst`` are their (n, 2)
    states. Mutated in place: ``pst``, ``cst``, ``h_y`` (play operators), ``c_z`` (creep),
    ``dbuf``/``istate[0]`` (delay line, write index), ``fstate`` = [last drive, last plant
    input, current true position]. Outputs: ``out_x`` (µm), ``out_e`` = x_opt − x (µm), ``out_u`` (V), ``out_s``
    (sensor reading, V), ``row`` (pixel means, V), ``counts`` (+= saturations), ``acc`` =
    [max |e|, Σ e²] of the true or (``err_sensor``) the sensor-measured error.
    """
    n = x_opt.shape[0]
    nps = psec.shape[0]
    ncs = csec.shape[0]
    nh = h_r.shape[0]
    ncr = c_a.shape[0]
    nbuf = dbuf.shape[0]
    mask = noise.shape[0] - 1

    ref_scale = pf[0]
    u_lo = pf[1]
    u_hi = pf[2]
    slew = pf[3]
    dac_lsb = pf[4]
    sens_gain = pf[5]
    sens_sigma = pf[6]
    adc_lsb = pf[7]
    adc_lo = pf[8]
    adc_hi = pf[9]
    defl_gain = pf[10]
    defl_offset = pf[11]
    defl_sigma = pf[12]
    defl_lsb = pf[13]
    defl_lo = pf[14]
    defl_hi = pf[15]
    dfrac = pf[16]
    tx0 = pf[17]
    ty0 = pf[18]
    tinv = pf[19]
    y0 = pf[20]
    w0 = pf[21]
    p_direct = pf[22]
    c_gain = pf[23]
    dac_inv = 1.0 / dac_lsb if dac_lsb > 0.0 else 0.0
    adc_inv = 1.0 / adc_lsb if adc_lsb > 0.0 else 0.0
    defl_inv = 1.0 / defl_lsb if defl_lsb > 0.0 else 0.0

    fb = pi[0]
    dint = pi[1]
    n_img = pi[2]
    pixels = pi[3]
    off_s = pi[4]
    off_d = pi[5]
    err_sensor = pi[6]
    um_per_v = 1.0 / sens_gain if sens_gain != 0.0 else 0.0

    nyt = topo.shape[0]
    nxt = topo.shape[1]
    widx = istate[0]
    u_prev = fstate[0]
    v_prev = fstate[1]
    e_max = 0.0
    e_ss = 0.0
    n_drive = 0
    n_slew = 0
    n_adc = 0
    n_defl = 0
    use_delay = dint > 0 or dfrac > 0.0
    cb_tot = p_direct
    for i in range(nps):
        cb_tot += psec[i, 11]
    pre_c = np.empty(ncs)

    # imaging: y is constant over the imaged (forward) part
    iy = 0
    ty = 0.0
    pix = -1
    next_edge = 0
    if n_img > 0:
        for j in range(pixels):
            row[j] = 0.0
        fy = (y0 - ty0) * tinv
        if fy < 0.0:
            fy = 0.0
        if fy > nyt - 1.000001:
            fy = nyt - 1.000001
        iy = int(fy)
        ty = fy - iy

    # 1. true position at the segment start (carried over exactly from the last sample of
    # the previous segment, so that segmenting a run does not change a single bit)
    x = fstate[2]

    for k in range(n):
        # part of the next output that does not depend on this sample's input
        x_next = 0.0
        for i in range(nps):
            x_next += psec[i, 9] * pst[i, 0] + psec[i, 10] * pst[i, 1]
        # 2. sensor
        xs = x * sens_gain
        if sens_sigma > 0.0:
            xs += sens_sigma * noise[(off_s + k) & mask]
        if adc_lsb > 0.0:
            xs = np.floor(xs * adc_inv + 0.5) * adc_lsb
        if xs > adc_hi:
            xs = adc_hi
            n_adc += 1
        elif xs < adc_lo:
            xs = adc_lo
            n_adc += 1
        # 3. deflection at the tip's actual position
        if k < n_img:
            fx = (x - tx0) * tinv
            if fx < 0.0:
                fx = 0.0
            if fx > nxt - 1.000001:
                fx = nxt - 1.000001
            ix = int(fx)
            tx = fx - ix
            h = (1.0 - ty) * ((1.0 - tx) * topo[iy, ix] + tx * topo[iy, ix + 1]) + ty * (
                (1.0 - tx) * topo[iy + 1, ix] + tx * topo[iy + 1, ix + 1]
            )
            vz = defl_gain * h + defl_offset
            if defl_sigma > 0.0:
                vz += defl_sigma * noise[(off_d + k) & mask]
            if defl_lsb > 0.0:
                vz = np.floor(vz * defl_inv + 0.5) * defl_lsb
            if vz > defl_hi:
                vz = defl_hi
                n_defl += 1
            elif vz < defl_lo:
                vz = defl_lo
                n_defl += 1
            # pixel bin (k·pixels)//n_img without a division per sample
            while k >= next_edge:
                pix += 1
                next_edge = ((pix + 1) * n_img + pixels - 1) // pixels
            row[pix] += vz
        # error against the optimal trajectory (true position; the accumulators use the
        # sensor reading instead when err_sensor is set)
        e = x_opt[k] - x
        out_x[k] = x
        out_e[k] = e
        out_s[k] = xs
        if err_sensor != 0:
            e = x_opt[k] - xs * um_per_v
        ae = abs(e)
        if ae > e_max:
            e_max = ae
        e_ss += e * e
        # 4. feedback: section outputs split into a state part and the feedthrough
        u = u_ff[k]
        if fb != 0:
            for i in range(ncs):
                pre_c[i] = csec[i, 6] * cst[i, 0] + csec[i, 7] * cst[i, 1]
            sig = ref_scale * x_opt[k] - xs
            for i in range(ncs):
                s1 = cst[i, 0]
                s2 = cst[i, 1]
                cst[i, 0] = csec[i, 0] * s1 + csec[i, 1] * s2 + csec[i, 4] * sig
                cst[i, 1] = csec[i, 2] * s1 + csec[i, 3] * s2 + csec[i, 5] * sig
                sig = pre_c[i] + csec[i, 8] * sig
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
        if use_delay:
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
        vh = w0 * ud
        for i in range(nh):
            yi = min(max(h_y[i], ud - h_r[i]), ud + h_r[i])
            h_y[i] = yi
            vh += h_w[i] * yi
        v = vh
        for j in range(ncr):
            v += c_z[j]
            c_z[j] = c_a[j] * c_z[j] + c_b[j] * vh
        for i in range(nps):
            s1 = pst[i, 0]
            s2 = pst[i, 1]
            pst[i, 0] = psec[i, 0] * s1 + psec[i, 1] * s2 + psec[i, 4] * v
            pst[i, 1] = psec[i, 2] * s1 + psec[i, 3] * s2 + psec[i, 5] * v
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
    istate[0] = widx
    fstate[0] = u_prev
    fstate[1] = v_prev
    fstate[2] = x
    counts[0] += n_drive
    counts[1] += n_slew
    counts[2] += n_adc
    counts[3] += n_defl
    acc[0] = e_max
    acc[1] = e_ss
    return n
