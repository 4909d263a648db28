"""Ground-truth ambient occlusion of the isosurface: the reference the super-resolution network learns.

Definition (every pass, comparison and model card depends on exactly this):

    AO(p, n) = 1 - (1/N) * sum_i  occluded_i * w(d_i)

- p is the surface point, n its outward world-space normal. The N rays leave from p moved AO_OFFSET voxels
  outward along the field's gradient (so they do not re-hit their own surface).
- Ray directions are cosine-weighted over the hemisphere around n (Malley's method) from a 2D Fibonacci
  lattice of N points, rotated per pixel by a hash of (seed, pixel, sub-sample) (Cranley-Patterson rotation):
  stratified and deterministic for a seed. The estimator is therefore the cosine-weighted visibility
  integral, AO = 1 for an open hemisphere and 0 when every direction is blocked (Cycles' convention).
- Each ray is marched in world space against the same isosurface (same trilinear field, same inside rule)
  up to distance R (world units); d_i is the world distance from the ray's start to its first entry into the
  solid, and occluded_i = 1 if there is one within R. Leaving the volume's box means open.
- w(d) = (1 - (d/R)^2)^2 with falloff on (smooth: 1 at contact, 0 with zero slope at R), w = 1 with it off.
- R defaults to AO_RADIUS_FRACTION x the diagonal of the volume's active bounding box.
"""
import numpy as np

from .kernels import AO_OFFSET, ao_points_kernel  # noqa: F401  (AO_OFFSET is part of the definition)
from .volume import BRICK

AO_RADIUS_FRACTION = 0.1
AO_STEP = 0.5          # voxels per march step of an AO ray
DEFAULT_AO_SAMPLES = 128


def default_radius(volume) -> float:
    """Default AO radius R in world units for a volume."""
    return AO_RADIUS_FRACTION * volume.diagonal()


def ao_at_points(volume, iso: float, points, normals, samples: int = DEFAULT_AO_SAMPLES,
                 radius: float | None = None, falloff: bool = True, seed: int = 0,
                 step: float = AO_STEP) -> np.ndarray:
    """AO (N,) float32 at world points (N, 3) with outward world normals (N, 3), by the definition above."""
    points = np.atleast_2d(np.asarray(points, np.float64))
    normals = np.atleast_2d(np.asarray(normals, np.float64))
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    l2w = volume.local_to_world
    m_inv = np.linalg.inv(l2w[:3, :3])
    p_idx = (points - l2w[:3, 3]) @ m_inv.T
    g_idx = normals @ l2w[:3, :3]           # gradients transform with the transpose
    g_idx /= np.linalg.norm(g_idx, axis=1, keepdims=True)
    r = default_radius(volume) if radius is None else float(radius)
    out = np.empty(len(points), np.float32)
    ao_points_kernel(volume.values, volume.brick_state(iso), BRICK, volume.sign, float(iso),
                     m_inv, p_idx, g_idx, normals, int(samples), r, float(step), bool(falloff), int(seed), out)
    return out

