"""A collagen-like (type I fibril) topography, seeded and reproducible.

Each fibril is a gently curved band (a circular arc of radius 2–20 µm, random sign):

* width W log-uniform in 50–300 nm, height H = W·(0.15…0.35) clipped to 8–90 nm (dried
  fibrils on glass are flattened: tens of nm high), length 0.8–4 µm with tapered ends;
* a semi-elliptical cross-section H·√(1 − (2d/W)²);
* the 67 nm D-banding: a smoothed square wave along the fibril axis, the gap zones lower
  by 8 % of H (1.5–6 nm), fading towards the fibril edges;
* orientations spread around a dominant direction (``orientation_deg``; ``None`` for
  uniform), positions uniform; where fibrils cross, the later one drapes over the earlier
  (its height adds 70 % of what lies below).

A smooth substrate roughness (0.4 nm rms, 25 nm correlation) lies under everything.
The grid covers the scan area plus a margin on every side (``margin_frac`` of the scan
size), so that a tip that overshoots still sees a surface; outside the grid the edge
value holds. Heights are in nm, positions in µm, the grid is ``height_nm[iy, ix]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numba import njit

from afmcore.twin.provenance import ParameterProvenance as _P
from afmcore.validation import CheckedFields, check_positive, check_range, checked

__all__ = ["CollagenParams", "CollagenSample", "generate_collagen", "dilate_paraboloid"]


@dataclass(frozen=True)
class CollagenParams(CheckedFields):
    _check_prefix = "sample"  # errors name the fields "sample.<field>"

    density_per_um2: float = checked(1.5, check_range, 0.0, 100.0)
    width_nm: tuple[float, float] = (50.0, 300.0)
    aspect: tuple[float, float] = (0.15, 0.35)
    height_nm: tuple[float, float] = (8.0, 90.0)
    length_um: tuple[float, float] = (0.8, 4.0)
    curvature_radius_um: tuple[float, float] = (2.0, 20.0)
    orientation_deg: float | None = 30.0
    orientation_spread_deg: float = 40.0
    d_period_nm: float = checked(67.0, check_positive)
    d_band_depth_frac: float = 0.08
    d_band_depth_nm: tuple[float, float] = (1.5, 6.0)
    drape: float = 0.7
    substrate_rms_nm: float = 0.4
    substrate_corr_nm: float = 25.0
    grid_spacing_nm: float = checked(3.0, check_positive)
    margin_frac: float = checked(0.35, check_range, 0.0, 5.0)
    max_grid: int = 2048
    max_fibrils: int = 3000

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in (
            "width_nm",
            "aspect",
            "height_nm",
            "length_um",
            "curvature_radius_um",
            "d_band_depth_nm",
        ):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise ValueError(f"sample.{name}: need 0 < low <= high, got {(lo, hi)}")
            object.__setattr__(self, name, (float(lo), float(hi)))

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


_FIB = "typical dimensions of collagen type I fibrils imaged by AFM (an illustrative sample)"
#: Where each :class:`CollagenParams` default comes from (:mod:`afmcore.twin.provenance`).
PROVENANCE = (
    _P("density_per_um2", "1/µm²", "choice", "Fibril count per area: " + _FIB + "."),
    _P("width_nm", "nm", "physical", "Fibril widths: " + _FIB + "."),
    _P("aspect", "", "physical", "Height/width of a fibril lying on a substrate: " + _FIB + "."),
    _P("height_nm", "nm", "physical", "Fibril heights: " + _FIB + "."),
    _P("length_um", "µm", "choice", "Fibril lengths within the scan area."),
    _P("curvature_radius_um", "µm", "choice", "Fibril path curvature."),
    _P("orientation_deg", "deg", "choice", "Mean fibril orientation."),
    _P("orientation_spread_deg", "deg", "choice", "Spread of fibril orientations."),
    _P("d_period_nm", "nm", "physical", "The collagen D-band period, 67 nm."),
    _P("d_band_depth_frac", "", "physical", "D-band corrugation relative to fibril height."),
    _P("d_band_depth_nm", "nm", "physical", "D-band corrugation depth range."),
    _P("drape", "", "choice", "How much a fibril drapes over those beneath it."),
    _P(
        "substrate_rms_nm", "nm", "physical", "Substrate roughness of a flat support (mica, glass)."
    ),
    _P("substrate_corr_nm", "nm", "choice", "Substrate roughness correlation length."),
    _P("grid_spacing_nm", "nm", "choice", "Height-map grid step (numerical)."),
    _P("margin_frac", "", "choice", "Sample area beyond the scan, for overshoot (numerical)."),
    _P("max_grid", "", "choice", "Height-map size limit (numerical)."),
    _P("max_fibrils", "", "choice", "Fibril count limit (numerical)."),
)


@dataclass
class CollagenSample:
    """Height map ``height_nm[iy, ix]`` at x = x0 + ix·dx, y = y0 + iy·dx (µm)."""

    height_nm: np.ndarray
    x0_um: float
    y0_um: float
    dx_um: float
    scan_size_um: float
    fibrils: list[dict] = field(default_factory=list)
    tip_radius_nm: float = 0.0
    _dilated: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height_nm.shape

    @property
    def extent_um(self) -> tuple[float, float, float, float]:
        ny, nx = self.height_nm.shape
        return (
            self.x0_um,
            self.x0_um + (nx - 1) * self.dx_um,
            self.y0_um,
            self.y0_um + (ny - 1) * self.dx_um,
        )

    def height_at(self, x_um, y_um) -> np.ndarray:
        """Bilinear interpolation (edge values outside the grid), vectorised."""
        h = self.height_nm
        ny, nx = h.shape
        fx = np.clip((np.asarray(x_um, float) - self.x0_um) / self.dx_um, 0, nx - 1.000001)
        fy = np.clip((np.asarray(y_um, float) - self.y0_um) / self.dx_um, 0, ny - 1.000001)
        ix = fx.astype(np.int64)
        iy = fy.astype(np.int64)
        tx = fx - ix
        ty = fy - iy
        return (1 - ty) * ((1 - tx) * h[iy, ix] + tx * h[iy, ix + 1]) + ty * (
            (1 - tx) * h[iy + 1, ix] + tx * h[iy + 1, ix + 1]
        )

    def dilated(self, tip_radius_nm: float) -> CollagenSample:
        """The surface a paraboloid tip of ``tip_radius_nm`` traces (see
        :func:`dilate_paraboloid`)."""
        if tip_radius_nm <= 0:
            return self
        h = dilate_paraboloid(self.height_nm, tip_radius_nm, self.dx_um * 1e3)
        return CollagenSample(
            h, self.x0_um, self.y0_um, self.dx_um, self.scan_size_um, self.fibrils, tip_radius_nm
        )


def dilate_paraboloid(h_nm: np.ndarray, radius_nm: float, spacing_nm: float) -> np.ndarray:
    """Grey dilation of ``h`` by a paraboloid tip t(r) = r²/(2R): the apparent height is
    max over q of h(q) − |p − q|²/(2R). A paraboloid is separable (r² = Δx² + Δy²), so the
    dilation is two exact 1-D passes; the window stops where t exceeds the height range."""
    out = np.asarray(h_nm, float)
    rng_nm = float(out.max() - out.min())
    half = int(np.floor(np.sqrt(2 * radius_nm * max(rng_nm, 1e-9)) / spacing_nm))
    if half < 1:
        return out.copy()
    for axis in (0, 1):
        src = out
        res = src.copy()
        n = src.shape[axis]
        for j in range(1, min(half, n - 1) + 1):
            pen = (j * spacing_nm) ** 2 / (2 * radius_nm)
            if axis == 0:
                np.maximum(res[j:, :], src[:-j, :] - pen, out=res[j:, :])
                np.maximum(res[:-j, :], src[j:, :] - pen, out=res[:-j, :])
            else:
                np.maximum(res[:, j:], src[:, :-j] - pen, out=res[:, j:])
                np.maximum(res[:, :-j], src[:, j:] - pen, out=res[:, :-j])
        out = res
    return out


def _substrate(shape, spacing_nm: float, rms_nm: float, corr_nm: float, rng) -> np.ndarray:
    """Gaussian-correlated roughness (periodic, via FFT) with ``rms_nm`` rms."""
    if rms_nm <= 0:
        return np.zeros(shape)
    z = rng.standard_normal(shape)
    ky = np.fft.fftfreq(shape[0], spacing_nm)[:, None]
    kx = np.fft.rfftfreq(shape[1], spacing_nm)[None, :]
    sig = corr_nm / 2
    filt = np.exp(-2 * (np.pi * sig) ** 2 * (kx**2 + ky**2))
    z = np.fft.irfft2(np.fft.rfft2(z) * filt, s=shape)
    s = z.std()
    return z * (rms_nm / s) if s > 0 else z


@njit(cache=True, nogil=True)
def _draw_fibril_nb(
    h, x0, spacing_um, mx, my, theta, radius, w, hgt, length, phase, depth, d_period_um, drape
):  # pragma: no cover - compiled
    """Add one arc-shaped fibril to ``h`` in place, chunk by chunk along its axis so that
    each chunk's bounding box stays small; a grid point belongs to exactly one chunk (by
    its arc coordinate), so the draping rule is applied once per point."""
    n = h.shape[0]
    tx = np.cos(theta)
    ty = np.sin(theta)
    cx = mx - radius * ty
    cy = my + radius * tx
    rad = abs(radius)
    ux = (mx - cx) / rad
    uy = (my - cy) / rad
    chunk = max(0.1, 2.0 * w, 8.0 * spacing_um)
    n_chunks = max(1, int(np.ceil(length / chunk)))
    taper_len = min(w, length / 4.0)
    half = length / 2.0
    for c in range(n_chunks):
        sa = -half + length * c / n_chunks
        sb = -half + length * (c + 1) / n_chunks
        ang = 0.5 * (sa + sb) / rad
        ca = np.cos(ang)
        sn = np.sin(ang)
        qx = cx + rad * (ux * ca - uy * sn)
        qy = cy + rad * (ux * sn + uy * ca)
        reach = 0.5 * (sb - sa) + w
        i0 = max(0, int(np.floor((qx - reach - x0) / spacing_um)))
        i1 = min(n, int(np.ceil((qx + reach - x0) / spacing_um)) + 1)
        j0 = max(0, int(np.floor((qy - reach - x0) / spacing_um)))
        j1 = min(n, int(np.ceil((qy + reach - x0) / spacing_um)) + 1)
        for j in range(j0, j1):
            vy = x0 + j * spacing_um - cy
            for i in range(i0, i1):
                vx = x0 + i * spacing_um - cx
                d = np.sqrt(vx * vx + vy * vy) - rad
                q = 1.0 - (2.0 * d / w) ** 2
                if q <= 0.0:
                    continue
                s = rad * np.arctan2(ux * vy - uy * vx, ux * vx + uy * vy)
                if s < sa or s >= sb:
                    continue
                prof = np.sqrt(q)
                tt = (half - abs(s)) / taper_len
                tt = min(max(tt, 0.0), 1.0)
                taper = tt * tt * (3.0 - 2.0 * tt)
                band = 0.5 * (1.0 - np.tanh(3.0 * np.cos(2.0 * np.pi * s / d_period_um + phase)))
                hf = (hgt * prof - depth * band * np.sqrt(prof)) * taper
                if hf > 0.0:
                    old = h[j, i]
                    new = hf + drape * old
                    if new > old:
                        h[j, i] = new


def generate_collagen(
    scan_size_um: float = 2.4,
    rng: np.random.Generator | None = None,
    params: CollagenParams | None = None,
) -> CollagenSample:
    """A collagen-like sample covering a ``scan_size_um`` square scan (plus margin).

    ``rng`` is a seeded :class:`numpy.random.Generator`; the same seed gives the same
    sample bit for bit."""
    size = check_positive(scan_size_um, "scan_size_um")
    p = params or CollagenParams()
    rng = rng if rng is not None else np.random.default_rng(0)
    dom = size * (1 + 2 * p.margin_frac)
    spacing_um = max(p.grid_spacing_nm * 1e-3, dom / (p.max_grid - 1))
    n = int(np.ceil(dom / spacing_um)) + 1
    x0 = -dom / 2
    h = np.zeros((n, n))
    n_fib = min(int(rng.poisson(p.density_per_um2 * dom * dom)), p.max_fibrils)
    fibrils = []
    for _ in range(n_fib):
        w_nm = float(np.exp(rng.uniform(np.log(p.width_nm[0]), np.log(p.width_nm[1]))))
        hgt = float(np.clip(w_nm * rng.uniform(*p.aspect), *p.height_nm))
        length = float(rng.uniform(*p.length_um))
        mx, my = rng.uniform(x0, -x0, size=2)
        if p.orientation_deg is None:
            theta = rng.uniform(0, np.pi)
        else:
            theta = np.radians(p.orientation_deg + p.orientation_spread_deg * rng.standard_normal())
        radius = float(rng.uniform(*p.curvature_radius_um)) * (1 if rng.random() < 0.5 else -1)
        phase = float(rng.uniform(0, 2 * np.pi))
        depth = float(np.clip(p.d_band_depth_frac * hgt, *p.d_band_depth_nm))
        fibrils.append(
            {
                "center_um": [float(mx), float(my)],
                "angle_deg": float(np.degrees(theta) % 180),
                "width_nm": w_nm,
                "height_nm": hgt,
                "length_um": length,
                "curvature_radius_um": radius,
                "d_band_depth_nm": depth,
            }
        )
        _draw_fibril_nb(
            h,
            x0,
            spacing_um,
            mx,
            my,
            theta,
            radius,
            w_nm * 1e-3,
            hgt,
            length,
            phase,
            depth,
            p.d_period_nm * 1e-3,
            p.drape,
        )
    h += _substrate(h.shape, spacing_um * 1e3, p.substrate_rms_nm, p.substrate_corr_nm, rng)
    return CollagenSample(h, x0, x0, spacing_um, size, fibrils)
