"""Runs: every scan session (start → stop, holding its frames), page by page (``GET /runs`` with the ``before_id`` cursor),
named and pinned (``PATCH /runs/{id}``: named or pinned runs survive retention), and any
run exported as PNG (colour-mapped, µm scale bar, metadata), raw .npy or Gwyddion .gsf."""

from __future__ import annotations

import datetime as dt
from functools import partial

from frontend import fmt
from frontend.client import ApiError
from frontend.client_extra import image_file, patch_run, runs_page
from frontend.panels.base import Panel

PAGE_SIZE = 10
NO_RUN = "—"


def run_option(run: dict) -> str:
    """The dropdown text of a run: ``#id · name · mode · rate · size · N frames``."""
    c, s = run.get("controller") or {}, run.get("scan") or {}
    name = f" · “{run['name']}”" if run.get("name") else ""
    pin = " · pinned" if run.get("pinned") else ""
    n = run.get("frames")
    frames = f" · {n} frame{'s' if n != 1 else ''}" if isinstance(n, int) else ""
    return (
        f"#{run.get('id')}{name}{pin} · {c.get('mode', '?')} · "
        f"{fmt.num(s.get('scan_rate_hz'), 'g')} Hz · {fmt.num(s.get('scan_size_um'), 'g')} µm"
        f"{frames}"
    )


def runs_table_html(runs: list[dict], first: int, total: int) -> str:
    rows = []
    for r in runs:
        c, s, m = (r.get(k) or {} for k in ("controller", "scan", "metrics"))
        when = dt.datetime.fromtimestamp(float(r.get("created_at") or 0)).strftime("%H:%M:%S")
        rows.append(
            (
                f"#{r.get('id')}",
                r.get("name") or "",
                "pinned" if r.get("pinned") else "",
                c.get("mode", "?"),
                f"{fmt.num(s.get('scan_rate_hz'), 'g')} Hz",
                f"{fmt.num(s.get('scan_size_um'), 'g')} µm",
                str(r.get("frames", "")),
                fmt.pct(
                    m.get("frame_e_max_pct")
                ),  # its last frame's worst line (Eq. 14)  # the frame's worst line (Eq. 14)
                fmt.pct(m.get("frame_e_max_median_pct")),
                when,
            )
        )
    last = first + len(runs) - 1
    caption = f"runs {first}–{last} of {total} (newest first)" if runs else "no runs yet"
    ids = ",".join(str(r.get("id")) for r in runs)
    return (
        f"<div id='afm-runs' data-ids='{ids}' data-total='{total}' data-first='{first}'>"
        + fmt.html_table(
            [
                "Run",
                "Name",
                "Pin",
                "Mode",
                "Rate",
                "Size",
                "Frames",
                "e_max worst",
                "e_max median",
                "Time",
            ],
            rows,
            caption=caption,
        )
        + "</div>"
    )


