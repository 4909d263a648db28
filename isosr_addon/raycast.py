"""The isosurface ray-caster: one parallel numba kernel from camera and volume to G-buffer passes.

Per pixel, k x k sub-samples at the centres of a regular sub-pixel grid; each ray is clipped to the volume's
box and the near/far planes, marched in array-index space with a step of `step` voxels (skipping bricks that
lie wholly on the ray's side of the isovalue), and the first crossing of the isovalue in either direction
(outside -> inside, or inside -> outside for a camera inside the solid) is refined by bisection. Normals are
the outward gradient of the trilinear field by central differences at +-0.5 voxel; where the ray enters the
box already inside the solid (the solid is cut by the box), the box face is the surface and its normal is the
face's. Ambient occlusion (ao.py) is computed in the same pass when asked for.
"""
from __future__ import annotations

import math
import time

import numpy as np

from .ao import AO_STEP, default_radius
from .camera import Camera
from .errors import IsoSRError
from .kernels import cast_kernel
from .passes import AO_BACKGROUND, DEPTH_BACKGROUND, GBuffer
from .volume import BRICK, Volume

DEFAULT_STEP = 0.25


def _check_iso(iso) -> float:
    try:
        iso = float(iso)
    except (TypeError, ValueError):
        raise IsoSRError(f"isovalue must be a number, got {iso!r}") from None
    if not math.isfinite(iso):
        raise IsoSRError(f"isovalue must be finite, got {iso}")
    return iso


def render_gbuffer(volume: Volume, camera: Camera, iso: float, step: float = DEFAULT_STEP, ssaa: int = 1,
                   ao_samples: int = 0, ao_radius: float | None = None, ao_falloff: bool = True, seed: int = 0,
                   ao_step: float = AO_STEP, skip_empty: bool = True) -> GBuffer:
    """Passes of the isosurface `iso` seen by `camera` (see passes.py); AO only when ao_samples > 0.

    step and ao_step are in voxels; ao_radius in world units (default: ao.default_radius); skip_empty=False
    marches every sample (the baseline that skipping is measured and tested against)."""
    iso = _check_iso(iso)
    if not (step > 0 and math.isfinite(step)):
        raise IsoSRError(f"step must be a positive number of voxels, got {step}")
    if int(ssaa) != ssaa or ssaa < 1 or ssaa > 16:
        raise IsoSRError(f"supersampling must be an integer from 1 to 16, got {ssaa}")
    if int(ao_samples) != ao_samples or ao_samples < 0:
        raise IsoSRError(f"AO samples must be a non-negative integer, got {ao_samples}")
    radius = default_radius(volume) if ao_radius is None else float(ao_radius)
    if ao_samples and not (radius > 0 and math.isfinite(radius)):
        raise IsoSRError(f"AO radius must be a positive distance in world units, got {ao_radius}")
    H, W = camera.height, camera.width
    l2w = volume.local_to_world
    m_inv = np.linalg.inv(l2w[:3, :3])
    rot = camera.rotation
    o_idx = m_inv @ (camera.position - l2w[:3, 3])
    cx, cy = camera.principal_point
    cov = np.empty((H, W), np.float32)
    pos = np.empty((H, W, 3), np.float32)
    nrm = np.empty((H, W, 3), np.float32)
    vnrm = np.empty((H, W, 3), np.float32)
    depth = np.empty((H, W), np.float32)
    ao = np.empty((H, W), np.float32)
    count = np.zeros(H, np.int64)
    t0 = time.perf_counter()
    bstate = volume.brick_state(iso)
    if not skip_empty:
        bstate = np.zeros_like(bstate)
    cast_kernel(volume.values, bstate, BRICK, volume.sign, iso, o_idx, camera.position, m_inv, rot,
                camera.focal_px, cx, cy, int(ssaa), float(step), float(camera.clip_start),
                float(camera.clip_end), int(ao_samples), radius, float(ao_step), bool(ao_falloff), int(seed),
                DEPTH_BACKGROUND, AO_BACKGROUND, cov, pos, nrm, vnrm, depth, ao, count)
    seconds = time.perf_counter() - t0
    meta = {"iso": iso, "step_voxels": float(step), "ssaa": int(ssaa), "inside": volume.inside,
            "grid": volume.grid_name, "seconds": seconds,
            "plain_march_samples": int(count.sum())}
    if ao_samples:
        meta.update(ao_samples=int(ao_samples), ao_radius=radius, ao_falloff=bool(ao_falloff), ao_seed=int(seed),
                    ao_step_voxels=float(ao_step))
    return GBuffer(coverage=cov, position=pos, normal=nrm, view_normal=vnrm, depth=depth,
                   ao=ao if ao_samples else None, meta=meta)
