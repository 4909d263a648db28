"""Screen-space shading of the passes (Weiss et al.): Phong with one directional light times AO, over a background.

The one shading function: ground truth, classical baselines, network output, the training loss's torch twin
(training/nets.py) and the compositor node group all follow it. Camera space: x right, y up, z towards the eye;
the view direction is +z for every pixel (screen-space shading, as the paper's).

With scene lights (`Light`, a Blender scene's Sun, Point, Spot and Area lights) the camera-space light is
replaced by them: each adds diffuse E c max(n.l, 0) (and specular) with n turned towards the camera, l towards
the light, c its colour and E its irradiance: a sun's strength (W/m^2), or power / (4 pi d^2) for a point light
(an area light counts as a point light; a spot is a point light inside its cone, Blender's blend as a smoothstep).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# What previews and an opaque film sit on when no background is chosen (mid-grey, reads in any viewer).
DEFAULT_BACKGROUND = (0.18, 0.18, 0.18)


LIGHT_KINDS = ("sun", "point", "spot", "area")


@dataclass(frozen=True)
class Light:
    """A scene light in world space; strength: W/m^2 for a sun, power in W otherwise; direction: where the light
    travels (sun, spot); spot_size: full cone angle (radians); spot_blend in [0, 1]."""

    kind: str = "sun"
    color: tuple = (1.0, 1.0, 1.0)
    strength: float = 1.0
    direction: tuple = (0.0, 0.0, -1.0)
    position: tuple = (0.0, 0.0, 0.0)
    spot_size: float = math.pi / 4
    spot_blend: float = 0.15

    def __post_init__(self):
        from .errors import IsoSRError

        if self.kind not in LIGHT_KINDS:
            raise IsoSRError(f"unknown light kind {self.kind!r}; use one of {', '.join(LIGHT_KINDS)}")
        vals = [*self.color, self.strength, *self.direction, *self.position, self.spot_size, self.spot_blend]
        if len(vals) != 12 or not all(math.isfinite(float(v)) for v in vals):
            raise IsoSRError(f"light values must be finite numbers, got {self}")
        if self.kind in ("sun", "spot") and not any(float(x) for x in self.direction):
            raise IsoSRError("a sun or spot light needs a non-zero direction")

    def incident(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(unit direction towards the light (..., 3), irradiance (...)) at world points (..., 3)."""
        if self.kind == "sun":
            d = -np.asarray(self.direction, np.float64)
            l = np.broadcast_to(d / np.linalg.norm(d), points.shape)
            return l, np.full(points.shape[:-1], float(self.strength))
        v = np.asarray(self.position, np.float64) - points
        d2 = np.maximum((v * v).sum(-1), 1e-30)
        l = v / np.sqrt(d2)[..., None]
        e = float(self.strength) / (4.0 * math.pi * d2)
        if self.kind == "spot":
            axis = np.asarray(self.direction, np.float64)
            cos_a = -(l @ (axis / np.linalg.norm(axis)))
            cos_half = math.cos(0.5 * self.spot_size)
            t = np.clip((cos_a - cos_half) / max(self.spot_blend * (1.0 - cos_half), 1e-12), 0.0, 1.0)
            e = e * (t * t * (3.0 - 2.0 * t)) if self.spot_blend > 0 else e * (cos_a >= cos_half)
        return l, e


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
    lights: tuple = ()      # scene lights (Light): when given, they replace light_dir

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

    def __call__(self, view_normal, coverage, ao, color=None) -> np.ndarray:
        """shade() with these settings and the camera-space light; color: per-pixel (H, W, 3) instead of
        self.color."""
        return shade(view_normal, coverage, ao, color=self.color if color is None else color, ambient=self.ambient,
                     diffuse=self.diffuse, specular=self.specular, shininess=self.shininess,
                     ao_strength=self.ao_strength, light_dir=self.light_dir, background=self.background)

    def frame(self, g, camera) -> np.ndarray:
        """The Combined of a G-buffer (passes.GBuffer) seen by camera: its DiffCol as the colour where the scene
        has colours, the scene lights (world space) where given, else the camera-space light; the uncovered pixels
        are the film's."""
        if not self.lights:   # one pass over the frame: shade() leaves the uncovered pixels to the film
            return self(g.view_normal, g.coverage, g.ao, g.diffuse_color)
        # The lights' numpy arithmetic runs on the covered pixels only, gathered by flat index (several times
        # faster than by the boolean mask); finish() then gives the uncovered pixels the film.
        hit = g.coverage > 0
        idx = np.flatnonzero(hit)
        n = hit.size
        pick = lambda a: np.asarray(a).reshape((n,) + np.shape(a)[2:])[idx]
        pos = g.position if g.position is not None else camera.points_at_depth(g.depth, hit)
        color = self.color if g.diffuse_color is None else pick(g.diffuse_color)
        intensity = np.zeros((n, 3))
        intensity[idx] = self._lit(pick(g.normal), pick(pos), color, camera)
        return finish(intensity.reshape(g.shape + (3,)), g.coverage, g.ao, self.ao_strength, self.background)

    def _lit(self, normal, pos, color, camera) -> np.ndarray:
        """(..., 3) float64 lit colour of world normals and points (..., 3) under the scene lights (before AO
        and the film)."""
        shape = np.shape(normal)[:-1]
        pos = np.asarray(pos, np.float64)
        n = np.asarray(normal, np.float64)
        v = np.asarray(camera.position, np.float64) - pos
        v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-30)
        n = np.where(((n * v).sum(-1) < 0)[..., None], -n, n)   # two-sided: the side the camera sees
        lit = np.zeros(shape + (3,))
        spec = np.zeros(shape + (3,))
        for light in self.lights:
            l, e = light.incident(pos)
            ndl = (n * l).sum(-1)
            ec = (e * (ndl > 0))[..., None] * np.asarray(light.color, np.float64)
            lit += ec * ndl[..., None]
            if self.specular:
                rdv = (2.0 * ndl[..., None] * n - l) * v
                spec += ec * np.power(np.clip(rdv.sum(-1), 0.0, 1.0), self.shininess)[..., None]
        return (self.ambient + self.diffuse * lit) * np.asarray(color, np.float64) + self.specular * spec


