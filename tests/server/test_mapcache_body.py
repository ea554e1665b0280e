"""The building map's body, kept per answer (``pike_server/mapcache.py``): the base64 of its
cells patched where they changed is the encoding of the new cells (``base64.b64encode``, the
reference), and the JSON with that base64 spliced in is what pydantic writes for the answer."""

from __future__ import annotations

import base64
import random

from pike_server.mapcache import patch_base64, render
from pike_server.schemas import BuildingMapPublic, PlaceOffset


def test_patched_base64_is_the_encoding_of_the_new_bytes() -> None:
    rng = random.Random(5)
    for _ in range(500):
        n = rng.randrange(0, 200)
        old = bytearray(rng.randbytes(n))
        new = bytearray(old)
        spans = []
        for _ in range(rng.randrange(0, 4)):
            if not n:
                break
            a = rng.randrange(n)
            e = rng.randrange(a, n + 1)
            new[a:e] = rng.randbytes(e - a)
            # a span may reach past what changed; it never leaves out a change
            spans.append((max(0, a - rng.randrange(3)), min(n, e + rng.randrange(3))))
        got = patch_base64(base64.b64encode(bytes(old)), bytes(new), spans)
        assert got == base64.b64encode(bytes(new)), (n, spans)


def test_patching_with_no_span_keeps_the_encoding() -> None:
    enc = base64.b64encode(b"\x01\x02\x03\x04")
    assert patch_base64(enc, b"\x01\x02\x03\x04", []) is enc


def test_render_writes_what_pydantic_writes() -> None:
    cells = bytes(range(256)) * 3 + b"\xff"  # every byte value, and a padded end
    data = base64.b64encode(cells)
    for warnings in ([], ['place 7: "data":"" in a quoted reason', "one\nline\\two"]):
        public = BuildingMapPublic(
            root_place=3,
            places=[PlaceOffset(place_id=3, version=2, x=0.0, y=-0.0),
                    PlaceOffset(place_id=7, version=1, x=4.1, y=1e-17)],
            resolution=0.1, origin=[-2.1, -0.0, 0.0], width=33, height=7 * 3 + 2,
            data=data.decode("ascii"), left_out=[7] * len(warnings[:1]), warnings=warnings)
        assert render(public, data) == public.model_dump_json().encode()
