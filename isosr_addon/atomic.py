"""Atomic file writes: write next to the target, then rename, so a crash or cancel never leaves half a file."""
from __future__ import annotations

import json
import os
from contextlib import contextmanager


def temp_path(path: str, suffix: str = "") -> str:
    """A hidden temporary name in the target's folder (same filesystem, so os.replace is atomic); `suffix` for
    writers that insist on an extension (.exr, .npz, .onnx)."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{name}.tmp{os.getpid()}{suffix}")


@contextmanager
def atomic_write(path: str, suffix: str = ""):
    """`with atomic_write(path) as tmp:` write to tmp; on success it replaces `path`, on any error it is removed."""
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_json_atomic(path: str, doc, indent: int = 1) -> None:
    with atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(doc, f, indent=indent)
        f.write("\n")


def write_text_atomic(path: str, text: str) -> None:
    with atomic_write(path) as tmp, open(tmp, "w") as f:
        f.write(text)
