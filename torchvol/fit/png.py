"""PNG files, read and written exactly: 8- and 16-bit grey, grey+alpha, RGB and RGBA.

Pillow (imageio's PNG reader) reduces 16-bit colour to 8 bits, so the dataset loader reads those
files here (numpy and zlib; docs/fitting.md says why no maintained library serves, and
``benchmarks/bench_png.py`` times this reader against the others). Errors are :class:`PNGError`,
which the loader reports with the file's name.
"""
import struct
import zlib
from pathlib import Path
from typing import Tuple

import numpy as np

__all__ = ["PNGError", "png_header", "decode_png", "encode_png", "CHANNELS"]


class PNGError(ValueError):
    """A file that is not a PNG this module decodes, or a corrupt one."""


SIGNATURE = b"\x89PNG\r\n\x1a\n"
CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> channels (3, palette, is not decoded here)


def png_header(data: bytes) -> Tuple[int, int, int, int, int]:
    """(width, height, bit depth, colour type, interlace) from a PNG's IHDR."""
    if len(data) < 33 or data[:8] != SIGNATURE or data[12:16] != b"IHDR":
        raise PNGError("not a PNG file (bad signature or header)")
    width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    return width, height, depth, ctype, interlace


def unfilter(rows: np.ndarray, bpp: int) -> np.ndarray:
    """Undo PNG row filters: `(H, 1 + W * bpp)` uint8 filtered rows -> `(H, W * bpp)` uint8.

    Each pixel depends on its left, upper and upper-left neighbours, so pixels are decoded an
    anti-diagonal (a wavefront) at a time, every filter type at once; the image is sheared so
    that each anti-diagonal is one contiguous slice.
    """
    kinds, raw = rows[:, 0], rows[:, 1:]
    if not kinds.any():
        return raw
    if kinds.max() > 4:
        raise ValueError(f"bad PNG filter type {int(kinds.max())}")
    height, width = raw.shape[0], raw.shape[1] // bpp
    diagonals = height + width - 1
    row, column = np.arange(height)[:, None], np.arange(width)[None, :]
    # sheared[t, r + 1] = pixel (r, t - r); row 0 and the cells off the image stay 0.
    sheared = np.zeros((diagonals, height + 1, bpp), np.int16)
    sheared[row + column, row + 1] = raw.reshape(height, width, bpp)
    out = np.zeros((diagonals + 1, height + 1, bpp), np.int16)  # out[t + 1] is diagonal t
    masks = [np.zeros((height + 1, 1), np.int16) for _ in range(5)]
    for kind in range(1, 5):
        masks[kind][1:, 0] = kinds == kind
    for t in range(diagonals):
        here = slice(max(0, t - width + 1) + 1, min(height - 1, t) + 2)  # rows r + 1
        up = slice(here.start - 1, here.stop - 1)
        a, b = out[t, here], out[t, up]  # left (r, i - 1), up (r - 1, i)
        c = out[t - 1, up] if t else np.zeros_like(a)  # upper-left (r - 1, i - 1)
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        predicted = masks[1][here] * a + masks[2][here] * b + masks[3][here] * ((a + b) >> 1) + masks[4][here] * paeth
        out[t + 1, here] = (sheared[t, here] + predicted) & 0xFF
    return out[row + column + 1, row + 1].astype(np.uint8).reshape(height, width * bpp)


def decode_png(path: Path) -> np.ndarray:
    """A non-interlaced 8- or 16-bit grey / grey+alpha / RGB / RGBA PNG -> `(H, W, C)` uint8 or uint16.

    Pillow (imageio's PNG reader) reduces 16-bit colour to 8 bits; this reads it exactly.
    """
    data = path.read_bytes()
    width, height, depth, ctype, interlace = png_header(data)
    if depth not in (8, 16) or ctype not in CHANNELS:
        raise PNGError(f"PNG of bit depth {depth} and colour type {ctype} is not decoded here")
    if interlace:
        raise PNGError("interlaced (Adam7) 16-bit colour PNGs are not supported: save it without interlacing")
    chunks, offset = [], 8
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset:offset + 8])
        body = data[offset + 8:offset + 8 + length]
        crc = data[offset + 8 + length:offset + 12 + length]
        if len(body) != length or len(crc) != 4 or zlib.crc32(kind + body) & 0xFFFFFFFF != struct.unpack(">I", crc)[0]:
            raise PNGError(f"corrupt PNG (chunk {kind!r} truncated or bad CRC)")
        if kind == b"IDAT":
            chunks.append(body)
        elif kind == b"IEND":
            break
        offset += 12 + length
    channels = CHANNELS[ctype]
    bpp = channels * depth // 8
    try:
        raw = zlib.decompress(b"".join(chunks))
    except zlib.error as error:
        raise PNGError(f"corrupt PNG image data: {error}") from error
    if len(raw) < height * (1 + width * bpp):
        raise PNGError("corrupt PNG: image data shorter than its header says")
    rows = np.frombuffer(raw, np.uint8, count=height * (1 + width * bpp)).reshape(height, 1 + width * bpp)
    try:
        pixels = unfilter(rows, bpp)
    except ValueError as error:
        raise PNGError(f"corrupt PNG: {error}") from error
    if depth == 16:
        pixels = np.ascontiguousarray(pixels).view(">u2").astype(np.uint16)
    return pixels.reshape(height, width, channels)


def encode_png(image: np.ndarray) -> bytes:
    """`(H, W)` / `(H, W, C)` uint8 or uint16, C in 1..4 -> PNG bytes (filter None, zlib level 6)."""
    image = image[..., None] if image.ndim == 2 else image
    height, width, channels = image.shape
    depth = 16 if image.dtype == np.uint16 else 8
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[channels]
    raw = np.ascontiguousarray(image.astype(">u2" if depth == 16 else np.uint8)).view(np.uint8).reshape(height, -1)
    raw = np.concatenate([np.zeros((height, 1), np.uint8), raw], axis=1)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, depth, ctype, 0, 0, 0)
    return (SIGNATURE + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + chunk(b"IEND", b""))
