"""The z engine as it was at a named commit, importable beside today's (for before/after
speed in one run): ``afmcore/zaxis/{kernel,feedforward,sim}.py`` of ``BASELINE_COMMIT``
read with ``git show`` into a package in a temporary folder, their imports of each other
pointed at that package (everything else — physics, loop, safety, the x twin — is
today's)."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tempfile
from pathlib import Path

#: the commit the speed work started from (main at 3c918ac: "zaxis_speed 3-axis 76.3×")
BASELINE_COMMIT = "3c918ac"
#: main before the fused block path (kernel.frame_block) and the compiled FFT: the
#: per-line frame path with scipy's FFT, the frames the fused path must equal to 1e-12
MAIN_COMMIT = "6a3dbbd"
_FILES = ("kernel", "feedforward", "sim")


def load_baseline(commit: str = BASELINE_COMMIT):
    """The baseline's ``sim`` module (its ZEngine and ConstantForceScan)."""
    root = Path(__file__).resolve().parents[1]
    pkg = f"zaxis_baseline_{commit}"
    base = Path(tempfile.gettempdir()) / "afmtune_bench" / pkg
    base.mkdir(parents=True, exist_ok=True)
    (base / "__init__.py").write_text("")
    for name in _FILES:
        src = subprocess.run(
            ["git", "-C", str(root), "show", f"{commit}:afmcore/zaxis/{name}.py"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        src = src.replace("from afmcore.zaxis import kernel as K", f"from {pkg} import kernel as K")
        src = src.replace("from afmcore.zaxis.feedforward import", f"from {pkg}.feedforward import")
        path = base / f"{name}.py"
        if not path.exists() or path.read_text() != src:
            path.write_text(src)
    if str(base.parent) not in sys.path:
        sys.path.insert(0, str(base.parent))
    return importlib.import_module(f"{pkg}.sim")
