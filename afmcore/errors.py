"""Typed errors of the numeric core: each carries the facts a caller needs.

:class:`ParameterError` names the offending field (dotted, e.g. ``"pid.kp"`` or
``"inversion.q_low"``) and says what is wrong with it, so that the server maps it to a 422
whose ``loc`` is that field without reading the message. It subclasses :class:`ValueError`,
so code that catches ``ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["ParameterError"]


class ParameterError(ValueError):
    """A parameter is out of its domain. ``field``: dotted name; ``reason``: what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = str(field)
        self.reason = str(reason)
        super().__init__(f"{self.field}: {self.reason}")

    def prefixed(self, parent: str) -> ParameterError:
        """The same error with ``parent.`` before the field (for nested settings)."""
        return ParameterError(f"{parent}.{self.field}", self.reason)
