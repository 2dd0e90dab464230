"""Unit conversions, in one place: Hz at every interface, rad/s only inside computations."""

from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def hz_to_rad_s(f_hz):
    """Frequency in Hz → angular frequency in rad/s."""
    return np.asarray(f_hz) * TWO_PI if np.ndim(f_hz) else float(f_hz) * TWO_PI


def rad_s_to_hz(w_rad_s):
    """Angular frequency in rad/s → frequency in Hz."""
    return np.asarray(w_rad_s) / TWO_PI if np.ndim(w_rad_s) else float(w_rad_s) / TWO_PI


def db(x):
    """20·log10(|x|), the paper's dB for amplitudes and gains."""
    return 20.0 * np.log10(np.abs(x))


def from_db(x_db):
    """Inverse of :func:`db`."""
    return 10.0 ** (np.asarray(x_db) / 20.0)
