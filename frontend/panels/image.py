"""Image: the live frame building line by line (2-D, colour-mapped, µm scale bar), the 3-D
height surface in the scene, and a side-by-side comparison of two stored runs.

Before the first line arrives, both views show the last stored frame (``GET /image``) or,
on a fresh server, a preview of the sample the scan will image (``GET /image?source=sample``).
Heights are in nm where the scanner's deflection sensitivity is known (``GET /image/meta``:
h = V / deflection_v_per_nm − setpoint_nm), else the deflection in V; the colour bars are
labelled with the range of the data shown (the same one colours the 3-D surface)."""

from __future__ import annotations

import io
import time

import numpy as np

from afmcore.colormap import COLORMAPS, value_range
from frontend import fmt
from frontend.client import ApiError
from frontend.client_extra import export_frame, find_runs, get_image, image_meta, runs_page
from frontend.glb import unlit_mesh_glb
from frontend.panels.base import Panel, client_id
from frontend.render import (
    ZScale,
    colorbar_image,
    normalize_deflection,
    render_frame,
    side_by_side,
    z_scale,
)
from frontend.surface import surface_geometry

IMAGE_HZ = 5.0  # live image refresh cap (JPEG: small and quick to decode)
#: 3-D surface refresh period while scanning. Each refresh makes the browser render the
#: scene for a moment (tens of ms per frame with software WebGL), so it is slow on purpose;
#: the 2-D image and the traces carry the live view.
SURFACE_PERIOD_S = 4.0
#: while the user tunes (K_C moving), the surface waits, at most this long
SURFACE_MAX_DEFER_S = 12.0
SCENE_SIDE = 2.0  # the surface spans this many scene units
#: vertices per side of the 3-D surface (block-averaged). Software WebGL's frame time grows
#: with the triangles: 64 per side made a frame 208 ms (median, load ≈ 9), 32 per side
#: 78 ms, no surface 48 ms (bench/ui_profile.py); 32 cells across a 332 px wide 3-D view
#: (1400 px window) are ~8 px each, the 2-D image keeps every pixel.
SURFACE_SIDE = 32
COMPARE_PAGE = 50  # runs listed per page in the comparison's dropdowns (GET /runs limit)
Z_PHYSICAL = "height (nm) / deflection (V)"
Z_EQ13 = "V̂_z, normalised (Eq. 13)"


FIND_LIMIT = 50  # runs a search lists at most (GET /runs?q=…&limit=)


def run_summary(run: dict) -> dict:
    """The run's ``summary`` (GET /runs): mode, rate, size and the frame's worst-line and
    median e_max; from the raw record where a server gives none."""
    if isinstance(run.get("summary"), dict):
        return run["summary"]
    c, s, m = (run.get(k) or {} for k in ("controller", "scan", "metrics"))
    return {
        "mode": c.get("mode"),
        "scan_rate_hz": s.get("scan_rate_hz"),
        "scan_size_um": s.get("scan_size_um"),
        "e_max_worst_pct": m.get("frame_e_max_pct"),
        "e_max_median_pct": m.get("frame_e_max_median_pct"),
    }


def run_label(run: dict) -> str:
    """``#id · “name” · mode · rate · size · e_max worst … · median …``: the frame's worst
    line and median line (Eq. 14), never the last line's alone."""
    s = run_summary(run)
    name = f" · “{run['name']}”" if run.get("name") else ""
    return (
        f"#{run.get('id')}{name} · {s.get('mode') or '?'} · "
        f"{fmt.num(s.get('scan_rate_hz'), 'g')} Hz · {fmt.num(s.get('scan_size_um'), 'g')} µm · "
        f"e_max worst {fmt.pct(s.get('e_max_worst_pct'))} · "
        f"median {fmt.pct(s.get('e_max_median_pct'))}"
    )


def label_run_id(label) -> int | None:
    """The run id a :func:`run_label` starts with (``#12 · …`` → 12), or None."""
    head = str(label or "").split(" ", 1)[0]
    if not head.startswith("#"):
        return None
    try:
        return int(head[1:])
    except ValueError:
        return None


