"""The stream's line message built as a dict of NumPy arrays (``line_payload``, the
scanner's per-line path) says exactly what the pydantic ``LineMessage`` of the same line
says: the reference here is the model built from plain lists, decimated with
``np.linspace`` and rounded with ``round`` — independently of the code under test."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from afmcore.jsonout import dumps
from server.scanner.base import BackendError, LineData
from server.scanner.service import line_payload
from server.schemas.stream import LineMessage, parse_message

POINTS = 256


def _reference_list(a, n: int | None, decimals: int) -> list:
    """Decimate (evenly spaced indices, ends included) and round by hand, NaN/±∞ → 0."""
    a = [float(v) for v in np.asarray(a, dtype=float)]
    if n is not None and len(a) > n:
        a = [a[int(round(i * (len(a) - 1) / (n - 1)))] for i in range(n)]
    return [round(v, decimals) if math.isfinite(v) else 0.0 for v in a]


def _line(seed: int, *, ilc: dict | None = None, z: bool = False, bad: bool = False) -> LineData:
    rng = np.random.default_rng(seed)
    n = 667  # a 150 Hz line at 100 kHz
    x = rng.standard_normal(n) * 1.2
    if bad:
        x[[3, 400]] = [np.nan, np.inf]
    metrics = {"e_max_pct": 2.5, "e_rms_pct": 0.7, "e_s_db": None, "harmonic": 3}
    if ilc is not None:
        metrics["ilc"] = ilc
    return LineData(
        x_um=x,
        x_opt_um=rng.standard_normal(n),
        error_um=rng.standard_normal(n) * 1e-3,
        deflection=rng.standard_normal(POINTS).astype(np.float32),
        line_period_s=n / 1e5,
        t0_s=0.25 * seed,
        metrics=metrics,
        saturation={"samples": 0},
        z=(
            {
                "topography_nm": rng.standard_normal(n) * 30,
                "error_nm": rng.standard_normal(n),
                "force_error_nn": rng.standard_normal(n) * 0.1,
            }
            if z
            else None
        ),
    )


def _reference(d: LineData, seq: int) -> dict:
    m = LineMessage(
        line_seq=seq,
        frame_id=4,
        line=17,
        lines_total=POINTS,
        t0_s=d.t0_s,
        line_period_s=d.line_period_s,
        mode="inv",
        scan_rate_hz=150.0,
        scan_size_um=2.4,
        x_um=_reference_list(d.x_um, POINTS, 6),
        x_opt_um=_reference_list(d.x_opt_um, POINTS, 6),
        error_um=_reference_list(d.error_um, POINTS, 6),
        deflection=_reference_list(np.asarray(d.deflection, dtype=np.float32), None, 7),
        metrics=d.metrics,
        saturation=d.saturation,
        ilc=(d.metrics or {}).get("ilc"),
        z=None if d.z is None else {k: _reference_list(v, POINTS, 4) for k, v in d.z.items()},
    )
    return json.loads(dumps(m.model_dump()))


def _payload(d: LineData, seq: int) -> dict:
    return line_payload(
        line_seq=seq,
        frame_id=4,
        line=17,
        lines_total=POINTS,
        mode="inv",
        scan_rate_hz=150.0,
        scan_size_um=2.4,
        d=d,
        points=POINTS,
    )


ILC = {"state": "learning", "reason": "first lines", "lines": 3, "contiguous": True}


@pytest.mark.parametrize(
    "kind",
    ["plain", "non-finite samples", "ilc status", "constant-force z traces"],
)
def test_payload_says_what_the_message_model_says(kind):
    d = _line(
        7,
        ilc=ILC if kind == "ilc status" else None,
        z=kind == "constant-force z traces",
        bad=kind == "non-finite samples",
    )
    got = json.loads(dumps(_payload(d, 11)))
    assert got == _reference(d, 11)
    # what a client parses: the typed message, with the values as sent
    typed = parse_message(got)
    assert isinstance(typed, LineMessage)
    assert len(typed.x_um) == POINTS and typed.x_um[0] == pytest.approx(round(d.x_um[0], 6))
    if kind == "non-finite samples":
        assert all(math.isfinite(v) for v in got["x_um"])
    if kind == "ilc status":  # the learner's status has its defaults filled in
        assert got["ilc"]["seeds"] == 0 and got["ilc"]["band_hz"] == 0.0
        assert got["ilc"]["contiguous"] is True


def test_a_z_line_without_its_traces_is_a_backend_error():
    d = _line(3, z=True)
    del d.z["force_error_nn"]
    with pytest.raises(BackendError, match="force_error_nn"):
        _payload(d, 1)


def test_short_traces_are_sent_whole():
    d = _line(5)
    short = dataclasses.replace(d, x_um=np.arange(10.0) / 3)
    got = json.loads(dumps(_payload(short, 2)))
    assert got["x_um"] == [round(v / 3, 6) for v in range(10)]
