"""The services' exception tree and its one mapping to HTTP answers.

::

    ServiceError                 status   code
    ├── Unauthorized             401      unauthorized
    ├── NotFound                 404      not_found
    ├── PayloadTooLarge          413      payload_too_large
    ├── UnsupportedMediaType     415      unsupported_media_type
    ├── InvalidImage             422      invalid_image
    ├── InvalidParameter         422      invalid_parameter
    ├── NotReady                 503      not_ready
    └── Overloaded               503      overloaded (with Retry-After)

Every error answer has the body ``{"error": {"code": ..., "message": ..., "status": ...}}``, request
validation errors from FastAPI included. :func:`install_error_handlers` registers the handlers on an app;
handlers raise, they never build error responses themselves. Errors from :mod:`perception` about the input
image map here too (a decompression bomb is a 413, another format a 415, corrupt bytes a 422).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = [
    "InvalidImage",
    "Overloaded",
    "InvalidParameter",
    "NotReady",
    "PayloadTooLarge",
    "ServiceError",
    "NotFound",
    "Unauthorized",
    "UnsupportedMediaType",
    "classify",
    "error_body",
    "install_error_handlers",
]

log = logging.getLogger(__name__)


class ServiceError(Exception):
    status = 500
    code = "internal_error"

    def __init__(self, message: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers


class Unauthorized(ServiceError):
    status, code = 401, "unauthorized"

    def __init__(self, message: str = "missing or invalid bearer token") -> None:
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class NotFound(ServiceError):
    """What was asked for does not exist here (a feature that is switched off, for instance)."""

    status, code = 404, "not_found"


class PayloadTooLarge(ServiceError):
    status, code = 413, "payload_too_large"


class UnsupportedMediaType(ServiceError):
    status, code = 415, "unsupported_media_type"


class InvalidImage(ServiceError):
    status, code = 422, "invalid_image"


class InvalidParameter(ServiceError):
    status, code = 422, "invalid_parameter"


class NotReady(ServiceError):
    status, code = 503, "not_ready"


class Overloaded(ServiceError):
    """More requests in flight than the service admits; the client should retry after a moment."""

    status, code = 503, "overloaded"

    def __init__(self, message: str, *, retry_after_s: int = 1) -> None:
        super().__init__(message, headers={"Retry-After": str(retry_after_s)})


def error_body(status: int, code: str, message: str, **extra: Any) -> dict[str, Any]:
    return {"error": {"status": status, "code": code, "message": message, **extra}}


def _respond(status: int, code: str, message: str, headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    return JSONResponse(error_body(status, code, message, **extra), status_code=status, headers=headers)


def classify(exc: BaseException) -> tuple[int, str, str, dict[str, str] | None]:
    """``(status, code, message, headers)`` of an error: the one mapping that the HTTP handlers and the Zenoh
    bridge's answers both use, so a frame refused over one transport is refused alike over the other."""
    from pydantic import ValidationError

    from perception.errors import DecodeError, ImageTooLargeError, InputError, UnsupportedFormatError

    if isinstance(exc, ServiceError):
        return exc.status, exc.code, exc.message, exc.headers
    if isinstance(exc, ImageTooLargeError):
        return 413, "image_too_large", str(exc), None
    if isinstance(exc, UnsupportedFormatError):
        return 415, "unsupported_image_format", str(exc), None
    if isinstance(exc, DecodeError | InputError):
        return 422, "invalid_image", str(exc), None
    if isinstance(exc, ValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {"loc": (), "msg": "invalid value"}
        return 422, "invalid_parameter", f"{'.'.join(map(str, first.get('loc', ())))}: {first.get('msg', '')}", None
    return 500, "internal_error", "internal error", None


def install_error_handlers(app: FastAPI) -> None:
    """Map every error to the one JSON body."""
    from perception.errors import InputError

    async def _mapped(_: Request, exc: Exception) -> JSONResponse:
        return _respond(*classify(exc))

    app.add_exception_handler(ServiceError, _mapped)
    app.add_exception_handler(InputError, _mapped)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        details = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")} for e in exc.errors()]
        first = details[0] if details else {"loc": [], "msg": "invalid request"}
        return _respond(422, "invalid_parameter", f"{'.'.join(map(str, first['loc']))}: {first['msg']}",
                        details=details)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _respond(exc.status_code, code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return _respond(500, "internal_error", "internal error")
