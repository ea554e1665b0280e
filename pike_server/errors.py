"""The ONE place where errors become HTTP answers: always ``{"code", "detail", ...}``.

Services raise the shared tree (``shared.errors``); validation, routing and database failures
are folded into it here, and oversized bodies are stopped by :class:`BodyLimitMiddleware`.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.errors import (
    Forbidden,
    InvalidInput,
    MethodNotAllowed,
    NotAuthorized,
    NotFound,
    PayloadTooLarge,
    PikeError,
    ServerError,
    ServerUnavailable,
)

log = logging.getLogger(__name__)

_BY_STATUS: dict[int, type[PikeError]] = {
    401: NotAuthorized,
    403: Forbidden,
    404: NotFound,
    405: MethodNotAllowed,
    413: PayloadTooLarge,
    422: InvalidInput,
}


def error_response(exc: PikeError) -> JSONResponse:
    """The JSON answer for one of our errors."""
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
    if exc.status == 429:  # when the limit lets the caller in again (whole seconds)
        headers = {"Retry-After": str(exc.extra.get("retry_after_s", 1))}
    if exc.status == 503:  # when to come back (the database away, state updates paused)
        headers = {"Retry-After": str(exc.extra.get("retry_after_s", 1))}
    return JSONResponse(exc.to_payload(), status_code=exc.status, headers=headers)


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors()[:10]:
        loc = ".".join(str(x) for x in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


async def _on_pike_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, PikeError)
    return error_response(exc)


async def _on_validation(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return error_response(InvalidInput(_validation_detail(exc)))


async def _on_http(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    cls = _BY_STATUS.get(exc.status_code)
    if cls is None:
        # 400: a body that is no JSON at all (not UTF-8, nested past the parser's depth)
        code = "bad_request" if exc.status_code == 400 else f"http_{exc.status_code}"
        return JSONResponse(
            {"code": code, "detail": str(exc.detail)},
            status_code=exc.status_code,
        )
    return error_response(cls(str(exc.detail)))


async def _on_database(_request: Request, exc: Exception) -> JSONResponse:
    log.error("database error: %s", exc)
    return error_response(ServerUnavailable("the database did not answer; try again"))


async def _on_unexpected(_request: Request, exc: Exception) -> JSONResponse:
    log.exception("unexpected error", exc_info=exc)
    return error_response(ServerError("internal error"))


def install_error_handlers(app: FastAPI) -> None:
    """Map every error the app can meet to ``{"code", "detail"}``."""
    app.add_exception_handler(PikeError, _on_pike_error)
    app.add_exception_handler(RequestValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.add_exception_handler(SQLAlchemyError, _on_database)
    app.add_exception_handler(Exception, _on_unexpected)


class BodyLimitMiddleware:
    """413 for a body over ``max_bytes``, whether or not it declares its Content-Length."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def _too_large(self, send: Send) -> None:
        body = json.dumps(
            PayloadTooLarge(f"request body over {self.max_bytes} bytes").to_payload()
        ).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > self.max_bytes:
                    await self._too_large(send)
                    return
        # Read the whole (bounded) body first, then replay it to the app.
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(send)
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        await self.app(scope, replay(b"".join(chunks), receive), send)


def replay(body: bytes, receive: Receive) -> Receive:
    """``receive`` with a body already read given again first (to the app inside)."""
    sent = False

    async def again() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return again


def payload_of(exc: PikeError) -> dict[str, Any]:
    """The payload of an error (for websocket messages)."""
    return exc.to_payload()
