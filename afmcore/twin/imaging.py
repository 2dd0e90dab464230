"""Constant-height contact-mode imaging (§2.1, §4.3.1): deflection, Eq. 13, distortion.

* The tip is a paraboloid of radius ``tip_radius_nm``; the surface it traces is the grey
  dilation of the topography (:meth:`CollagenSample.dilated`).
* In constant height the cantilever deflection follows the traced height at the tip's
  *actual* position: V_z = g_z·(h + setpoint) + noise, read by an ADC (the compiled loop
  does this per sample).
* The image is formed against the *desired* position (§2.1): pixel j of a row is the mean
  of the samples in the j-th equal-time bin of the forward half-line (the desired x runs
  linearly there), the row is the line's desired y.
* :func:`normalize_eq13` is Eq. 13, with mean and max taken jointly over a set of images
  (the paper normalises across all images of Figs. 5–6).
* :func:`ground_truth_image` images the same sample along the ideal path (x = x_d) with
  the same bins and no noise; :func:`distortion` compares an image to it by number.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from afmcore.trajectory import RasterScan
from afmcore.twin.amplifier import quantum
from afmcore.twin.sample import CollagenSample
from afmcore.validation import CheckedFields, check_int, check_nonnegative, check_positive, checked

__all__ = [
    "ImagingParams",
    "pixel_bins",
    "bin_row",
    "ground_truth_image",
    "normalize_eq13",
    "distortion",
]


@dataclass(frozen=True)
class ImagingParams(CheckedFields):
    """The imaging channel: a paraboloid tip of ``tip_radius_nm``; the deflection signal
    V_z = ``deflection_v_per_nm``·(h + ``setpoint_nm``) plus white noise of ``noise_nm`` rms
    (height-equivalent), read by an ADC of ``adc_bits`` over ±``adc_range_v``."""

    _check_prefix = "imaging"  # errors name the fields "imaging.<field>"

    tip_radius_nm: float = checked(10.0, check_nonnegative)
    deflection_v_per_nm: float = checked(0.02, check_positive)
    setpoint_nm: float = checked(5.0, check_nonnegative)
    noise_nm: float = checked(0.15, check_nonnegative)
    adc_bits: int = checked(16, check_int, 0, 32)
    adc_range_v: float = checked(10.0, check_positive)

    @property
    def adc_lsb_v(self) -> float:
        return quantum(self.adc_bits, self.adc_range_v)

    def deflection_v(self, h_nm) -> np.ndarray:
        """Noise-free deflection voltage for traced height ``h_nm``."""
        return self.deflection_v_per_nm * (np.asarray(h_nm, float) + self.setpoint_nm)

    def to_dict(self) -> dict:
        return asdict(self)


def pixel_bins(n_img: int, pixels: int) -> np.ndarray:
    """Pixel index of each of the ``n_img`` imaged samples (equal time bins)."""
    return (np.arange(n_img) * pixels) // n_img


def bin_row(values: np.ndarray, pixels: int) -> np.ndarray:
    """Mean of ``values`` per equal-time pixel bin (as the compiled loop bins)."""
    v = np.asarray(values, float)
    idx = pixel_bins(len(v), pixels)
    return np.bincount(idx, v, pixels) / np.bincount(idx, None, pixels)


def ground_truth_image(
    traced: CollagenSample, scan: RasterScan, imaging: ImagingParams
) -> np.ndarray:
    """The deflection image (V) an ideal scanner would record: x = x_d, no noise."""
    x_fwd = scan.x_line_um()[scan.forward_slice]
    idx = pixel_bins(len(x_fwd), scan.pixels)
    cnt = np.bincount(idx, None, scan.pixels)
    out = np.empty((scan.pixels, scan.pixels))
    for i, y in enumerate(scan.pixel_y_um()):
        v = imaging.deflection_v(traced.height_at(x_fwd, np.full_like(x_fwd, y)))
        out[i] = np.bincount(idx, v, scan.pixels) / cnt
    return out


def normalize_eq13(images, reference=None) -> list[np.ndarray]:
    """Eq. 13: V̂ = (V − mean V) / max |V|, mean and max over all ``images`` jointly (or
    over ``reference`` images when given)."""
    imgs = [np.asarray(im, float) for im in images]
    ref = imgs if reference is None else [np.asarray(r, float) for r in reference]
    finite = np.concatenate([r[np.isfinite(r)].ravel() for r in ref])
    if finite.size == 0:
        return [np.full_like(im, np.nan) for im in imgs]
    mean = float(finite.mean())
    peak = float(np.max(np.abs(finite)))
    peak = peak if peak > 0 else 1.0
    return [(im - mean) / peak for im in imgs]


def _row_shift_px(image: np.ndarray, truth: np.ndarray, max_shift: int) -> float:
    """Global x shift (pixels, + = image content displaced to +x) from the row-summed
    circular cross-correlation, refined by a parabola through the peak."""
    a = image - image.mean(axis=1, keepdims=True)
    b = truth - truth.mean(axis=1, keepdims=True)
    n = a.shape[1]
    m = 2 * n
    fa = np.fft.rfft(a, m, axis=1)
    fb = np.fft.rfft(b, m, axis=1)
    xc = np.fft.irfft((fa * np.conj(fb)).sum(axis=0), m)
    lags = np.arange(-max_shift, max_shift + 1)
    vals = xc[lags % m]
    i = int(np.argmax(vals))
    lag = float(lags[i])
    if 0 < i < len(vals) - 1:
        y0, y1, y2 = vals[i - 1], vals[i], vals[i + 1]
        den = y0 - 2 * y1 + y2
        if den != 0:
            lag += 0.5 * (y0 - y2) / den
    return lag


def distortion(image: np.ndarray, truth: np.ndarray, pixel_nm: float) -> dict:
    """Image vs ground truth at the same pixels (rows with NaN — not yet scanned — are
    ignored):

    * ``nrmse`` — RMS(image − truth) / RMS(truth − mean truth);
    * ``correlation`` — Pearson correlation coefficient;
    * ``shift_nm`` — global x displacement of the image content (cross-correlation);
    * ``rows`` — number of rows compared.
    """
    img = np.asarray(image, float)
    tru = np.asarray(truth, float)
    if img.shape != tru.shape:
        raise ValueError(f"image: shape {img.shape} differs from truth {tru.shape}")
    ok = np.all(np.isfinite(img), axis=1)
    if not ok.any():
        return {"nrmse": None, "correlation": None, "shift_nm": None, "rows": 0}
    a, b = img[ok], tru[ok]
    db = b - b.mean()
    denom = float(np.sqrt(np.mean(db**2)))
    nrmse = float(np.sqrt(np.mean((a - b) ** 2)) / denom) if denom > 0 else None
    da = a - a.mean()
    sa = float(np.sqrt(np.mean(da**2)))
    corr = float(np.mean(da * db) / (sa * denom)) if sa > 0 and denom > 0 else None
    shift = _row_shift_px(a, b, max(1, a.shape[1] // 8)) * pixel_nm
    return {"nrmse": nrmse, "correlation": corr, "shift_nm": float(shift), "rows": int(ok.sum())}
