"""Typed errors of the numeric core: each carries the facts a caller needs.

:class:`ParameterError` names the offending field (dotted, e.g. ``"pid.kp"`` or
``"inversion.q_low"``) and says what is wrong with it, so that the server maps it to a 422
whose ``loc`` is that field without reading the message. It subclasses :class:`ValueError`,
so code that catches ``ValueError`` keeps working. An empty ``field`` means "the input as a
whole" (e.g. a measurement that cannot be identified).
"""

from __future__ import annotations

__all__ = ["ParameterError"]


class ParameterError(ValueError):
    """A parameter is out of its domain. ``field``: dotted name; ``reason``: what is wrong."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = str(field)
        self.reason = str(reason)
        super().__init__(f"{self.field}: {self.reason}" if self.field else self.reason)

    def __reduce__(self):
        # picklable (the fit worker sends it across a process boundary): rebuild from the
        # two facts, not from ``args`` (which holds the formatted message)
        return (type(self), (self.field, self.reason))

    @property
    def path(self) -> list[str | int]:
        """``field`` split at the dots, list indices as ints (``"poles_hz.2"`` → [..., 2])."""
        if not self.field:
            return []
        return [int(p) if p.isdigit() else p for p in self.field.split(".")]

    def prefixed(self, parent: str) -> ParameterError:
        """The same error with ``parent.`` before the field (for nested settings)."""
        field = f"{parent}.{self.field}" if self.field else parent
        return type(self)(field, self.reason)
