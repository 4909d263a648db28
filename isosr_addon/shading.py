"""Screen-space shading of the passes: headlight Lambert (two-sided, as in Weiss et al.) times AO."""
from __future__ import annotations

import numpy as np


def shade(view_normal: np.ndarray, coverage: np.ndarray, ao: np.ndarray | None = None,
          color=(0.8, 0.8, 0.8), ambient: float = 0.1, diffuse: float = 0.9, ao_strength: float = 1.0,
          light_dir=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(H, W, 4) float32 premultiplied linear RGBA (Blender's Combined with a transparent film).

    view_normal (H, W, 3) camera space, coverage (H, W) in [0, 1], ao (H, W) or None; light_dir in camera
    space (default: a headlight); colour = (ambient + diffuse * |n . l|) * color * (ao_strength*ao + 1 - ao_strength)."""
    l = np.asarray(light_dir, np.float32)
    l = l / np.linalg.norm(l)
    ndl = np.abs(np.asarray(view_normal, np.float32) @ l)
    intensity = ambient + diffuse * ndl
    if ao is not None:
        intensity = intensity * (ao_strength * np.asarray(ao, np.float32) + (1.0 - ao_strength))
    a = np.clip(np.asarray(coverage, np.float32), 0.0, 1.0)
    rgb = intensity[..., None] * np.asarray(color, np.float32) * a[..., None]
    return np.concatenate([rgb, a[..., None]], -1).astype(np.float32)