class RunsPanel(Panel):
    title = "Runs"

    def __init__(self, app) -> None:
        super().__init__(app)
        self._cursors: list[int | None] = [None]  # before_id of each page shown so far
        self._page: dict = {"runs": [], "total": 0, "next_before_id": None}
        self._by_option: dict[str, dict] = {}
        self._reload = self.coalesced(self.load, "runs-on-frame")

    def build(self) -> None:
        gui = self.gui
        gui.add_markdown(
            "Each scan session (start → stop) is a run holding its frames; the row shows its "
            "last frame. **Name** or **pin** a run to keep it (retention drops the oldest "
            "frames and runs that are neither); pick any run to export its last frame."
        )
        self.table = gui.add_html(runs_table_html([], 1, 0))
        with gui.add_folder("Pages", expand_by_default=True):
            self.newer = gui.add_button("Newer runs", disabled=True, hint="The previous page.")
            self.older = gui.add_button(
                "Older runs", disabled=True, hint="The next page (GET /runs?before_id=…)."
            )
            self.reload = gui.add_button("Reload runs", hint="Back to the newest runs (GET /runs).")
        self.pick = gui.add_dropdown("Run", (NO_RUN,), hint="The run to name, pin or export.")
        self.name = gui.add_text(
            "Name", "", hint="1–100 characters; empty clears the name (a named run is kept)."
        )
        self.pinned = gui.add_checkbox(
            "Pinned", False, hint="A pinned run is never dropped by retention."
        )
        self.save = gui.add_button("Save name and pin", hint="PATCH /runs/{id}.")
        self.status = gui.add_markdown("")
        with gui.add_folder("Export the selected run", expand_by_default=True):
            b_png = gui.add_button(
                "Run image (PNG)",
                hint="Colour-mapped, with a µm scale bar; mode, rate, size, e_max and the "
                "controller in its text chunks.",
            )
            b_gsf = gui.add_button(
                "Run image (.gsf)",
                hint="Raw deflection (V) as Gwyddion Simple Field, metadata in the header.",
            )
            b_npy = gui.add_button("Run image (.npy)", hint="Raw deflection (V), float32.")

        self.newer.on_click(lambda e: self.app.pool.submit(self._go, -1))
        self.older.on_click(lambda e: self.app.pool.submit(self._go, +1))
        self.reload.on_click(lambda e: self.app.pool.submit(self._go, 0))
        self.pick.on_update(lambda e: self._show_pick())
        self.save.on_click(lambda e: self.app.pool.submit(self._save, e.client))
        for b, what in ((b_png, "png"), (b_gsf, "gsf"), (b_npy, "npy")):
            b.on_click(lambda e, w=what: self.app.pool.submit(self._export, w, e.client))

    # --- paging -------------------------------------------------------------------------

    def _go(self, step: int) -> None:
        if step == 0:
            self._cursors = [None]
        elif step > 0 and self._page.get("next_before_id") is not None:
            self._cursors.append(int(self._page["next_before_id"]))
        elif step < 0 and len(self._cursors) > 1:
            self._cursors.pop()
        self.load()

    def load(self, keep: int | None = None) -> None:
        try:
            page = runs_page(self.api, PAGE_SIZE, self._cursors[-1])
        except Exception as exc:
            self.status.content = f"**Cannot list the runs:** {fmt.esc(exc)}"
            return
        self._page = page
        runs = page.get("runs") or []
        first = (len(self._cursors) - 1) * PAGE_SIZE + 1
        self._by_option = {run_option(r): r for r in runs}
        options = tuple(self._by_option) or (NO_RUN,)
        cur = self.pick.value
        if keep is not None:
            cur = next((o for o, r in self._by_option.items() if r.get("id") == keep), cur)
        with self.server.atomic():
            self.table.content = runs_table_html(runs, first, int(page.get("total") or 0))
            self.pick.options = options
            self.pick.value = cur if cur in options else options[0]
            self.newer.disabled = len(self._cursors) <= 1
            self.older.disabled = page.get("next_before_id") is None
        self._show_pick()

    def _show_pick(self) -> None:
        run = self._by_option.get(self.pick.value)
        if run is None:
            return
        self.name.value = run.get("name") or ""
        self.pinned.value = bool(run.get("pinned"))

    # --- name, pin, export ----------------------------------------------------------------

    def _save(self, client) -> None:
        run = self._by_option.get(self.pick.value)
        if run is None:
            self.status.content = "No run selected: finish a frame in the *Scan* section first."
            return
        name = self.name.value.strip()
        try:
            out = patch_run(self.api, run["id"], name=name or None, pinned=bool(self.pinned.value))
        except ApiError as exc:
            self.status.content = f"**Not saved ({exc.status}):** {fmt.esc(exc.message)}"
            self.app.notify("Run not saved", exc.message, color="red", client=client)
            return
        except Exception as exc:
            self.status.content = f"**Not saved:** {fmt.esc(exc)}"
            return
        self.status.content = (
            f"Run #{out['id']} saved: name {fmt.esc(out.get('name') or '—')}, "
            f"{'pinned' if out.get('pinned') else 'not pinned'}."
        )
        self.load(keep=int(out["id"]))

    def _export(self, what: str, client) -> None:
        run = self._by_option.get(self.pick.value)
        if run is None:
            self.app.notify(
                "No run selected", "Finish a frame first.", color="yellow", client=client
            )
            return
        fetch = partial(image_file, self.api, what, run_id=int(run["id"]))
        ok, out = self.attempt(fetch, "Export failed", client=client)
        if not ok:
            return
        name, data = out  # the server's name: run-<id>-frame-<frame id>.<ext>
        self.status.content = f"Exported run #{run['id']} as {fmt.esc(name)} ({len(data)} bytes)."
        if client is not None:
            client.send_file_download(name, data, save_immediately=True)

    # --- events ---------------------------------------------------------------------------

    def on_event(self, kind: str, payload) -> None:
        if kind == "initial":
            self.app.pool.submit(self.load)
        elif kind == "frame" and len(self._cursors) == 1:
            self._reload.submit(None)  # a new frame: the newest page again (coalesced)
