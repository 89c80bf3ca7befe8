"""A dependency-free PNG encoder and decoder check (zlib + struct): 8-bit RGB, no interlace."""
from __future__ import annotations

import os
import struct
import zlib

import numpy as np

__all__ = ["encode_png", "write_png", "read_png"]

SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray) -> bytes:
    """The PNG file bytes of an (H, W, 3) uint8 RGB image (filter type 0 on every row)."""
    image = np.ascontiguousarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
        raise ValueError(f"image must be (H, W, 3) uint8 with H, W >= 1, got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    rows = np.concatenate([np.zeros((height, 1), np.uint8), image.reshape(height, width * 3)], axis=1)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit, truecolour
    return (SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
            + _chunk(b"IEND", b""))


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Writes `image` ((H, W, 3) uint8 RGB) as a PNG file."""
    with open(path, "wb") as handle:
        handle.write(encode_png(image))


def read_png(data: bytes) -> np.ndarray:
    """Decodes what `encode_png` writes (8-bit RGB, filter 0 only; checks signature, chunk CRCs and
    sizes) back to (H, W, 3) uint8. For tests; not a general PNG reader.

    Raises:
        ValueError: not such a PNG.
    """
    if data[:8] != SIGNATURE:
        raise ValueError("not a PNG: bad signature")
    pos, chunks = 8, {}
    while pos < len(data):
        (length,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"PNG chunk {kind!r}: bad CRC")
        chunks[kind] = chunks.get(kind, b"") + body
        pos += 12 + length
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", chunks[b"IHDR"])
    if (depth, colour, interlace) != (8, 2, 0):
        raise ValueError(f"only 8-bit RGB non-interlaced PNGs are read, got depth {depth} colour {colour}")
    raw = np.frombuffer(zlib.decompress(chunks[b"IDAT"]), np.uint8)
    if raw.size != height * (width * 3 + 1):
        raise ValueError("PNG image data has the wrong size")
    rows = raw.reshape(height, width * 3 + 1)
    if rows[:, 0].any():
        raise ValueError("only PNG filter type 0 is read")
    return rows[:, 1:].reshape(height, width, 3).copy()
