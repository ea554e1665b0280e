"""Cursor paging for the list routes: ``?limit=N&after=CURSOR``, the next page in a Link header.

The answer stays a plain JSON list (what every existing client reads); with ``limit`` it holds
at most N items, and when more may follow, ``Link: <...?after=K&limit=N>; rel="next"`` (RFC
8288) and ``X-Next-After: K`` say where the next page starts. The cursor is the last item's
key (an id, or a map version): keys only grow, so a page is stable under inserts made while a
client pages (a new item lands after every cursor handed out, on a later page), and nothing
that existed when paging began is skipped or shown twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Annotated, TypeVar

from fastapi import Query, Request, Response

from pike_server.schemas import MAX_ID

T = TypeVar("T")

#: the most items one page may hold
MAX_LIMIT = 1000

Limit = Annotated[int | None, Query(ge=1, le=MAX_LIMIT,
                                    description="at most this many items (then a Link "
                                                "header names the next page)")]
After = Annotated[int | None, Query(ge=0, le=MAX_ID,
                                    description="cursor: only items after this key (the "
                                                "X-Next-After of the previous page)")]


def fetch_size(limit: int | None) -> int | None:
    """How many items to ask the service for: one more than a page, to know if more follow."""
    return None if limit is None else limit + 1


def paged(request: Request, response: Response, items: Sequence[T], limit: int | None,
          key: Callable[[T], int]) -> list[T]:
    """The page of ``items`` (fetched with ``fetch_size``), with the next page's headers."""
    if limit is None or len(items) <= limit:
        return list(items)
    page = list(items[:limit])
    cursor = key(page[-1])
    nxt = request.url.include_query_params(after=cursor, limit=limit)
    response.headers["Link"] = f'<{nxt}>; rel="next"'
    response.headers["X-Next-After"] = str(cursor)
    return page
