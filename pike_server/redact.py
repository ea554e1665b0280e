"""No secret in a log line: keys and tokens masked in every log record, wherever they appear.

Installed by ``create_app`` for every logger of the process, so the lines uvicorn prints for
requests (``GET /path?token=...``, ``"WebSocket /api/v1/events?token=..." [accepted]``) and
any other never carry a secret, even from a client that puts one in a URL.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from typing import Any

#: query parameters whose values are secrets, whatever the route
_SECRET_PARAM = re.compile(
    r"([?&;][^=&\s\"']*(?:token|key|secret|password|passwd|auth)[^=&\s\"']*=)[^&\s\"']*",
    re.IGNORECASE,
)
#: PIKE's own key and token shapes (operator, fleet, agent)
_PIKE_SECRET = re.compile(r"\bpk[aof]_[A-Za-z0-9_\-]{8,}")
#: a bearer credential written out in full
_BEARER = re.compile(r"(Bearer\s+)[^\s\"',]+", re.IGNORECASE)
MASK = "***"


def redact(text: str, known: frozenset[str] = frozenset()) -> str:
    """``text`` with every secret it holds masked."""
    for secret in known:
        if secret in text:
            text = text.replace(secret, MASK)
    text = _SECRET_PARAM.sub(lambda m: m.group(1) + MASK, text)
    text = _BEARER.sub(lambda m: m.group(1) + MASK, text)
    return _PIKE_SECRET.sub(MASK, text)


class _Redactor:
    """A log-record factory around the one it replaces: each record's message is formatted
    and masked as the record is made, so every handler (uvicorn's, a file, a test's capture)
    only ever sees the masked text."""

    def __init__(self, inner: Callable[..., logging.LogRecord]) -> None:
        self.inner = inner
        self.known: frozenset[str] = frozenset()

    def __call__(self, *args: Any, **kwargs: Any) -> logging.LogRecord:
        record = self.inner(*args, **kwargs)
        try:
            message = record.getMessage()
        except Exception:  # a message that does not fit its args: logging reports it later
            return record
        clean = redact(message, self.known)
        if clean != message:
            record.msg, record.args = clean, None
        return record


def install(*secrets: str) -> None:
    """Mask secrets in every log record this process makes from now on (once per process;
    ``secrets``: exact strings to mask as well, such as configured keys of any shape)."""
    factory = logging.getLogRecordFactory()
    if not isinstance(factory, _Redactor):
        factory = _Redactor(factory)
        logging.setLogRecordFactory(factory)
    factory.known = factory.known | {s for s in secrets if len(s) >= 8}
