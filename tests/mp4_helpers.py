"""Rewriting the timing tables of MP4 files that OpenCV wrote (variable-frame-rate test videos)."""

from __future__ import annotations

import struct
from pathlib import Path


def boxes_to(data: bytes, names: list[str]) -> list[tuple[int, int]]:
    """(offset, size) of each ISO-BMFF box along the path ``names`` (e.g. moov/trak/.../stts)."""
    out, start, end = [], 0, len(data)
    for name in names:
        i = start
        while i < end:
            size, kind = struct.unpack(">I4s", data[i : i + 8])
            if kind == name.encode():
                break
            i += size
        else:
            raise AssertionError(f"no box {name!r}")
        out.append((i, size))
        start, end = i + 8, i + size
    return out


def retime_mp4(path: Path, deltas: list[int], ctts: list[int] | None = None) -> None:
    """Rewrite the sample durations (``stts``, media time units) of an MP4's only track, and optionally add
    composition offsets (``ctts`` version 1): a variable-frame-rate or broken-timestamp file, same frames.

    OpenCV's muxer writes ``moov`` after ``mdat``, so only the sizes of the enclosing boxes change.
    """
    data = bytearray(path.read_bytes())
    chain = boxes_to(bytes(data), ["moov", "trak", "mdia", "minf", "stbl", "stts"])
    assert chain[0][0] > boxes_to(bytes(data), ["mdat"])[0][0], "moov before mdat: chunk offsets would move"
    off, size = chain[-1]
    body = struct.pack(">I", len(deltas)) + b"".join(struct.pack(">II", 1, d) for d in deltas)
    new = struct.pack(">I4s", 12 + len(body), b"stts") + b"\0\0\0\0" + body
    if ctts is not None:
        cbody = struct.pack(">I", len(ctts)) + b"".join(struct.pack(">Ii", 1, c) for c in ctts)
        new += struct.pack(">I4s", 12 + len(cbody), b"ctts") + b"\1\0\0\0" + cbody
    for o, s in chain[:-1]:
        struct.pack_into(">I", data, o, s + len(new) - size)
    data[off : off + size] = new
    path.write_bytes(bytes(data))


def media_timescale(path: Path) -> int:
    data = path.read_bytes()
    off, _ = boxes_to(data, ["moov", "trak", "mdia", "mdhd"])[-1]
    return struct.unpack(">I", data[off + 20 : off + 24])[0]  # version 0 mdhd
