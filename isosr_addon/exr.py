"""Multilayer EXR files that Blender reads as render passes (OpenEXR package); writes are atomic."""
from __future__ import annotations

import json
import os
import struct
import sys

import numba as nb
import numpy as np

from .atomic import atomic_write
from .errors import IsoSRError
from .kernels import NOGIL

# Blender's own multilayer writer sets this attribute; its reader accepts files with it as multilayer.
BLENDER_MULTILAYER_ATTR = ("BlenderMultiChannel", "Blender V2.55.1 and newer")
META_KEY = "isosr"
# --exr-codec names -> OpenEXR's compression constants (scripts/bench_exr.py measures them; lossy ones marked).
# Not ZSTD: this OpenEXR writes it, Blender 5.0 and 5.3 fail to decode it ("corrupt chunk").
EXR_CODECS = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION", "zips": "ZIPS_COMPRESSION", "zip": "ZIP_COMPRESSION",
              "piz": "PIZ_COMPRESSION", "pxr24": "PXR24_COMPRESSION", "b44": "B44_COMPRESSION",
              "dwaa": "DWAA_COMPRESSION", "dwab": "DWAB_COMPRESSION"}
LOSSY_CODECS = ("pxr24", "b44", "dwaa", "dwab")
# rle: lossless, 3x faster to write than zip for 1.5x the size (bench/exr_codecs.json); at 1080p the zip encode
# (0.5 s a frame, mostly the 32-bit Vector pass) is more than the rest of an animation frame (bench/e2e_1080.json)
DEFAULT_CODEC = "rle"


def header_strings(meta: dict | None) -> dict[str, str]:
    """The string attributes of our EXR header: Blender's multilayer marker, meta as JSON (if any)."""
    strings = {BLENDER_MULTILAYER_ATTR[0]: BLENDER_MULTILAYER_ATTR[1]}
    if meta:
        strings[META_KEY] = json.dumps(meta, sort_keys=True, default=_jsonable)
    return strings


def write_exr(path: str, channels: dict[str, np.ndarray], meta: dict | None = None, codec: str = DEFAULT_CODEC,
              openexr: bool = False) -> None:
    """Write (H, W) float32 or float16 (HALF) channels named `Layer.Pass.Channel` as one scanline EXR (codec: an
    EXR_CODECS name), metadata as JSON in the `isosr` header attribute. Written to a temporary file in the same
    folder, renamed. rle is encoded here (write_rle_exr), the other codecs by OpenEXR (every codec with
    openexr, which the tests and scripts/bench_exr.py compare with)."""
    if codec not in EXR_CODECS:
        raise IsoSRError(f"unknown EXR codec {codec!r}; use one of {', '.join(EXR_CODECS)}")
    strings = header_strings(meta)
    chans = {name: np.ascontiguousarray(arr, np.float16 if np.asarray(arr).dtype == np.float16 else np.float32)
             for name, arr in channels.items()}
    if codec in OWN_CODECS and not openexr and sys.byteorder == "little":   # the encoder copies native bytes
        with atomic_write(path, ".exr") as tmp, open(tmp, "wb") as f:
            write_rle_exr(f, chans, strings)
        return
    import OpenEXR

    if OpenEXR.global_thread_count() == 0:   # compress scanline blocks on every core (measured 0.47 -> 0.33 s at 1080p)
        OpenEXR.set_global_thread_count(os.cpu_count() or 1)
    header = {"compression": getattr(OpenEXR, EXR_CODECS[codec]), "type": OpenEXR.scanlineimage, **strings}
    with atomic_write(path, ".exr") as tmp, OpenEXR.File(header, dict(chans)) as f:   # File() replaces the values
        f.write(tmp)


# RLE (the default codec) is encoded here: OpenEXR's writer took 0.30 s (half) and 0.51 s (full precision) on a
# 1080p frame where this takes 0.16 and 0.24 s, the same bytes (bench/exr_codecs.json). Uncompressed, ours was no
# faster (1.0-1.1x OpenEXR's time in a run of that bench that also timed it), so `none` stays with OpenEXR.
OWN_CODECS = ("rle",)
_RLE = 1   # EXR compression id
_HALF, _FLOAT = 1, 2   # EXR pixel types
_MAX_SHORT_NAME = 31   # longer attribute or channel names need the long-names flag in the version field


