"""Small formatting helpers for readouts and tables (text only, no numerics of note)."""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from typing import Any

__all__ = ["num", "db", "hz", "pct", "esc", "html_table", "md_table", "kc_range_text"]


def _ok(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def num(v: Any, spec: str = ".4g", none: str = "—") -> str:
    """``v`` formatted with ``spec``; ``none`` for None/NaN/non-numbers."""
    return format(v, spec) if _ok(v) else none


def db(v: Any, digits: int = 2) -> str:
    return f"{v:.{digits}f} dB" if _ok(v) else "—"


def hz(v: Any) -> str:
    if not _ok(v):
        return "—"
    if abs(v) >= 1e4:
        return f"{v / 1e3:.3g} kHz"
    if abs(v) >= 100:
        return f"{v:.1f} Hz"
    return f"{v:.3g} Hz"


def pct(v: Any, digits: int = 2) -> str:
    return f"{v:.{digits}f} %" if _ok(v) else "—"


def esc(s: Any) -> str:
    return html.escape(str(s), quote=True)


def kc_range_text(kc_range: Sequence | None) -> str:
    """The stabilizing interval as text, e.g. ``0 < K_C < 2.70``."""
    if not kc_range:
        return "none (no stabilizing K_C)"
    lo, hi = (list(kc_range) + [None, None])[:2]
    lo_s = "0" if not _ok(lo) or lo <= 0 else num(lo, ".4g")
    hi_s = "∞" if hi is None or (_ok(hi) and math.isinf(hi)) else num(hi, ".4g")
    return f"{lo_s} < K_C < {hi_s}"


def html_table(
    header: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    caption: str | None = None,
    highlight_first_col: bool = True,
) -> str:
    """A compact HTML table (cells are escaped)."""
    th = "".join(
        f"<th style='text-align:left;padding:2px 6px;border-bottom:1px solid #ccc'>{esc(h)}</th>"
        for h in header
    )
    body = []
    for r in rows:
        cells = []
        for i, c in enumerate(r):
            weight = "font-weight:600;" if (i == 0 and highlight_first_col) else ""
            cells.append(f"<td style='padding:2px 6px;{weight}'>{esc(c)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    cap = (
        f"<caption style='caption-side:top;text-align:left;font-weight:600;padding:2px 0'>"
        f"{esc(caption)}</caption>"
        if caption
        else ""
    )
    return (
        "<table style='border-collapse:collapse;font-size:0.8em;width:100%'>"
        f"{cap}<thead><tr>{th}</tr></thead><tbody>{''.join(body)}</tbody></table>"
    )


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table (pipes in cells escaped)."""

    def cell(c: Any) -> str:
        return str(c).replace("|", "\\|")

    out = ["| " + " | ".join(cell(h) for h in header) + " |"]
    out.append("|" + "|".join("---" for _ in header) + "|")
    out.extend("| " + " | ".join(cell(c) for c in r) + " |" for r in rows)
    return "\n".join(out)
