"""Atomic file writes: write next to the target, then rename, so a crash or cancel never leaves half a file."""
from __future__ import annotations

import json
import os


def temp_path(path: str) -> str:
    """A hidden temporary name in the target's folder (same filesystem, so os.replace is atomic)."""
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{name}.tmp{os.getpid()}")


def write_json_atomic(path: str, doc, indent: int = 1) -> None:
    tmp = temp_path(path)
    try:
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=indent)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
