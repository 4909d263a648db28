"""Minimal 8-bit RGBA PNG writer (stdlib zlib only), atomic, for previews."""
from __future__ import annotations

import struct
import zlib

import numpy as np

from .atomic import atomic_write

def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] -> sRGB-encoded [0, 1] (the standard piecewise curve)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Inverse of linear_to_srgb."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def write_png(path: str, rgba: np.ndarray) -> None:
    """Write (H, W, 4) RGBA as an 8-bit PNG: float in [0, 1] (already display-encoded, straight alpha), or uint8
    as is."""
    img = rgba if rgba.dtype == np.uint8 else (np.clip(np.asarray(rgba, np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)
    h, w = img.shape[:2]
    rows = np.zeros((h, 1 + w * 4), np.uint8)   # each scanline: filter type 0, then the pixels
    rows[:, 1:] = img.reshape(h, w * 4)
    raw = rows.tobytes()

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 1)) + chunk(b"IEND", b""))   # level 1: 0.03 s at 1080p, 6: 0.07 s
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(png)
