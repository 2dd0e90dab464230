"""The z-axis section of docs/twin-parameters.md, generated from the code.

:func:`z_section_markdown` renders :func:`afmcore.zaxis.physics.z_parameter_provenance`
(the z twin's and the z guard's rows, with their values) as the doc's table, between the
markers :data:`BEGIN` and :data:`END`; ``python -m afmtune.reports.provenance_doc
docs/twin-parameters.md`` rewrites that section in place (the code is authoritative; a
test checks that the doc matches it).
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["BEGIN", "END", "z_section_markdown", "provenance_table", "update_doc"]

BEGIN = "<!-- z-provenance:begin (generated: python -m afmtune.reports.provenance_doc) -->"
END = "<!-- z-provenance:end -->"


def _value(v) -> str:
    return str(v).replace("|", "\\|")


def provenance_table(rows: list[dict]) -> list[str]:
    """Provenance rows as the doc's Markdown table (parameter, value, unit, kind, source)."""
    out = ["| parameter | value | unit | kind | source |", "|---|---|---|---|---|"]
    for r in rows:
        src = str(r["source"]).replace("|", "\\|")
        out.append(f"| `{r['path']}` | {_value(r['value'])} | {r['unit']} | {r['kind']} | {src} |")
    return out


def z_section_markdown() -> str:
    """The generated z section (markers included)."""
    from afmcore.zaxis.physics import z_parameter_provenance

    rows = z_parameter_provenance()
    lines = [
        BEGIN,
        "## The z axis (issue 21)",
        "",
        "The 3-axis twin's z loop (`afmcore.zaxis`: constant-force imaging) — the z piezo, the "
        "contact cantilever and its deflection sensor, the x→z coupling, the z piezo's "
        "hysteresis and creep (the x twin's models and defaults, marked so) and the z guard — "
        "from `afmcore.zaxis.physics.z_parameter_provenance()` (`afmtune reproduce --twin` "
        "prints the same rows under its constant-force table; JSON: "
        '`"constant_force"` → `"parameters"` → `"z_provenance"`). Paths start with `z.`.',
        "",
        *provenance_table(rows),
        "",
        "Generated cases (`afmcore.zaxis.generate.RANGES`, `bench/zaxis_seeds.py`) draw the z "
        "resonance, damping, gain and model error, the lever's stiffness and optical-lever "
        "sensitivity, the coupling, the sample's density and fibril heights, the tip radius "
        "and the line rate within ranges stated there with their sources.",
        "",
        "The x→z coupling `z.coupling.ratio` is a stated choice; `afmcore.zaxis.coupling_id` "
        "identifies it (an x multisine open loop with the z loop held in contact) within 1 % "
        "of the stated ratio on the default twin and on generated ones "
        "(`tests/test_zaxis_coupling_id.py`). The constant-force table of `afmtune reproduce "
        "--twin` predicts the coupling with the stated ratio (nominal), not an identified "
        "one; the server's z feedforward uses the identified one after `POST "
        "/api/v1/zaxis/identify` with `activate` (`GET /api/v1/zaxis/model`: "
        '`coupling_source` "identified" or "nominal").',
        END,
    ]
    return "\n".join(lines)


def update_doc(path: str | Path) -> bool:
    """Rewrite the generated section of ``path`` (appended when the markers are absent);
    True when the file changed."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    section = z_section_markdown()
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        new = head + section + tail
    else:
        new = text.rstrip("\n") + "\n\n" + section + "\n"
    if new != text:
        path.write_text(new, encoding="utf-8")
        return True
    return False


if __name__ == "__main__":
    changed = update_doc(sys.argv[1] if len(sys.argv) > 1 else "docs/twin-parameters.md")
    print("updated" if changed else "up to date")