def find_note_html(q: str, page: dict | None, error: str | None = None) -> str:
    """What a search found: the matches (ids in ``data-ids``), or why it found nothing."""
    if error is not None:
        return (
            f"<div id='afm-run-find' data-ids='' data-matched='0' data-error='1'>"
            f"<b>Search “{fmt.esc(q)}” refused:</b> {fmt.esc(error)}</div>"
        )
    runs = (page or {}).get("runs") or []
    matched = int((page or {}).get("matched") or 0)
    ids = ",".join(str(r.get("id")) for r in runs)
    if not runs:
        text = f"No run matches “{fmt.esc(q)}”."
    else:
        more = f" (the newest {len(runs)} listed)" if matched > len(runs) else ""
        text = (
            f"<b>{matched} run{'s' if matched != 1 else ''}</b> "
            f"match{'es' if matched == 1 else ''} “{fmt.esc(q)}”{more}; "
            f"Run A shows <b>{fmt.esc(run_label(runs[0]))}</b>."
        )
    return f"<div id='afm-run-find' data-ids='{ids}' data-matched='{matched}'>{text}</div>"


def image_similarity(a: np.ndarray, b: np.ndarray) -> dict:
    """RMS difference and correlation of two normalised images (same shape), and the mean
    x-shift of b against a from row cross-correlation (pixels)."""
    if a.shape != b.shape:
        return {}
    good = np.isfinite(a) & np.isfinite(b)
    if good.sum() < 4:
        return {}
    da, db = a[good], b[good]
    rms = float(np.sqrt(np.mean((db - da) ** 2)))
    corr = float(np.corrcoef(da, db)[0, 1]) if da.std() > 0 and db.std() > 0 else float("nan")
    aa = np.nan_to_num(a - np.nanmean(a, axis=1, keepdims=True))
    bb = np.nan_to_num(b - np.nanmean(b, axis=1, keepdims=True))
    xc = np.fft.irfft(np.fft.rfft(bb, axis=1) * np.conj(np.fft.rfft(aa, axis=1)), axis=1).sum(0)
    k = int(np.argmax(xc))
    n = a.shape[1]
    shift = k if k <= n // 2 else k - n
    return {"rms_diff": rms, "corr": corr, "shift_px": shift}


def composite(snap: dict) -> tuple[np.ndarray, int | None]:
    """The frame in progress over the previous one (same geometry): rows from the returned
    index on are the previous frame's, as on an AFM's own display. (image, stale_from)."""
    img = snap["image"]
    done = snap["lines_done"]
    prev = snap.get("previous")
    if prev is None or prev.shape != img.shape or done >= img.shape[0]:
        return img, None
    out = img.copy()
    out[done:] = prev[done:]
    return out, done


