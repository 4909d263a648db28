"""Ground-truth ambient occlusion of the isosurface: the reference the super-resolution network learns.

Definition (every pass, comparison and model card depends on exactly this):

    AO(p, n) = 1 - (1/N) * sum_i  occluded_i * w(d_i)

- p is the surface point, n its outward world-space normal. The N rays leave from p moved AO_OFFSET voxels
  outward along the field's gradient (so they do not re-hit their own surface).
- Ray directions are cosine-weighted over the hemisphere around n (Malley's method) from a 2D Fibonacci
  lattice of N points, rotated per pixel by a hash of (seed, pixel, sub-sample) (Cranley-Patterson rotation):
  stratified and deterministic for a seed. The estimator is therefore the cosine-weighted visibility
  integral, AO = 1 for an open hemisphere and 0 when every direction is blocked (Cycles' convention).
- Each ray is marched in world space against every surface of the scene (same trilinear fields, same inside
  rules, same cut-aways as the camera rays) up to distance R (world units); d_i is the world distance from the
  ray's start to its first entry into a solid, and occluded_i = 1 if there is one within R. Outside every
  volume's box is open.
- w(d) = (1 - (d/R)^2)^2 with falloff on (smooth: 1 at contact, 0 with zero slope at R), w = 1 with it off.
- R defaults to AO_RADIUS_FRACTION x the diagonal of the scene's bounding sphere (a volume's active bounding box).
"""
import numpy as np

from .kernels import AO_OFFSET, ao_points_kernel  # noqa: F401  (AO_OFFSET is part of the definition)

AO_RADIUS_FRACTION = 0.1
AO_STEP = 0.5          # voxels per march step of an AO ray
DEFAULT_AO_SAMPLES = 128


def default_radius(scene) -> float:
    """Default AO radius R in world units for a volume or a scene (scene.py: every surface's box)."""
    return AO_RADIUS_FRACTION * scene.diagonal()


def ao_at_points(scene, iso: float | None, points, normals, samples: int = DEFAULT_AO_SAMPLES,
                 radius: float | None = None, falloff: bool = True, seed: int = 0,
                 step: float = AO_STEP, surface=None) -> np.ndarray:
    """AO (N,) float32 at world points (N, 3) with outward world normals (N, 3), by the definition above, over a
    scene (iso None) or the isosurface `iso` of a volume; surface (N,) int: the scene surface each point lies on
    (its volume's voxel sets the rays' offset; default 0)."""
    from .scene import as_scene

    scene = as_scene(scene, iso)
    points = np.ascontiguousarray(np.atleast_2d(np.asarray(points, np.float64)))
    normals = np.atleast_2d(np.asarray(normals, np.float64))
    normals = np.ascontiguousarray(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    surface = np.zeros(len(points), np.int64) if surface is None else \
        np.clip(np.asarray(surface, np.int64), 0, len(scene.surfaces) - 1)
    r = default_radius(scene) if radius is None else float(radius)
    vols, bricks, cells, sp, clips, _ = scene.pack()
    out = np.empty(len(points), np.float32)
    ao_points_kernel(vols, bricks, cells, sp, clips, points, normals, surface, int(samples), r, float(step),
                     bool(falloff), int(seed), out)
    return out
