"""The building map (``GET /api/v1/map``) as a cache that each new map version updates.

What a request costs:

- **Nothing new** (no version, no gateway change since the last answer, in this process or
  any other on the database): two small queries (the versions' count and highest id, the
  gateways' poses) and the answer rendered once, as bytes.
- **New versions**: only the new versions' rows are read (by id above the highest seen, or, when
  a version with a lower id committed late, the newest version of each place and author),
  only their places are prepared again (decoded, resampled, own part), and only the
  placements whose refinement reads changed cells are matched again (``merge.MergeMemo``).
  The building grid is painted again only in the windows of the places whose maps or
  placement changed (when the building's bounds stay), and so are its int8 cells and their
  base64 (only the 3-byte groups those windows' rows touch are encoded again); the JSON is
  the rest of the answer rendered, with that base64 spliced in. The answer is the one a
  merge from scratch gives (the tests compare them).

Memory: the cache holds each place's newest map per author (not its history), prepared once,
and the last answer (grid, its int8 cells, and its JSON). ``nbytes()`` counts all of it (in
``/metrics``, ``pike_map_cache_bytes``). Past ``max_bytes`` (``PIKE_MAP_CACHE_MAX_BYTES``) it
keeps only the answer and prepares every place again at the next change (a full merge):
slower, never larger.
"""

from __future__ import annotations

import base64
import logging
import math
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from pike_server.models import Gateway, MapVersion
from pike_server.schemas import BuildingMapPublic, PlaceOffset
from shared import merge
from shared.errors import NotFound
from shared.grid import OccupancyGrid

log = logging.getLogger(__name__)

#: (place id, author id): whose newest version counts
Source = tuple[int, int | None]
#: what the layout reads of a gateway
_GATEWAY_FIELDS = ("place_a", "place_b", "x", "y", "x_b", "y_b")


@dataclass
class Built:
    """The building map as last merged: the answer, its grid, its cells as int8 (what the
    answer's data encodes), and the answer's JSON."""

    public: BuildingMapPublic
    grid: OccupancyGrid
    body: bytes
    cells: np.ndarray


#: how the answer's JSON holds its data while the rest of it is rendered (only there: a quote
#: inside a JSON string is escaped)
_NO_DATA = b'"data":""'


