"""Pydantic request and response models of the API."""

from server.schemas.common import ResponseModel, StrictModel
from server.schemas.controller import (
    ControllerConfig,
    ControllerPatch,
    InversionIn,
    Mode,
    NotchIn,
    PidIn,
    paper_controller,
)
from server.schemas.designs import DesignIn, DesignOut, DesignUpdate
from server.schemas.model import IdentifyRequest, ModelOut, ProfileIn, ZpkIn
from server.schemas.runs import RunOut
from server.schemas.scan import ScanPatch, ScanSettings, ScanState, ScanStatus

__all__ = [
    "StrictModel",
    "ResponseModel",
    "ControllerConfig",
    "ControllerPatch",
    "NotchIn",
    "PidIn",
    "InversionIn",
    "Mode",
    "paper_controller",
    "ScanSettings",
    "ScanPatch",
    "ScanStatus",
    "ScanState",
    "ZpkIn",
    "ProfileIn",
    "IdentifyRequest",
    "ModelOut",
    "DesignIn",
    "DesignUpdate",
    "DesignOut",
    "RunOut",
]
