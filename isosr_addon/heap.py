"""The C heap of a process that renders frame after frame (the CLI's, a cluster worker's, the benches'): stdlib
only, so the CLI can call it before numpy loads.

Every frame allocates and frees the same full-frame arrays (a 1080p G-buffer alone is ~100 MB). glibc's malloc
maps arrays above its threshold (at most 32 MB, raised as they are freed) freshly from the kernel and returns
freed memory above its trim threshold, so each frame faults its pages in again, which a virtual machine makes
dear. Serving them from a heap that keeps freed memory made `--sr ao`'s frame at 1080p ~7% faster here
(vtk_neghip, frames 9-32 of bench_ao's orbit, in-process, three alternating pairs of processes with and without:
0.279 / 0.269 / 0.247 s against 0.260 / 0.251 / 0.225 s; ad hoc). Blender is not changed: its host decides.
"""
from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3   # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 1 << 28   # bytes: arrays below come from the heap (a 4K frame's largest pass is ~130 MB)
TRIM_THRESHOLD = 1 << 30   # bytes of freed memory the heap keeps at its top


def keep_frame_memory() -> bool:
    """Let glibc's malloc serve a frame's arrays from its heap and keep them when freed, for the next frame.
    Returns whether it applied (False off glibc: nothing changes)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):   # musl and others: their malloc, their policy
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
