"""The errors PIKE's server and the AIKE agent's client share, each with a stable machine code.

The server maps every one of them to HTTP in one place (``pike_server.errors``) as
``{"code": ..., "detail": ...}`` (plus ``holder`` / ``expires_at`` where a lease is in the way);
the client turns such an answer back into the same class with :func:`error_from_payload`::

    PikeError
    ├── NotAuthorized         401 not_authorized      missing or wrong key / token
    ├── Forbidden             403 forbidden           right key, wrong object or role
    ├── NotFound              404 not_found
    ├── MethodNotAllowed      405 method_not_allowed
    ├── Conflict              409 conflict
    │   ├── NameTaken         409 name_taken          agent / place name already registered
    │   ├── Halted            409 agent_halted        a halted agent asks for a lease
    │   ├── LeaseError        409 lease_error
    │   │   ├── PlaceLeased   409 place_leased        another agent holds the refinement token
    │   │   ├── StaleFencing  409 stale_fencing       map write without the holder's fencing number
    │   │   └── LeaseExpired  409 lease_expired       renew of a lease that lapsed
    │   └── GatewayBusy       409 gateway_reserved    another agent holds the doorway
    ├── PayloadTooLarge       413 payload_too_large
    ├── InvalidInput          422 invalid             bad fields, bad grid, out-of-range numbers
    ├── ServerError           500 internal            (never meant to happen)
    └── ServerUnavailable     503 unavailable         no answer (client side: connection refused,
                                                      timeout)

Pure: no network, no database.
"""

from __future__ import annotations

from typing import Any


class PikeError(Exception):
    """The root of every PIKE error; ``code`` is stable, ``status`` the HTTP status."""

    code = "error"
    status = 400

    def __init__(self, detail: str = "", **extra: Any) -> None:
        super().__init__(detail or self.code)
        self.detail = detail or self.code
        self.extra: dict[str, Any] = extra

    def to_payload(self) -> dict[str, Any]:
        """The JSON body the server answers with."""
        return {"code": self.code, "detail": self.detail, **self.extra}


class NotAuthorized(PikeError):
    """No key, or a key the server does not know."""

    code = "not_authorized"
    status = 401


class Forbidden(PikeError):
    """A valid key used on an object or route it may not touch."""

    code = "forbidden"
    status = 403


class NotFound(PikeError):
    """No such object (or route)."""

    code = "not_found"
    status = 404


class MethodNotAllowed(PikeError):
    """The route exists but not with this method."""

    code = "method_not_allowed"
    status = 405


class Conflict(PikeError):
    """The request clashes with the current state."""

    code = "conflict"
    status = 409


class NameTaken(Conflict):
    """The name is already registered."""

    code = "name_taken"


class Halted(Conflict):
    """The agent is halted and gets no new leases or reservations."""

    code = "agent_halted"


class LeaseError(Conflict):
    """A refinement token (place lease) could not be used as asked."""

    code = "lease_error"


class PlaceLeased(LeaseError):
    """Another agent holds the place's refinement token; ``holder`` and ``expires_at`` say who."""

    code = "place_leased"

    @property
    def holder(self) -> Any:
        return self.extra.get("holder")

    @property
    def expires_at(self) -> Any:
        return self.extra.get("expires_at")


class StaleFencing(LeaseError):
    """A map write whose fencing number is not the current holder's."""

    code = "stale_fencing"


class LeaseExpired(LeaseError):
    """The caller's lease or reservation lapsed before it was renewed."""

    code = "lease_expired"


class GatewayBusy(Conflict):
    """Another agent holds the gateway's reservation; ``holder`` says who."""

    code = "gateway_reserved"

    @property
    def holder(self) -> Any:
        return self.extra.get("holder")


class PayloadTooLarge(PikeError):
    """The request body is over the server's limit."""

    code = "payload_too_large"
    status = 413


class InvalidInput(PikeError):
    """A field, grid or number the server refuses; ``detail`` gives the reason."""

    code = "invalid"
    status = 422


class TooManyRequests(PikeError):
    """Over a rate limit or quota; ``retry_after_s`` says when to come back."""

    code = "rate_limited"
    status = 429


class ServerError(PikeError):
    """The server failed unexpectedly."""

    code = "internal"
    status = 500


class ServerUnavailable(PikeError):
    """The server could not be reached or did not answer in time."""

    code = "unavailable"
    status = 503


def _all_subclasses(cls: type[PikeError]) -> list[type[PikeError]]:
    out: list[type[PikeError]] = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_all_subclasses(sub))
    return out


#: machine code -> class, for the client to rebuild the server's error.
ERRORS_BY_CODE: dict[str, type[PikeError]] = {c.code: c for c in _all_subclasses(PikeError)}

_BY_STATUS: dict[int, type[PikeError]] = {
    401: NotAuthorized,
    403: Forbidden,
    404: NotFound,
    405: MethodNotAllowed,
    409: Conflict,
    413: PayloadTooLarge,
    422: InvalidInput,
    429: TooManyRequests,
    503: ServerUnavailable,
}


def error_from_payload(status: int, payload: Any) -> PikeError:
    """Rebuild the error a server answered with (falls back on the HTTP status)."""
    code = payload.get("code") if isinstance(payload, dict) else None
    detail = payload.get("detail") if isinstance(payload, dict) else None
    extra = (
        {k: v for k, v in payload.items() if k not in ("code", "detail")}
        if isinstance(payload, dict)
        else {}
    )
    cls = ERRORS_BY_CODE.get(code) if isinstance(code, str) else None
    if cls is None:
        cls = _BY_STATUS.get(status, ServerError if status >= 500 else PikeError)
    return cls(str(detail) if detail is not None else f"HTTP {status}", **extra)
