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
import math

import numba as nb
import numpy as np

from .march import FASTMATH, HIT_NONE, clip_box, jit, march
from .volume import BRICK

AO_RADIUS_FRACTION = 0.1
AO_OFFSET = 1.0        # voxels along the gradient
AO_STEP = 0.5          # voxels per march step of an AO ray
DEFAULT_AO_SAMPLES = 128
GOLDEN = 0.6180339887498949


def default_radius(volume) -> float:
    """Default AO radius R in world units for a volume."""
    return AO_RADIUS_FRACTION * volume.diagonal()


@jit
def hash01(a, b, c):
    """Two floats in [0, 1) from three integers (a 32-bit integer hash, PCG-style)."""
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    h &= 0xFFFFFFFF
    h = (h ^ (h >> 16)) * 0x45D9F3B & 0xFFFFFFFF
    h = (h ^ (h >> 16)) * 0x45D9F3B & 0xFFFFFFFF
    h = h ^ (h >> 16)
    h2 = (h * 0x27D4EB2D + 0x165667B1) & 0xFFFFFFFF
    h2 = (h2 ^ (h2 >> 15)) & 0xFFFFFFFF
    return (h & 0xFFFFFF) / 16777216.0, (h2 & 0xFFFFFF) / 16777216.0


@jit
def ao_point(vol, bstate, bsize, sign, iso, m_inv, px, py, pz, gx, gy, gz, nx, ny, nz,
             n_rays, first, total, radius, ao_step, falloff, seed, pix, sub):
    """Sum of occluded_i * w(d_i) over rays `first .. first+n_rays-1` of a `total`-point lattice.

    p: array-index position; g: outward direction in array-index space (unit); n: outward world normal (unit);
    m_inv: (3, 3) world -> array-index linear map.
    """
    # Orthonormal basis around n (Duff et al. 2017).
    sgn = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sgn + nz)
    b = nx * ny * a
    tx, ty, tz = 1.0 + sgn * nx * nx * a, sgn * b, -sgn * nx
    bx, by, bz = b, sgn + ny * ny * a, -ny
    ox = px + AO_OFFSET * gx
    oy = py + AO_OFFSET * gy
    oz = pz + AO_OFFSET * gz
    hx = vol.shape[0] - 1.0
    hy = vol.shape[1] - 1.0
    hz = vol.shape[2] - 1.0
    r1, r2 = hash01(seed, pix, sub)
    occl = 0.0
    for i in range(first, first + n_rays):
        u1 = (i + 0.5) / total + r1
        u1 -= math.floor(u1)
        u2 = i * GOLDEN + r2
        u2 -= math.floor(u2)
        r = math.sqrt(u1)
        phi = 2.0 * math.pi * u2
        lx = r * math.cos(phi)
        ly = r * math.sin(phi)
        lz = math.sqrt(max(1.0 - u1, 0.0))
        wx = lx * tx + ly * bx + lz * nx
        wy = lx * ty + ly * by + lz * ny
        wz = lx * tz + ly * bz + lz * nz
        # Index-space direction per world unit of distance.
        dx = m_inv[0, 0] * wx + m_inv[0, 1] * wy + m_inv[0, 2] * wz
        dy = m_inv[1, 0] * wx + m_inv[1, 1] * wy + m_inv[1, 2] * wz
        dz = m_inv[2, 0] * wx + m_inv[2, 1] * wy + m_inv[2, 2] * wz
        s_in, s_out, _, _ = clip_box(ox, oy, oz, dx, dy, dz, hx, hy, hz)
        s0 = max(s_in, 0.0)
        s1 = min(s_out, radius)
        if s0 >= s1:
            continue
        dlen = math.sqrt(dx * dx + dy * dy + dz * dz)
        d, kind = march(vol, bstate, bsize, sign, iso, ox, oy, oz, dx, dy, dz, s0, s1, ao_step / dlen,
                        False, 8)
        if kind == HIT_NONE:
            continue
        if falloff:
            q = d / radius
            w = (1.0 - q * q)
            occl += w * w
        else:
            occl += 1.0
    return occl


@nb.njit(parallel=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def _ao_points_kernel(vol, bstate, bsize, sign, iso, m_inv, p_idx, g_idx, n_world, n_rays, radius, ao_step,
                      falloff, seed, out):
    for q in nb.prange(p_idx.shape[0]):
        occ = ao_point(vol, bstate, bsize, sign, iso, m_inv, p_idx[q, 0], p_idx[q, 1], p_idx[q, 2],
                       g_idx[q, 0], g_idx[q, 1], g_idx[q, 2], n_world[q, 0], n_world[q, 1], n_world[q, 2],
                       n_rays, 0, n_rays, radius, ao_step, falloff, seed, q, 0)
        out[q] = 1.0 - occ / n_rays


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
    _ao_points_kernel(volume.values, volume.brick_state(iso), BRICK, volume.sign, float(iso),
                      m_inv, p_idx, g_idx, normals, int(samples), r, float(step), bool(falloff), int(seed), out)
    return out

