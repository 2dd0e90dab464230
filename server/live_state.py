"""The live state as one record: what :class:`server.live.Live` holds, what the scanner
worker and the routers read (``Live.snapshot()``), and what :mod:`server.persist` writes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

from afmcore.jsonout import jsonable
from afmcore.models import ScannerProfile
from server.schemas.controller import ControllerConfig
from server.schemas.scan import ScanSettings

__all__ = ["LiveState", "config_key"]


def config_key(profile_version: int, controller: ControllerConfig, scan: ScanSettings) -> tuple:
    """The one key of a configuration (model version × controller × scan): the verdict
    cache's key, and what the scanner compares to tell a frame run on mixed settings."""
    return (int(profile_version), controller.model_dump_json(), scan.model_dump_json())


@dataclass(frozen=True)
class LiveState:
    """The active model, controller and scan settings, and their versions.

    ``version`` counts every committed change (model, controller or scan);
    ``profile_version`` counts models only. The versions are not persisted (a restored
    state starts at 0)."""

    profile: ScannerProfile
    profile_source: str
    fit: dict | None
    controller: ControllerConfig
    scan: ScanSettings
    profile_version: int = 0
    version: int = 0

    @functools.cached_property
    def key(self) -> tuple:
        """:func:`config_key` of this state (computed once: the record is immutable; the
        scanner reads it every line)."""
        return config_key(self.profile_version, self.controller, self.scan)

    def record(self) -> dict:
        """The JSON-ready record persisted for this state (without the versions)."""
        return jsonable(
            {
                "profile": self.profile.to_dict(),
                "profile_source": self.profile_source,
                "fit": self.fit,
                "controller": self.controller.model_dump(),
                "scan": self.scan.model_dump(),
            }
        )

    @classmethod
    def from_record(cls, saved: dict) -> LiveState:
        """The state of a persisted :meth:`record` (raises on anything invalid)."""
        return cls(
            profile=ScannerProfile.from_dict(saved["profile"]),
            profile_source=str(saved.get("profile_source", "restored")),
            fit=saved.get("fit"),
            controller=ControllerConfig.model_validate(saved["controller"]),
            scan=ScanSettings.model_validate(saved["scan"]),
        )

    def evolve(self, **changes) -> LiveState:
        """A copy with ``changes``."""
        return replace(self, **changes)