def patch_base64(encoded: bytes, raw: bytes, spans: list[tuple[int, int]]) -> bytes:
    """``base64.b64encode(raw)``, given ``encoded`` (the encoding of a ``raw`` of the same
    length that differs from it only within ``spans``, [start, end) byte ranges): only the
    3-byte groups the spans touch are encoded again."""
    if not spans:
        return encoded
    out = bytearray(encoded)
    n = len(raw)
    for start, end in spans:
        a, e = start // 3 * 3, min(n, -(-end // 3) * 3)
        if e > a:
            out[a // 3 * 4:a // 3 * 4 + -(-(e - a) // 3) * 4] = base64.b64encode(raw[a:e])
    return bytes(out)


def _same(a: float, b: float) -> bool:
    """The same float, to its sign (0.0 and -0.0 are written apart)."""
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def render(public: BuildingMapPublic, data: bytes) -> bytes:
    """``public.model_dump_json()`` (whose ``data`` is ``data``, base64) as bytes, the big
    string spliced in rather than serialised (base64 needs no escaping in JSON)."""
    head = public.model_copy(update={"data": ""}).model_dump_json().encode()
    at = head.index(_NO_DATA) + len(_NO_DATA) - 1
    return b"".join((head[:at], data, head[at:]))


@dataclass
class _Newest:
    """The newest version of one place by one author."""

    id: int
    version: int
    #: the author's first version of the place (orders a place's authors as a full merge does)
    first: int
    #: the version at the library's resolution, or why it is left out
    grid: OccupancyGrid | None = None
    problem: str | None = None


@dataclass
class CacheStats:
    """What the cache did, for /metrics and tests."""

    hits: int = 0
    merges: int = 0
    full_merges: int = 0
    versions_read: int = 0
    refines: int = 0
    reused: int = 0
    trimmed: int = 0
    #: times every version's metadata was read again (a lower id committed late)
    rescans: int = 0
    #: refinements skipped because the cells they read had not changed
    same_cells: int = 0
    #: merges that patched the last building map's cells (not painted whole)
    patched: int = 0


class BuildingMapCache:
    """See the module docstring. Thread-safe: one merge at a time; answers are shared."""

    def __init__(self, sessions: Callable[[], Session], resolution_m: float, max_cells: int,
                 max_bytes: int, decode: Callable[[MapVersion], OccupancyGrid],
                 outside: Callable[[OccupancyGrid], str | None]) -> None:
        self._sessions = sessions
        self.resolution_m = resolution_m
        self.max_cells = max_cells
        self.max_bytes = max_bytes
        self._decode = decode
        self._outside = outside
        self._lock = threading.Lock()
        self._refine = merge.refine_by_matching()
        self._memo = merge.MergeMemo()
        self._newest: dict[Source, _Newest] = {}
        #: the versions folded in: how many, and the highest id
        self._count = 0
        self._max_id = 0
        self._gateways: list[tuple[Any, ...]] | None = None
        self._built: Built | None = None
        #: each place's offset in the last answer
        self._offsets: dict[int, PlaceOffset] = {}
        self.stats = CacheStats()
        #: ``nbytes()`` as of the last merge (what /metrics reads, without the lock)
        self.bytes_held = 0

    # --- the answer ----------------------------------------------------------------------------
    def get(self) -> Built:
        """The building map as of now (NotFound while no place has a usable map)."""
        with self._lock:
            with self._sessions() as s:
                count, max_id = s.execute(
                    select(func.count(MapVersion.id), func.max(MapVersion.id))).one()
                gateways = [tuple(r) for r in s.execute(
                    select(*(getattr(Gateway, f) for f in _GATEWAY_FIELDS))
                    .order_by(Gateway.id))]
                if not count:
                    raise NotFound("no place has a map yet")
                changed = self._read_new(s, int(count), int(max_id))
            if self._built is not None and not changed and gateways == self._gateways:
                self.stats.hits += 1
                return self._built
            self._gateways = gateways
            self._built = self._merge([dict(zip(_GATEWAY_FIELDS, g, strict=True))
                                       for g in gateways])
            self.bytes_held = self.nbytes()
            if self.bytes_held > self.max_bytes:
                self._trim()
                self.bytes_held = self.nbytes()
            return self._built

    def nbytes(self) -> int:
        """Bytes of map data the cache holds: prepared maps, the last grid and its JSON
        (call it under the lock, or when nothing merges)."""
        held: dict[int, OccupancyGrid] = {}
        for n in self._newest.values():
            if n.grid is not None:
                held[id(n.grid)] = n.grid
        for _key, grids, part in self._memo.prepared.values():
            for g in (*grids, part):
                held[id(g)] = g
        total = sum(int(g.data.nbytes) for g in held.values())
        if self._built is not None:
            total += (int(self._built.grid.data.nbytes) + int(self._built.cells.nbytes)
                      + len(self._built.body))
        return total

    # --- reading what is new -------------------------------------------------------------------
    def _read_new(self, s: Session, count: int, max_id: int) -> bool:
        """Fold in the versions not seen yet; whether any newest version changed."""
        if count == self._count and max_id == self._max_id:
            return False
        meta = select(MapVersion.id, MapVersion.place_id, MapVersion.author_id,
                      MapVersion.version).order_by(MapVersion.id)
        rows = s.execute(meta.where(MapVersion.id > self._max_id)).all()
        top = max((int(r.id) for r in rows), default=self._max_id)
        if top == max_id and self._count + len(rows) == count:
            # what the count just read says of the versions up to the highest id: the rows
            # folded and these are all of them (a version that commits later, with a lower
            # id, shows in the next read's count)
            upto = count
        else:
            upto = int(s.scalar(select(func.count(MapVersion.id))
                                .where(MapVersion.id <= top)) or 0)
        if self._count + len(rows) != upto:
            # a version with a lower id than one seen committed later: every place's newest
            # per author again (metadata only; folding a version twice changes nothing)
            rows = s.execute(meta).all()
            top, upto = max(int(r.id) for r in rows), len(rows)
            self.stats.rescans += 1
        changed: list[Source] = []
        for r in rows:
            src = (int(r.place_id), r.author_id)
            old = self._newest.get(src)
            if old is not None and old.version >= r.version:
                continue
            first = old.first if old is not None else int(r.version)
            self._newest[src] = _Newest(int(r.id), int(r.version), first)
            changed.append(src)
        self._count, self._max_id = upto, top
        todo = {self._newest[src].id: src for src in changed}
        for m in s.scalars(select(MapVersion).where(MapVersion.id.in_(list(todo)))):
            self._prepare(self._newest[todo[m.id]], m)
        self.stats.versions_read += len(todo)
        return bool(todo)

    def _prepare(self, n: _Newest, m: MapVersion) -> None:
        try:
            grid = merge.resample(self._decode(m), self.resolution_m)
        except (ValueError, zlib.error) as exc:
            n.problem = f"place {m.place_id} version {m.version} cannot be read: {exc}"
            return
        reason = self._outside(grid)
        if reason:
            n.problem = f"place {m.place_id} version {m.version}: {reason}"
        else:
            n.grid = grid

    def _reload_all(self) -> None:
        """Prepare every newest version again (after the cache let go of them)."""
        with self._sessions() as s:
            ids = {n.id: n for n in self._newest.values() if n.grid is None and not n.problem}
            for m in s.scalars(select(MapVersion).where(MapVersion.id.in_(list(ids)))):
                self._prepare(ids[m.id], m)
            self.stats.versions_read += len(ids)

    # --- merging -------------------------------------------------------------------------------
    def _merge(self, gateways: list[dict[str, Any]]) -> Built:
        if any(n.grid is None and not n.problem for n in self._newest.values()):
            self._reload_all()
            self.stats.full_merges += 1
        self.stats.merges += 1
        per_place: dict[int, list[OccupancyGrid]] = {}
        keys: dict[int, tuple[int, ...]] = {}
        versions: dict[int, int] = {}
        warnings: dict[int, str] = {}
        # a place's authors in the order of their first version (as a full merge takes them)
        for (pid, _author), n in sorted(self._newest.items(), key=lambda kv: (kv[0][0],
                                                                             kv[1].first)):
            if pid in warnings:
                continue
            if n.grid is None:
                warnings[pid] = n.problem or f"place {pid} version {n.version} is not prepared"
                continue
            per_place.setdefault(pid, []).append(n.grid)
            keys[pid] = (*keys.get(pid, ()), n.id)
            versions[pid] = max(versions.get(pid, 0), n.version)
        for pid in warnings:
            per_place.pop(pid, None)
        if not per_place:
            raise NotFound("no place has a usable map: " + "; ".join(warnings.values()))
        root = min(per_place)
        memo = self._memo
        before = (memo.refines, memo.reused, memo.same_cells, memo.patched)
        merged = merge.merge_building(per_place, gateways, root, self._refine, self.resolution_m,
                                      self.max_cells, memo=memo, keys=keys)
        self.stats.refines += memo.refines - before[0]
        self.stats.reused += memo.reused - before[1]
        self.stats.same_cells += memo.same_cells - before[2]
        self.stats.patched += memo.patched - before[3]
        warnings.update(merged.left_out)
        for why in warnings.values():
            log.warning("building map: %s", why)
        grid = merged.grid
        last = self._built
        if (merged.changed is not None and last is not None
                and last.grid.data is merged.since):
            # only these windows of the grid changed: only they are converted and encoded
            # again (each window's rows as one span of the row-major cells)
            cells = last.cells.copy()
            spans = []
            for r0, r1, c0, c1 in merged.changed:
                cells[r0:r1, c0:c1] = OccupancyGrid(grid.data[r0:r1, c0:c1]).to_int8()
                if r1 > r0 and c1 > c0:
                    spans.append((r0 * grid.cols + c0, (r1 - 1) * grid.cols + c1))
            data = patch_base64(last.public.data.encode("ascii"), cells.tobytes(), spans)
        else:
            cells = grid.to_int8()
            data = base64.b64encode(cells.tobytes())
        places = []
        for pid, (ox, oy) in sorted(merged.offsets.items()):
            # a place laid as last time keeps its object (answers never change them)
            off = self._offsets.get(pid)
            if (off is None or off.version != versions[pid] or not _same(off.x, ox)
                    or not _same(off.y, oy)):
                off = self._offsets[pid] = PlaceOffset(place_id=pid, version=versions[pid],
                                                       x=ox, y=oy)
            places.append(off)
        public = BuildingMapPublic(
            root_place=root,
            places=places,
            resolution=grid.resolution_m,
            origin=[grid.origin[0], grid.origin[1], 0.0],
            width=grid.cols,
            height=grid.rows,
            data=data.decode("ascii"),
            left_out=sorted(warnings),
            warnings=[warnings[pid] for pid in sorted(warnings)],
        )
        return Built(public, grid, render(public, data), cells)

    def reset(self) -> None:
        """Forget everything (the next answer is merged from scratch)."""
        with self._lock:
            self._memo = merge.MergeMemo()
            self._newest.clear()
            self._count = self._max_id = 0
            self._gateways = self._built = None
            self._offsets.clear()
            self.bytes_held = 0

    def _trim(self) -> None:
        """Past the budget, let go of the prepared maps (the next change merges in full)."""
        self._memo.clear()
        for n in self._newest.values():
            n.grid = None
        self.stats.trimmed += 1
        log.warning("building map cache over %d bytes: prepared maps dropped (the next new "
                    "version merges every place again)", self.max_bytes)