def write_rle_exr(f, channels: dict[str, np.ndarray], strings: dict[str, str], band: int = 128) -> None:
    """Write into the seekable binary file f, from its start, a single-part scanline EXR of the (H, W)
    float16/float32 `channels` with string attributes `strings`, compressed with RLE: what OpenEXR writes for
    the same input, byte for byte (tested). Channels in name order, as the format stores them; a row that RLE
    would not shrink is stored raw. Encoded and written `band` rows at a time (memory: one band's chunks), the
    table of chunk offsets filled in last, as OpenEXR does."""
    names = sorted(channels)
    if not names:
        raise IsoSRError("an EXR file needs at least one channel")
    H, W = channels[names[0]].shape
    if H == 0 or W == 0 or any(channels[n].shape != (H, W) for n in names):
        raise IsoSRError(f"EXR channels must share one non-empty (H, W) size, got "
                         f"{sorted({channels[n].shape for n in names})}")
    is_half = np.array([channels[n].dtype == np.float16 for n in names])
    halves, half_slot = _planes([channels[n] for n, h in zip(names, is_half) if h], (H, W), np.uint16)
    fulls, full_slot = _planes([channels[n] for n, h in zip(names, is_half) if not h], (H, W), np.uint32)
    slot = np.empty(len(names), np.int64)
    slot[is_half], slot[~is_half] = half_slot, full_slot
    row_bytes = W * int(np.sum(np.where(is_half, 2, 4)))
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _HALF if h else _FLOAT, 0, 1, 1)
                      for n, h in zip(names, is_half)) + b"\0"
    window = struct.pack("<4i", 0, 0, W - 1, H - 1)
    attrs = {"channels": ("chlist", chlist), "compression": ("compression", bytes([_RLE])),
             "dataWindow": ("box2i", window), "displayWindow": ("box2i", window),
             "lineOrder": ("lineOrder", b"\0"), "pixelAspectRatio": ("float", struct.pack("<f", 1.0)),
             "screenWindowCenter": ("v2f", struct.pack("<2f", 0.0, 0.0)),
             "screenWindowWidth": ("float", struct.pack("<f", 1.0)), "type": ("string", b"scanlineimage"),
             **{k: ("string", v.encode()) for k, v in strings.items()}}
    long_names = max(len(n.encode()) for n in [*names, *attrs]) > _MAX_SHORT_NAME
    header = struct.pack("<4sI", b"\x76\x2f\x31\x01", 2 | (0x400 if long_names else 0)) + b"".join(
        k.encode() + b"\0" + t.encode() + b"\0" + struct.pack("<i", len(v)) + v
        for k, (t, v) in sorted(attrs.items(), key=lambda kv: kv[0].encode())) + b"\0"
    f.write(header + bytes(8 * H))
    offsets = np.empty(H, "<u8")
    chunks = np.empty((min(band, H), 8 + row_bytes), np.uint8)   # rle touches ~the bytes each row keeps
    packed = np.empty(chunks.size, np.uint8)   # one write a band: a write a row cost 0.05 s more at 1080p
    sizes = np.empty(len(chunks), np.int64)
    at = len(header) + 8 * H
    for y0 in range(0, H, band):
        n = min(band, H - y0)
        rle_chunks_kernel(halves, fulls, is_half, slot, y0, chunks[:n], sizes[:n])
        starts = np.concatenate([[0], np.cumsum(8 + sizes[:n])])
        offsets[y0:y0 + n] = at + starts[:-1]
        at += int(starts[-1])
        pack_rows_kernel(chunks[:n], starts, packed)
        f.write(packed[:starts[-1]])
    f.seek(len(header))
    f.write(offsets.tobytes())


def _planes(arrays: list[np.ndarray], shape: tuple[int, int], bits) -> tuple[np.ndarray, np.ndarray]:
    """((n, H, W) array of `bits` (uint16, uint32), (len(arrays),) int64): planes holding the (H, W) arrays and
    each one's index in them. Their common base where they all are planes of one C-contiguous (n, H, W) array
    (GBuffer.exr_channels builds them so), else a stack of copies; (1, 1, 1) zeros for no arrays."""
    if not arrays:
        return np.zeros((1, 1, 1), bits), np.zeros(0, np.int64)
    base = arrays[0].base
    if isinstance(base, np.ndarray) and base.ndim == 3 and base.shape[1:] == shape and base.flags.c_contiguous \
            and base.itemsize == np.dtype(bits).itemsize and all(a.base is base and a.flags.c_contiguous
                                                                 for a in arrays):
        offsets = np.array([a.ctypes.data - base.ctypes.data for a in arrays], np.int64)
        plane = base[0].nbytes
        if np.all(offsets % plane == 0) and np.all((0 <= offsets) & (offsets < base.nbytes)):
            return base.view(bits), offsets // plane
    return np.stack([a.view(bits) for a in arrays]), np.arange(len(arrays), dtype=np.int64)


@nb.njit(cache=True, inline="always")
def _has_zero_byte(w):
    """Whether any of the 8 bytes of uint64 w is 0."""
    return ((w - np.uint64(0x0101010101010101)) & ~w & np.uint64(0x8080808080808080)) != 0


