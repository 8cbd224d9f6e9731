"""Salvage of a recording whose writer was killed: the RRD stream's framing, read up to the
last whole message."""

from __future__ import annotations


def complete_prefix(data: bytes) -> int:
    """Bytes of ``data`` that hold whole messages: after the 12-byte stream header, each
    message is a 16-byte header (kind, length: little-endian u64) and its payload. A file
    cut short by a killed writer ends in a partial message; this is where it starts."""
    pos = 12
    while pos + 16 <= len(data):
        length = int.from_bytes(data[pos + 8 : pos + 16], "little")
        if pos + 16 + length > len(data):
            break
        pos += 16 + length
    return pos
