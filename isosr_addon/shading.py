"""Screen-space shading of the passes (Weiss et al.): Phong with one directional light times AO, over a background.

The one shading function: ground truth, classical baselines, network output, the training loss's torch twin
(training/nets.py) and the compositor node group all follow it. Camera space: x right, y up, z towards the eye;
the view direction is +z for every pixel (screen-space shading, as the paper's).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# What previews and an opaque film sit on when no background is chosen (mid-grey, reads in any viewer).
DEFAULT_BACKGROUND = (0.18, 0.18, 0.18)


@dataclass(frozen=True)
class Shading:
    """Parameters of `shade`, and their defaults for every front end (CLI, Blender settings, compositor group):
    camera-space light; background None = transparent film."""

    color: tuple = (0.8, 0.8, 0.8)
    ambient: float = 0.1
    diffuse: float = 0.9
    specular: float = 0.0
    shininess: float = 32.0
    ao_strength: float = 1.0
    light_dir: tuple = (0.0, 0.0, 1.0)
    background: tuple | None = None

    def __post_init__(self):
        from .errors import IsoSRError

        for name in ("ambient", "diffuse", "specular", "ao_strength", "shininess"):
            v = getattr(self, name)
            try:
                ok = math.isfinite(float(v)) and float(v) >= 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise IsoSRError(f"shading {name} must be a finite number >= 0, got {v}")
        if self.ao_strength > 1:
            raise IsoSRError(f"shading ao_strength must be from 0 to 1, got {self.ao_strength}")
        vectors = [("color", self.color), ("light_dir", self.light_dir)]
        if self.background is not None:
            vectors.append(("background", self.background))
        for name, v in vectors:
            try:
                ok = len(v) >= 3 and all(math.isfinite(float(x)) for x in v)
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise IsoSRError(f"shading {name} must be three finite numbers, got {tuple(v)}")
        if not any(float(x) for x in self.light_dir[:3]):
            raise IsoSRError("shading light_dir must not be zero (it is a direction)")

    def __call__(self, view_normal, coverage, ao) -> np.ndarray:
        return shade(view_normal, coverage, ao, color=self.color, ambient=self.ambient, diffuse=self.diffuse,
                     specular=self.specular, shininess=self.shininess, ao_strength=self.ao_strength,
                     light_dir=self.light_dir, background=self.background)


def shade(view_normal: np.ndarray, coverage: np.ndarray, ao: np.ndarray | None = None,
          color=Shading.color, ambient: float = Shading.ambient, diffuse: float = Shading.diffuse,
          specular: float = Shading.specular, shininess: float = Shading.shininess,
          ao_strength: float = Shading.ao_strength, light_dir=Shading.light_dir, background=None) -> np.ndarray:
    """(H, W, 4) float32 linear RGBA: premultiplied with alpha = coverage (Blender's Combined with a transparent
    film) when background is None, else opaque over the background RGB.

    view_normal (H, W, 3), coverage (H, W) in [0, 1], ao (H, W) or None; light_dir in camera space (default: a
    headlight). rgb = [(ambient + diffuse |n.l|) color + specular max(r.v, 0)^shininess] x
    (ao_strength ao + 1 - ao_strength), with n turned towards the viewer and r = l mirrored about n."""
    l = np.asarray(light_dir, np.float32)
    l = l / np.linalg.norm(l)
    n = np.asarray(view_normal, np.float32)
    ndl = n @ l
    intensity = (ambient + diffuse * np.abs(ndl))[..., None] * np.asarray(color, np.float32)
    if specular:
        facing = np.where(n[..., 2:3] < 0, -n, n)  # two-sided: the side the camera sees
        fdl = facing @ l
        r_z = 2.0 * fdl * facing[..., 2] - l[2]   # (r . v) with v = +z
        lit = (fdl > 0) * np.power(np.clip(r_z, 0.0, 1.0), shininess)   # no highlight from behind
        intensity = intensity + (specular * lit)[..., None]
    if ao is not None:
        intensity = intensity * (ao_strength * np.asarray(ao, np.float32) + (1.0 - ao_strength))[..., None]
    a = np.clip(np.asarray(coverage, np.float32), 0.0, 1.0)[..., None]
    rgb = intensity * a
    if background is None:
        return np.concatenate([rgb, a], -1).astype(np.float32)
    rgb = rgb + np.asarray(background, np.float32)[:3] * (1.0 - a)
    return np.concatenate([rgb, np.ones_like(a)], -1).astype(np.float32)