class ImagePanel(Panel):
    title = "Image"
    tick_when_hidden = True  # the 3-D surface is in the scene, in view whatever the section

    def __init__(self, app) -> None:
        super().__init__(app)
        self._drawn_version = -1
        self._last_image = 0.0
        self._last_surface = 0.0
        self._surface_version = -1
        self._runs: list[dict] = []  # what both lists show: found, the newest page, older
        self._found: list[dict] = []  # the runs the last search found (listed first)
        self._newest: list[dict] = []  # the newest page of runs (GET /runs)
        self._older: list[dict] = []  # runs beyond the newest page, listed on demand
        self._next_before: int | None = None  # GET /runs cursor of the next older page
        self._total: int | None = None  # runs stored (GET /runs total)
        self._runs_refresh = self.coalesced(self.refresh_runs, "image-runs")
        self._surface = None
        self._cbar_key: tuple | None = None  # what the colour bar in the scene shows
        self.scale = ZScale()  # from GET /image/meta at start-up
        self._scale_backend: str | None = None  # the scanner backend that scale is of
        self.still: dict | None = None  # the last stored frame or the sample preview
        self._still_drawn = False

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "The topography against the desired x, y position: height in nm where the "
            "scanner's deflection sensitivity is known (else deflection in V), or the "
            "normalised V̂_z = (V_z − V̄_z)/max|V_z| of Eq. 13. Distortion shows as fibrils "
            "twisted and stretched along x (Fig. 5)."
        )
        blank = render_frame(np.full((8, 8), np.nan), 2.4, title="waiting for scan lines")
        self.live_img = gui.add_image(blank, label="Live image", format="jpeg", jpeg_quality=90)
        self.caption = gui.add_markdown("No frame yet: start a scan in the *Scan* section.")
        self.zmode = gui.add_dropdown(
            "z-scale",
            (Z_PHYSICAL, Z_EQ13),
            initial_value=Z_PHYSICAL,
            hint="Height in nm (deflection / the scanner's V/nm, minus the setpoint) where "
            "the scanner knows its sensitivity, else the deflection in V; or Eq. 13's "
            "normalised deflection (dimensionless), as the paper's Figs. 5-6.",
        )
        self.cmap = gui.add_dropdown(
            "Colour map",
            COLORMAPS,
            initial_value="afmhot",
            hint="Colour map of the z-scale (normalised deflection V̂_z, dimensionless).",
        )
        self.show3d = gui.add_checkbox(
            "3D surface",
            True,
            hint="Show the topography as a colour-mapped height surface in the 3-D view "
            "(height exaggerated; x, y in µm).",
        )
        self.relief = gui.add_slider(
            "Relief (× size)",
            min=0.02,
            max=0.5,
            step=0.01,
            initial_value=0.12,
            hint="Height of the 3-D surface as a fraction of the scan size (dimensionless): "
            "the nm heights are exaggerated by the factor the 3-D label shows.",
        )
        self.zmode.on_update(lambda e: self._force_redraw())
        self.cmap.on_update(lambda e: self._force_redraw())
        self.relief.on_update(lambda e: self._force_redraw())
        self.show3d.on_update(lambda e: self._toggle_surface())

        with gui.add_folder("Compare two runs"):
            self.find_box = gui.add_text(
                "Find run",
                "",
                hint="A run by id (#5), name (any part), mode (dc, fb, inv, ilc), rate "
                "(150 Hz) or date (2026-12-24, UTC), words combined; Find puts the matches at "
                "the top of both lists and the newest in Run A (GET /runs?q=…).",
            )
            find = gui.add_button("Find", hint="Search the stored runs (GET /runs?q=…).")
            self.find_note = gui.add_html("<div id='afm-run-find' data-ids=''></div>")
            self.run_a = gui.add_dropdown(
                "Run A", ("—",), hint="First stored run (e.g. DC-gain at some scan rate)."
            )
            self.run_b = gui.add_dropdown(
                "Run B", ("—",), hint="Second stored run (e.g. inversion at the same scan rate)."
            )
            refresh = gui.add_button(
                "Refresh runs", hint="Reload the list of stored runs (GET /runs)."
            )
            self.older_btn = gui.add_button(
                f"List {COMPARE_PAGE} older runs",
                disabled=True,
                hint="Add the next older runs to both lists (GET /runs?before_id=…), so that "
                "any stored run can be compared.",
            )
            self.runs_note = gui.add_markdown("")
            compare = gui.add_button(
                "Compare",
                hint="Show both images on one z-scale (Eq. 13) with their distortion figures.",
            )
            self.cmp_img = gui.add_image(
                np.full((8, 16, 3), 255, np.uint8), label="Comparison", format="png", visible=False
            )
            self.cmp_table = gui.add_html("")
            export_a = gui.add_button(
                "Export run A (.zip)",
                hint="Run A's PNG, .gsf, .npy and metadata in one .zip, all of that one frame, "
                "named run-<id>-frame-<frame id> (GET /runs/{id}/export).",
            )
        export_latest = gui.add_button(
            "Export the latest frame (.zip)",
            hint="The latest completed frame's PNG, .gsf, .npy and metadata in one .zip, all "
            "of that one frame even while scanning, named run-<id>-frame-<frame id> "
            "(GET /image/export).",
        )
        self.export_note = gui.add_markdown("")

        find.on_click(lambda e: self.app.pool.submit(self.find_run, client_id(e)))
        export_a.on_click(lambda e: self.app.pool.submit(self._export, "A", e.client))
        export_latest.on_click(lambda e: self.app.pool.submit(self._export, "latest", e.client))
        refresh.on_click(lambda e: self.app.pool.submit(self.refresh_runs))
        self.older_btn.on_click(lambda e: self.app.pool.submit(self.list_older_runs))
        compare.on_click(lambda e: self.app.pool.submit(self._compare, client_id(e)))

        scene = self.server.scene
        scene.set_up_direction("+z")
        # plain lights, no environment map and no shadows: each frame costs a software
        # renderer (headless Chromium, remote desktops) ~3x less, the colours stay true
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=False)
        scene.add_grid(
            "/afm/grid",
            width=SCENE_SIDE * 1.6,
            height=SCENE_SIDE * 1.6,
            cell_size=SCENE_SIDE / 8,
            position=(0.0, 0.0, -0.01),
        )
        self._label = scene.add_label(
            "/afm/size", "scan 2.4 µm × 2.4 µm", position=(0.0, -SCENE_SIDE * 0.62, 0.0)
        )
        self._cbar = None

    def on_client_connect(self, client) -> None:
        try:
            client.camera.position = (0.0, -2.3, 2.6)
            client.camera.look_at = (0.0, 0.0, 0.0)
            client.camera.up_direction = (0.0, 0.0, 1.0)
        except Exception:
            pass

    # --- live image ---------------------------------------------------------------------

    def _force_redraw(self) -> None:
        self._drawn_version = -1
        self._cbar_key = None
        self._surface_version = -1
        self._last_surface = 0.0
        self._still_drawn = False

    def _z(self, v: np.ndarray, ref: np.ndarray | None = None, scale: ZScale | None = None):
        """(z, lo, hi, label, unit) of deflection ``v`` (V) on the chosen z-scale; the
        colour range is the robust range of ``ref`` (default ``v``) on that scale."""
        if self.zmode.value == Z_EQ13:
            z = normalize_deflection(v)
            label, unit = "V̂_z (Eq. 13)", ""
            zr = z if ref is None else normalize_deflection(ref)
        else:
            scale = self.scale if scale is None else scale
            z = scale.apply(v)
            label, unit = scale.label, scale.unit
            zr = z if ref is None else scale.apply(ref)
        lo, hi = value_range(zr)
        return z, lo, hi, label, unit

    # --- the still (last stored frame or sample preview) ---------------------------------

    def load_still(self) -> None:
        """At start-up: the deflection scale, then the last stored frame or, on a fresh
        server, the preview of the sample, for both views until scan lines arrive."""
        try:
            meta = image_meta(self.api)
        except Exception as exc:
            self.caption.content = f"No frame yet ({fmt.esc(exc)}): start a scan on *Scan*."
            return
        self.scale = z_scale(meta.get("imaging"))
        self._scale_backend = (meta.get("imaging") or {}).get("backend")
        frame = meta.get("frame")
        source = "latest"
        if frame is None:
            try:
                frame = (image_meta(self.api, "sample") or {}).get("frame")
            except Exception:
                frame = None
            source = "sample"
        if not frame:
            return
        try:
            img = np.load(io.BytesIO(get_image(self.api, "npy", source=source)))
        except (ApiError, ValueError, OSError):
            return
        if source == "sample":
            title = "sample preview · ideal scanner, no distortion"
            what = "a preview of the sample the next scan images (ideal scanner, no distortion)"
        else:
            title = (
                f"run #{frame.get('run_id')} · last frame · {frame.get('mode', '?')} · "
                f"{fmt.num(frame.get('scan_rate_hz'), 'g')} Hz"
            )
            what = f"the last stored frame (run #{frame.get('run_id')})"
        # the server's metadata says whether this frame's height is known (a frame another
        # scanner recorded is not in the active scanner's nm): show it in the same unit
        still_scale = None if frame.get("height_known", True) else ZScale()
        self.still = {
            "scale": still_scale,
            "image": img,
            "size_um": float(frame["scan_size_um"]),
            "title": title,
            "what": what,
            "source": source,
        }
        self._still_drawn = False

    def _draw_still(self) -> None:
        st = self.still
        if st is None:
            return
        self._still_drawn = True
        z, lo, hi, label, unit = self._z(st["image"], scale=st.get("scale"))
        self.live_img.image = render_frame(
            z,
            st["size_um"],
            lo=lo,
            hi=hi,
            colormap=self.cmap.value,
            title=st["title"],
            z_label=label,
        )
        self.caption.content = (
            f"Showing {st['what']}, {fmt.num(st['size_um'], 'g')} µm × "
            f"{fmt.num(st['size_um'], 'g')} µm. Start a scan in the *Scan* section."
        )
        if self.show3d.value:
            self._put_surface(z, lo, hi, unit, st["size_um"], st["title"].split(" · ")[0])

    def _toggle_surface(self) -> None:
        for h in (self._surface, self._cbar):
            if h is not None:
                h.visible = bool(self.show3d.value)
        self._force_redraw()

    def tick(self, now: float) -> None:
        live = self.app.live
        if live.frame_id is None:
            if self.still is not None and not self._still_drawn:
                self._draw_still()
            return
        if (
            self.shown  # the 2-D image only while the Image section is shown
            and live.version != self._drawn_version
            and now - self._last_image >= 1.0 / IMAGE_HZ
        ):
            self._draw_live(now)
        if self.show3d.value and live.version != self._surface_version:
            wait = now - self._last_surface
            if wait >= SURFACE_PERIOD_S and (
                not self.app.user_tuning or wait >= SURFACE_MAX_DEFER_S
            ):
                self._draw_surface(now)

    def _draw_live(self, now: float) -> None:
        snap = self.app.live.snapshot()
        if snap["frame_id"] is None:
            return
        self._drawn_version = snap["version"]
        self._last_image = now
        img, stale = composite(snap)
        done = snap["lines_done"]
        z, lo, hi, label, _ = self._z(img)
        line = snap["last_line"]
        mode, rate = (line.mode, line.scan_rate_hz) if line is not None else ("?", None)
        title = (
            f"frame {snap['frame_id']} · line {snap['lines_done']}/{snap['pixels']} · "
            f"{mode} · {fmt.num(rate, 'g')} Hz"
        )
        rgb = render_frame(
            z,
            snap["size_um"],
            lo=lo,
            hi=hi,
            z_label=label,
            colormap=self.cmap.value,
            title=title,
            current_row=done - 1 if done < snap["pixels"] else None,
            stale_from_row=stale,
        )
        self.live_img.image = rgb
        self.caption.content = (
            f"Frame **{snap['frame_id']}**: {snap['lines_done']} of {snap['pixels']} lines, "
            f"{fmt.num(snap['size_um'], 'g')} µm × {fmt.num(snap['size_um'], 'g')} µm."
        )
        self.app.log_timing("image-draw", time.monotonic() - now)

    def _draw_surface(self, now: float) -> None:
        snap = self.app.live.snapshot()
        if snap["frame_id"] is None or snap["lines_done"] < 4:
            return
        self._surface_version = snap["version"]
        self._last_surface = now
        z, lo, hi, _, unit = self._z(composite(snap)[0])
        self._put_surface(z, lo, hi, unit, float(snap["size_um"]), f"frame {snap['frame_id']}")
        self.app.log_timing("surface-draw", time.monotonic() - now)

    def _put_surface(self, z, lo: float, hi: float, unit: str, size: float, what: str) -> None:
        """The 3-D surface of ``z`` coloured over [lo, hi] (the 2-D image's colour range),
        its label (size, z range, exaggeration) and a colour bar standing beside it."""
        relief = float(self.relief.value)
        try:
            glb = unlit_mesh_glb(
                *surface_geometry(
                    z,
                    size,
                    relief_fraction=relief,
                    colormap=self.cmap.value,
                    lo=lo,
                    hi=hi,
                    max_side=SURFACE_SIDE,
                )
            )
        except ValueError:  # fewer than two scanned rows after block-averaging
            return
        with self.server.atomic():  # one batch: the browser renders the change once
            # unlit (frontend.glb): a lit surface cost a software renderer 90–430 ms a frame
            self._surface = self.server.scene.add_glb(
                "/afm/surface",
                glb,
                scale=SCENE_SIDE / size,
                visible=bool(self.show3d.value),
                cast_shadow=False,
                receive_shadow=False,
            )
            zr = f"z {lo:.3g}…{hi:.3g} {unit}".rstrip()
            if unit == "nm" and hi > lo:
                zr += f" (height ×{relief * size * 1e3 / (hi - lo):.2g})"
            text = f"{what} · {size:g} µm × {size:g} µm · {zr}"
            if self._label.text != text:
                self._label.text = text
            self._put_colorbar(lo, hi, unit)

    def _put_colorbar(self, lo: float, hi: float, unit: str) -> None:
        """The colour bar beside the surface, re-sent only when what it shows changes (its
        range at the 3 digits it prints, the unit, the colour map)."""
        label = {"nm": "height (nm)", "V": "deflection (V)"}.get(unit, "V̂_z (Eq. 13)")
        key = (f"{lo:.3g}", f"{hi:.3g}", label, self.cmap.value, bool(self.show3d.value))
        if key == self._cbar_key and self._cbar is not None:
            return
        self._cbar_key = key
        scene = self.server.scene
        cb = colorbar_image(lo, hi, label, self.cmap.value)
        h_scene = SCENE_SIDE * 0.55
        self._cbar = scene.add_image(
            "/afm/colorbar",
            cb,
            render_width=h_scene * cb.shape[1] / cb.shape[0],
            render_height=h_scene,
            format="png",
            # stand upright in the x-z plane, its front towards the camera (−y): −90° about x
            wxyz=(float(np.cos(np.pi / 4)), -float(np.sin(np.pi / 4)), 0.0, 0.0),
            position=(SCENE_SIDE * 0.72, 0.0, h_scene / 2),
            visible=bool(self.show3d.value),
        )

    # --- runs and comparison -------------------------------------------------------------

    def on_event(self, kind: str, payload) -> None:
        if kind == "initial" and self.still is None:
            self.app.pool.submit(self.load_still)
        if kind == "runs" and isinstance(payload, list):
            self._runs_refresh.submit(None)  # with the cursor to older pages
        elif kind == "frame":
            self._runs_refresh.submit(None)  # coalesced: frames can come faster than this

    def refresh_runs(self) -> None:
        """The newest page of runs (and the older pages listed so far) in both lists."""
        try:
            page = runs_page(self.api, COMPARE_PAGE)
        except Exception:
            return
        if not self._older:
            self._next_before = page.get("next_before_id")
        self._total = page.get("total")
        self._set_runs(page.get("runs") or [])

    def list_older_runs(self) -> None:
        """Add the next older page of runs (``before_id`` cursor) to both lists."""
        if self._next_before is None:
            return
        try:
            page = runs_page(self.api, COMPARE_PAGE, self._next_before)
        except Exception as exc:
            self.runs_note.content = f"**Cannot list older runs:** {fmt.esc(exc)}"
            return
        self._older.extend(page.get("runs") or [])
        self._next_before = page.get("next_before_id")
        self._total = page.get("total")
        self._set_runs(self._newest)

    def find_run(self, cid=None) -> None:
        """One step from a search text to the run: ``GET /runs?q=``; the matches go to the
        top of both lists and the newest match into Run A."""
        q = str(self.find_box.value).strip()
        if not q:
            self.find_note.content = find_note_html(
                "", None, "type an id, name, mode, rate or date"
            )
            return
        try:
            page = find_runs(self.api, q, FIND_LIMIT)
        except ApiError as exc:
            self.find_note.content = find_note_html(q, None, exc.message)
            return
        except Exception as exc:
            self.find_note.content = find_note_html(q, None, str(exc))
            return
        self._found = list(page.get("runs") or [])
        self._total = page.get("total", self._total)
        self._set_runs(self._newest, pick_a=self._found[0] if self._found else None)
        self.find_note.content = find_note_html(q, page)
        if self._found:
            self._show_run(self._found[0])

    def _show_run(self, run: dict) -> None:
        """The run's image in the comparison view (on the chosen z-scale), labelled."""
        try:
            img = np.load(io.BytesIO(get_image(self.api, "npy", run_id=int(run["id"]))))
        except (ApiError, ValueError, OSError):
            return
        recorded_by = (run.get("info") or {}).get("backend")
        # another scanner recorded it: its V/nm is not the active scanner's (the server's
        # metadata of that run says the same), so its deflection in V
        other = recorded_by not in (None, self._scale_backend)
        z, lo, hi, label, _ = self._z(img, scale=ZScale() if other else None)
        size = float(run_summary(run).get("scan_size_um") or 1.0)
        rgb = render_frame(
            z,
            size,
            lo=lo,
            hi=hi,
            colormap=self.cmap.value,
            title=f"found: run #{run['id']}",
            z_label=label,
            target=220,
        )
        with self.server.atomic():
            self.cmp_img.image = rgb
            self.cmp_img.visible = True
            self.cmp_table.content = (
                f"<div id='afm-compare' data-found='{int(run['id'])}' "
                f"data-z-label='{fmt.esc(label)}'>"
                + fmt.html_table(["Found", "value"], [("Run", fmt.esc(run_label(run)))])
                + "</div>"
            )

    def _set_runs(self, runs: list[dict], pick_a: dict | None = None) -> None:
        """The runs found by the last search, then ``runs`` (newest first), then the older
        pages listed so far; ``pick_a`` becomes Run A."""
        self._newest = list(runs)
        found_ids = {r.get("id") for r in self._found}
        ids = {r.get("id") for r in runs} | found_ids
        self._older = [r for r in self._older if r.get("id") not in ids]
        self._runs = (
            self._found
            + [r for r in self._newest if r.get("id") not in found_ids]
            + [r for r in self._older if r.get("id") not in found_ids]
        )
        labels = tuple(run_label(r) for r in self._runs) or ("—",)
        total = self._total
        note = f"{len(self._runs)} runs listed" + (f" of {total}" if total is not None else "")
        want_a = run_label(pick_a) if pick_a is not None else None
        with self.server.atomic():
            for dd, default_idx in ((self.run_a, 1), (self.run_b, 0)):
                # a session's label changes with each frame (its worst and median e_max):
                # the pick follows the run's id, not the label's old text
                now = self._run_for(dd.value)
                cur = run_label(now) if now is not None else dd.value
                if dd.options != labels:
                    dd.options = labels
                if dd is self.run_a and want_a in labels:
                    cur = want_a
                dd.value = cur if cur in labels else labels[min(default_idx, len(labels) - 1)]
            self.older_btn.disabled = self._next_before is None
            self.runs_note.content = note + "."

    def _run_for(self, label: str) -> dict | None:
        """The listed run a pick names, by its ``#id`` (the rest of a label is its latest
        figures, which change while the session scans)."""
        run_id = label_run_id(label)
        for r in self._runs:
            if run_id is not None and r.get("id") == run_id:
                return r
        return None

    def _export(self, which: str, client) -> None:
        """One .zip of one frame (PNG, .gsf, .npy, metadata), named by the server after the
        run and frame: Run A's, or the latest completed frame's."""
        if which == "A":
            run = self._run_for(self.run_a.value)
            if run is None:
                self.app.notify("No run A", "Finish a frame first.", color="yellow", client=client)
                return
            ok, out = self.attempt(
                lambda: export_frame(self.api, run_id=int(run["id"])),
                "Export failed",
                client=client,
            )
        else:
            ok, out = self.attempt(lambda: export_frame(self.api), "Export failed", client=client)
        if not ok:
            return
        name, data = out
        self.export_note.content = f"Exported **{fmt.esc(name)}** ({len(data)} bytes)."
        if client is not None:
            client.send_file_download(name, data, save_immediately=True)

    def _compare(self, cid) -> None:
        ra, rb = self._run_for(self.run_a.value), self._run_for(self.run_b.value)
        if ra is None or rb is None:
            self.app.notify(
                "Nothing to compare",
                "Finish at least one frame first.",
                color="yellow",
                client_id=cid,
            )
            return
        try:
            ia = np.load(io.BytesIO(self.api.get_image("npy", run_id=ra["id"])))
            ib = np.load(io.BytesIO(self.api.get_image("npy", run_id=rb["id"])))
        except (ApiError, ValueError, OSError) as exc:
            self.app.notify("Cannot load the runs", str(exc), color="red", client_id=cid)
            return
        both = np.concatenate([ia[np.isfinite(ia)].ravel(), ib[np.isfinite(ib)].ravel()])
        mean = float(both.mean()) if both.size else 0.0
        peak = float(np.max(np.abs(both))) if both.size else 1.0
        za = normalize_deflection(ia, mean, peak)  # one z-scale for both (Eq. 13)
        zb = normalize_deflection(ib, mean, peak)
        lo, hi = value_range(np.concatenate([za[np.isfinite(za)], zb[np.isfinite(zb)]]))
        size_b = float((rb.get("scan") or {}).get("scan_size_um", 1.0))
        cmap = self.cmap.value
        img = side_by_side(
            [
                render_frame(
                    z,
                    float((r.get("scan") or {}).get("scan_size_um", 1.0)),
                    lo=lo,
                    hi=hi,
                    colormap=cmap,
                    title=f"{tag}: run #{r['id']}",
                    target=220,
                )
                for tag, z, r in (("A", za, ra), ("B", zb, rb))
            ]
        )
        sim = image_similarity(za, zb)
        rows = []
        for key, label, f in (
            ("mode", "Mode", str),
            ("scan_rate_hz", "Scan rate", lambda v: f"{v:g} Hz"),
            ("e_max_pct", "e_max (Eq. 14)", fmt.pct),
            ("e_rms_pct", "e_rms (Eq. 15)", fmt.pct),
            ("e_s_db", "E_x[ω_s] (Eq. 16)", fmt.db),
            ("e_n_db", "E_x[ω_n] (Eq. 16)", fmt.db),
        ):
            vals = []
            for r in (ra, rb):
                src = {
                    **(r.get("controller") or {}),
                    **(r.get("scan") or {}),
                    **(r.get("metrics") or {}),
                }
                v = src.get(key)
                try:
                    vals.append(f(v) if v is not None else "—")
                except (TypeError, ValueError):
                    vals.append(str(v))
            rows.append((label, *vals))
        if sim:
            px_um = size_b / max(1, zb.shape[1])
            rows.append(("RMS(V̂_B − V̂_A)", "", f"{sim['rms_diff']:.3f}"))
            rows.append(("Correlation with A", "", f"{sim['corr']:.3f}"))
            rows.append(
                (
                    "Mean x-shift vs A",
                    "",
                    f"{sim['shift_px']} px = {sim['shift_px'] * px_um:.3g} µm",
                )
            )
        with self.server.atomic():
            self.cmp_img.image = img
            self.cmp_img.visible = True
            self.cmp_table.content = (
                "<div id='afm-compare'>"
                + fmt.html_table(
                    ["Distortion figures", f"A (#{ra['id']})", f"B (#{rb['id']})"], rows
                )
                + "</div>"
            )