def shade(view_normal: np.ndarray, coverage: np.ndarray, ao: np.ndarray | None = None,
          color=Shading.color, ambient: float = Shading.ambient, diffuse: float = Shading.diffuse,
          specular: float = Shading.specular, shininess: float = Shading.shininess,
          ao_strength: float = Shading.ao_strength, light_dir=Shading.light_dir, background=None) -> np.ndarray:
    """(H, W, 4) float32 linear RGBA: premultiplied with alpha = coverage (Blender's Combined with a transparent
    film) when background is None, else opaque over the background RGB.

    view_normal (H, W, 3), coverage (H, W) in [0, 1], ao (H, W) or None; color RGB or (H, W, 3); light_dir in camera space (default: a
    headlight). rgb = [(ambient + diffuse |n.l|) color + specular max(r.v, 0)^shininess] x
    (ao_strength ao + 1 - ao_strength), with n turned towards the viewer and r = l mirrored about n."""
    from .kernels import shade_kernel

    l = np.asarray(light_dir, np.float64)[:3]
    cov, n = _pixels(coverage, view_normal)
    out = np.empty((cov.size, 4), np.float32)
    col = np.asarray(color, np.float32)
    col = np.ascontiguousarray(col[:3][None] if col.ndim == 1 else col.reshape(cov.size, 3))   # one, or per pixel
    shade_kernel(n, cov, *_ao(ao, cov), col, float(ambient), float(diffuse),
                 float(specular), float(shininess), float(ao_strength), l / np.linalg.norm(l),
                 *_background(background), out)
    return out.reshape(np.shape(coverage) + (4,))


def _pixels(coverage, vectors) -> tuple[np.ndarray, np.ndarray]:
    """coverage as (N,) float32 and its pixels' (..., 3) vectors as (N, 3) float32, contiguous (the kernels'
    layout)."""
    cov = np.ascontiguousarray(np.asarray(coverage, np.float32).reshape(-1))
    return cov, np.ascontiguousarray(np.asarray(vectors, np.float32).reshape(cov.size, 3))


def _ao(ao, cov: np.ndarray) -> tuple[np.ndarray, bool]:
    return (cov, False) if ao is None else (np.ascontiguousarray(np.asarray(ao, np.float32).reshape(-1)), True)


def _background(background) -> tuple[np.ndarray, bool]:
    if background is None:
        return np.zeros(3, np.float64), False
    return np.asarray(background, np.float64)[:3], True


def finish(intensity: np.ndarray, coverage: np.ndarray, ao: np.ndarray | None, ao_strength: float,
           background) -> np.ndarray:
    """shade's last step: (H, W, 3) lit colour times AO, premultiplied by coverage, over the background."""
    from .kernels import finish_kernel

    cov, rgb = _pixels(coverage, intensity)
    out = np.empty((cov.size, 4), np.float32)
    finish_kernel(rgb, cov, *_ao(ao, cov), float(ao_strength), *_background(background), out)
    return out.reshape(np.shape(coverage) + (4,))
