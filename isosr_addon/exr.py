"""Multilayer EXR files that Blender reads as render passes (OpenEXR package); writes are atomic."""
from __future__ import annotations

import json
import os

import numpy as np

from .atomic import atomic_write
from .errors import IsoSRError

# Blender's own multilayer writer sets this attribute; its reader accepts files with it as multilayer.
BLENDER_MULTILAYER_ATTR = ("BlenderMultiChannel", "Blender V2.55.1 and newer")
META_KEY = "isosr"
# --exr-codec names -> OpenEXR's compression constants (scripts/bench_exr.py measures them; lossy ones marked).
# Not ZSTD: this OpenEXR writes it, Blender 5.0 and 5.3 fail to decode it ("corrupt chunk").
EXR_CODECS = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION", "zip": "ZIP_COMPRESSION",
              "piz": "PIZ_COMPRESSION", "pxr24": "PXR24_COMPRESSION", "b44": "B44_COMPRESSION",
              "dwaa": "DWAA_COMPRESSION", "dwab": "DWAB_COMPRESSION"}
LOSSY_CODECS = ("pxr24", "b44", "dwaa", "dwab")
# rle: lossless, 2.2x faster to write than zip for 1.5x the size (bench/exr_codecs.json); at 1080p the zip encode
# (0.5 s a frame, mostly the 32-bit Vector pass) is more than the rest of an animation frame (bench/e2e_1080.json)
DEFAULT_CODEC = "rle"


def write_exr(path: str, channels: dict[str, np.ndarray], meta: dict | None = None, codec: str = DEFAULT_CODEC) -> None:
    """Write (H, W) float32 or float16 (HALF) channels named `Layer.Pass.Channel` as one scanline EXR (codec: an
    EXR_CODECS name), metadata as JSON in the `isosr` header attribute. Written to a temporary file in the same
    folder, renamed."""
    import OpenEXR

    if OpenEXR.global_thread_count() == 0:   # compress scanline blocks on every core (measured 0.47 -> 0.33 s at 1080p)
        OpenEXR.set_global_thread_count(os.cpu_count() or 1)
    if codec not in EXR_CODECS:
        raise IsoSRError(f"unknown EXR codec {codec!r}; use one of {', '.join(EXR_CODECS)}")
    header = {"compression": getattr(OpenEXR, EXR_CODECS[codec]), "type": OpenEXR.scanlineimage,
              BLENDER_MULTILAYER_ATTR[0]: BLENDER_MULTILAYER_ATTR[1]}
    if meta:
        header[META_KEY] = json.dumps(meta, sort_keys=True, default=_jsonable)
    chans = {name: np.ascontiguousarray(arr, np.float16 if np.asarray(arr).dtype == np.float16 else np.float32)
             for name, arr in channels.items()}
    with atomic_write(path, ".exr") as tmp, OpenEXR.File(header, chans) as f:
        f.write(tmp)


def read_exr(path: str) -> tuple[dict[str, np.ndarray], dict]:
    """Channels (name -> (H, W) float32, every part merged) and the `isosr` metadata of an EXR file."""
    import OpenEXR

    if not os.path.exists(path):
        raise IsoSRError(f"EXR file not found: {path}")
    out: dict[str, np.ndarray] = {}
    meta: dict = {}
    with OpenEXR.File(path, separate_channels=True) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                out[name] = np.asarray(ch.pixels, np.float32)
            if META_KEY in part.header:
                meta = json.loads(part.header[META_KEY])
    return out, meta


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON-serialisable: {type(x)}")
