"""The in-process digital-twin backend (afmcore.twin) — placeholder until the twin lands."""

from __future__ import annotations

__all__ = ["TwinBackend", "twin_available"]


def twin_available() -> bool:
    try:
        from afmcore.twin import TwinScanner  # noqa: F401
    except ImportError:
        return False
    return True


class TwinBackend:  # pragma: no cover - replaced when afmcore.twin is available
    name = "sim"

    def __init__(self, sample_rate_hz: float = 100_000.0, amp_limit_v: float = 10.0):
        raise ImportError("afmcore.twin.TwinScanner is not available")