@nb.njit(parallel=True, nogil=NOGIL, cache=True)
def rle_chunks_kernel(halves, fulls, is_half, slot, y0, chunks, sizes):
    """Row y0 + k of the EXR's pixel data as its chunk, into chunks[k, :8 + sizes[k]]: line number and byte count
    (int32, little-endian), then the channels' values in order, little-endian (halves: (n, H, W) uint16
    planes, fulls: (m, H, W) uint32, is_half/slot: each channel's stack and index in it), in OpenEXR's RLE
    (_rle_row) where that is shorter, else raw."""
    rows = chunks.shape[0]
    n_bytes = chunks.shape[1] - 8
    blocks = min(rows, 16)   # rows b, b + 16, ...: one set of scratch buffers per block, not per row
    for b in nb.prange(blocks):
        raw = np.empty(n_bytes, np.uint8)
        t = np.empty(n_bytes, np.uint8)
        z = np.ones((n_bytes + 15) // 8 * 8, np.uint8)
        enc = np.empty(n_bytes + 256, np.uint8)
        for k in range(b, rows, blocks):
            y = y0 + k
            _pack_row(y, halves, fulls, is_half, slot, raw)
            n = _rle_row(raw, t, z, enc)
            if n < n_bytes:
                chunks[k, 8:8 + n] = enc[:n]
            else:
                n = n_bytes
                chunks[k, 8:] = raw
            sizes[k] = n
            for i in range(4):
                chunks[k, i] = (y >> (8 * i)) & 0xFF
                chunks[k, 4 + i] = (n >> (8 * i)) & 0xFF


@nb.njit(parallel=True, nogil=NOGIL, cache=True)
def pack_rows_kernel(chunks, starts, out):
    """Row k of chunks, its first starts[k + 1] - starts[k] bytes, at out[starts[k]:]."""
    for k in nb.prange(chunks.shape[0]):
        out[starts[k]:starts[k + 1]] = chunks[k, :starts[k + 1] - starts[k]]


@nb.njit(cache=True)
def _pack_row(y, halves, fulls, is_half, slot, raw):
    """Row y of every channel, in order, into raw as its bytes: little-endian, the EXR's order, on the machines
    write_exr lets this run on."""
    p = 0
    for c in range(is_half.shape[0]):
        row = (halves[slot[c], y].view(np.uint8) if is_half[c] else fulls[slot[c], y].view(np.uint8))
        raw[p:p + row.shape[0]] = row
        p += row.shape[0]


@nb.njit(cache=True)
def _rle_row(raw, t, z, enc):
    """OpenEXR's RLE of the bytes raw (even length) into enc; returns its length, or one >= len(raw) where it
    would not be shorter. t, z: scratch of raw's length, z padded to whole words with ones."""
    n_bytes = raw.shape[0]
    half = n_bytes // 2
    # even bytes, then odd bytes, each the difference to the one before, offset by 128
    t[0] = raw[0]
    t[half] = raw[1] - raw[n_bytes - 2] + 128
    for i in range(1, half):
        t[i] = raw[2 * i] - raw[2 * i - 2] + 128
        t[half + i] = raw[2 * i + 1] - raw[2 * i - 1] + 128
    # z[i] == 0 where t[i:i + 3] are equal: a run starts there; elsewhere bytes are copied, up to 127 at a
    # time, until the next run (OpenEXR's rule, with the test for a run hoisted out of the scan). Both scans
    # step 8 bytes at a time where a word of z allows it (1.7x faster on a 1080p frame).
    for i in range(n_bytes - 2):
        z[i] = (t[i] ^ t[i + 1]) | (t[i + 1] ^ t[i + 2])
    z8 = z.view(np.uint64)
    n = 0
    s = 0
    while s < n_bytes and n < n_bytes:
        e = s + 1
        if z[s] == 0:   # (length - 1, byte) for 3 to 128 equal bytes
            v = t[s]
            stop = min(n_bytes, s + 128)
            while e < stop:
                if e & 7 == 0 and e + 8 <= stop and z8[e >> 3] == 0 and t[e] == v:
                    e += 8      # t[e] == v and no change in t[e:e + 10]
                elif t[e] == v:
                    e += 1
                else:
                    break
            enc[n] = e - s - 1
            enc[n + 1] = v
            n += 2
        else:           # (-length, bytes) for 1 to 127 others
            stop = min(n_bytes, s + 127)
            while e < stop:
                if e & 7 == 0 and e + 8 <= stop and not _has_zero_byte(z8[e >> 3]):
                    e += 8
                elif z[e] != 0:
                    e += 1
                else:
                    break
            enc[n] = 256 - (e - s)
            for k in range(e - s):
                enc[n + 1 + k] = t[s + k]
            n += 1 + e - s
        s = e
    return n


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
