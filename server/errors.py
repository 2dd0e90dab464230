"""Error responses: 422 that always name the field (even for raw NaN/Infinity JSON
literals, whose echo would otherwise break JSON encoding and turn into a 500), 409 with
the analysis that shows why, and a JSON response class that never emits NaN."""

from __future__ import annotations

import json
import math
import re
from typing import Any

from fastapi import HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError

__all__ = [
    "SafeJSONResponse",
    "Refused",
    "unprocessable",
    "install_handlers",
    "validation_detail",
]

_NAMED = re.compile(r"^(?:Value error, )?([A-Za-z_][\w]*(?:\.[A-Za-z_]\w*)*)(?:\[\d+\])?: ")


def _jsonable(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else repr(o)  # 'nan', 'inf' as text
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if o is None or isinstance(o, str | int | bool):
        return o
    return str(o)


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    return o


class SafeJSONResponse(JSONResponse):
    """JSON without NaN/Infinity: a non-finite float becomes null."""

    def render(self, content: Any) -> bytes:
        try:
            return json.dumps(
                content, ensure_ascii=False, allow_nan=False, separators=(",", ":")
            ).encode("utf-8")
        except ValueError:
            return json.dumps(
                _finite(content), ensure_ascii=False, allow_nan=False, separators=(",", ":")
            ).encode("utf-8")


def _name_field(err: dict) -> dict:
    """Extend ``loc`` with the field an afmcore/validator message names ("pid.kp: …")."""
    msg = str(err.get("msg", ""))
    loc = list(err.get("loc", []))
    m = _NAMED.match(msg)
    if m and err.get("type") == "value_error":
        parts = m.group(1).split(".")
        if loc and loc[-1] == parts[0]:
            parts = parts[1:]
        if parts and loc[-len(parts) :] != parts:
            loc.extend(parts)
    out = {"type": err.get("type"), "loc": loc, "msg": msg}
    if "input" in err:
        out["input"] = _jsonable(err["input"])
    if err.get("ctx"):
        out["ctx"] = _jsonable(err["ctx"])
    return out


def validation_detail(errors, prefix: tuple = ()) -> list[dict]:
    out = []
    for e in errors:
        e = dict(e)
        e["loc"] = [*prefix, *e.get("loc", [])]
        out.append(_name_field(e))
    return out


def unprocessable(field: str | list, message: str, location: str = "body") -> HTTPException:
    """A 422 in FastAPI's shape for rules that span fields or depend on live state."""
    loc = [location, *(field.split(".") if isinstance(field, str) else field)]
    return HTTPException(
        status_code=422,
        detail=[{"type": "value_error", "loc": loc, "msg": message}],
    )


class Refused(Exception):
    """409: the request conflicts with safety or with the scanner's state."""

    def __init__(self, message: str, **body: Any):
        super().__init__(message)
        self.message = message
        self.body = body


async def _validation_handler(request: Request, exc: RequestValidationError):
    return SafeJSONResponse(status_code=422, content={"detail": validation_detail(exc.errors())})


async def _pydantic_handler(request: Request, exc: ValidationError):
    return SafeJSONResponse(
        status_code=422, content={"detail": validation_detail(exc.errors(), ("body",))}
    )


async def _unanalysable_handler(request: Request, exc: Exception):
    return SafeJSONResponse(
        status_code=422,
        content={"detail": [{"type": "value_error", "loc": ["body"], "msg": str(exc)}]},
    )


async def _refused_handler(request: Request, exc: Refused):
    return SafeJSONResponse(status_code=409, content={"detail": exc.message, **exc.body})


def install_handlers(app) -> None:
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(ValidationError, _pydantic_handler)
    app.add_exception_handler(Refused, _refused_handler)
    from server.safety import Unanalysable

    app.add_exception_handler(Unanalysable, _unanalysable_handler)
