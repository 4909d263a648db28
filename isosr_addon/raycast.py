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

import numba as nb
import numpy as np

from .ao import AO_STEP, ao_point, default_radius
from .camera import Camera
from .errors import IsoSRError
from .march import FASTMATH, HIT_BOX, HIT_NONE, clip_box, gradient, march
from .passes import AO_BACKGROUND, DEPTH_BACKGROUND, GBuffer
from .volume import BRICK, Volume

BISECTION_STEPS = 10
GRADIENT_H = 0.5
DEFAULT_STEP = 0.25


@nb.njit(parallel=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def _cast_kernel(vol, bstate, bsize, sign, iso, o, m_inv, rot, f, cx, cy, k, step, clip_start, clip_end,
                 ao_samples, ao_radius, ao_step, ao_falloff, seed,
                 cov, pos, nrm, vnrm, depth, ao, count):
    H, W = cov.shape
    hx = vol.shape[0] - 1.0
    hy = vol.shape[1] - 1.0
    hz = vol.shape[2] - 1.0
    campos_x, campos_y, campos_z = o[3], o[4], o[5]
    ox, oy, oz = o[0], o[1], o[2]
    kk = k * k
    ao_per_sub = max(1, ao_samples // kk) if ao_samples > 0 else 0
    ao_total = ao_per_sub * kk
    for r in nb.prange(H):
        samples = 0
        for c in range(W):
            hits = 0
            apx = apy = apz = 0.0
            anx = any_ = anz = 0.0
            avx = avy = avz = 0.0
            adep = 0.0
            aao = 0.0
            for sub in range(kk):
                sy = sub // k
                sx = sub - sy * k
                x = c + (sx + 0.5) / k
                yup = H - (r + (sy + 0.5) / k)
                dcx = (x - cx) / f
                dcy = (yup - cy) / f
                # world direction per unit depth (camera looks down -Z)
                dwx = rot[0, 0] * dcx + rot[0, 1] * dcy - rot[0, 2]
                dwy = rot[1, 0] * dcx + rot[1, 1] * dcy - rot[1, 2]
                dwz = rot[2, 0] * dcx + rot[2, 1] * dcy - rot[2, 2]
                dx = m_inv[0, 0] * dwx + m_inv[0, 1] * dwy + m_inv[0, 2] * dwz
                dy = m_inv[1, 0] * dwx + m_inv[1, 1] * dwy + m_inv[1, 2] * dwz
                dz = m_inv[2, 0] * dwx + m_inv[2, 1] * dwy + m_inv[2, 2] * dwz
                s_in, s_out, axis, face = clip_box(ox, oy, oz, dx, dy, dz, hx, hy, hz)
                s0 = max(s_in, clip_start)
                s1 = min(s_out, clip_end)
                if s0 >= s1:
                    continue
                dlen = math.sqrt(dx * dx + dy * dy + dz * dz)
                ds = step / dlen
                s_hit, kind = march(vol, bstate, bsize, sign, iso, ox, oy, oz, dx, dy, dz, s0, s1, ds,
                                    s_in >= clip_start, BISECTION_STEPS)
                samples += int((s_hit - s0) / ds) + 1  # what a plain march would have sampled
                if kind == HIT_NONE:
                    continue
                px = ox + s_hit * dx
                py = oy + s_hit * dy
                pz = oz + s_hit * dz
                if kind == HIT_BOX:
                    gx = gy = gz = 0.0
                    if axis == 0:
                        gx = face
                    elif axis == 1:
                        gy = face
                    else:
                        gz = face
                else:
                    gx, gy, gz = gradient(vol, px, py, pz, GRADIENT_H)
                    gx *= sign
                    gy *= sign
                    gz *= sign
                gl = math.sqrt(gx * gx + gy * gy + gz * gz)
                if not gl > 1e-30:  # flat field (e.g. isovalue at the data's extreme): face the viewer
                    gx, gy, gz, gl = -dx, -dy, -dz, dlen
                gx /= gl
                gy /= gl
                gz /= gl
                # world normal = M^-T g
                nx = m_inv[0, 0] * gx + m_inv[1, 0] * gy + m_inv[2, 0] * gz
                ny = m_inv[0, 1] * gx + m_inv[1, 1] * gy + m_inv[2, 1] * gz
                nz = m_inv[0, 2] * gx + m_inv[1, 2] * gy + m_inv[2, 2] * gz
                nl = math.sqrt(nx * nx + ny * ny + nz * nz)
                nx /= nl
                ny /= nl
                nz /= nl
                hits += 1
                apx += campos_x + s_hit * dwx
                apy += campos_y + s_hit * dwy
                apz += campos_z + s_hit * dwz
                anx += nx
                any_ += ny
                anz += nz
                avx += rot[0, 0] * nx + rot[1, 0] * ny + rot[2, 0] * nz
                avy += rot[0, 1] * nx + rot[1, 1] * ny + rot[2, 1] * nz
                avz += rot[0, 2] * nx + rot[1, 2] * ny + rot[2, 2] * nz
                adep += s_hit
                if ao_per_sub > 0:
                    occ = ao_point(vol, bstate, bsize, sign, iso, m_inv, px, py, pz, gx, gy, gz, nx, ny, nz,
                                   ao_per_sub, sub * ao_per_sub, ao_total, ao_radius, ao_step, ao_falloff,
                                   seed, r * W + c, 0)
                    aao += 1.0 - occ / ao_per_sub
            if hits == 0:
                cov[r, c] = 0.0
                depth[r, c] = DEPTH_BACKGROUND
                ao[r, c] = AO_BACKGROUND
                for a in range(3):
                    pos[r, c, a] = 0.0
                    nrm[r, c, a] = 0.0
                    vnrm[r, c, a] = 0.0
                continue
            inv = 1.0 / hits
            cov[r, c] = hits / kk
            pos[r, c, 0] = apx * inv
            pos[r, c, 1] = apy * inv
            pos[r, c, 2] = apz * inv
            depth[r, c] = adep * inv
            ao[r, c] = aao * inv
            ln = math.sqrt(anx * anx + any_ * any_ + anz * anz)
            lv = math.sqrt(avx * avx + avy * avy + avz * avz)
            if ln > 1e-12:  # opposite normals inside one pixel can cancel: keep a zero vector then
                nrm[r, c, 0] = anx / ln
                nrm[r, c, 1] = any_ / ln
                nrm[r, c, 2] = anz / ln
                vnrm[r, c, 0] = avx / lv
                vnrm[r, c, 1] = avy / lv
                vnrm[r, c, 2] = avz / lv
            else:
                for a in range(3):
                    nrm[r, c, a] = 0.0
                    vnrm[r, c, a] = 0.0
        count[r] = samples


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
                   ao_step: float = AO_STEP) -> GBuffer:
    """Passes of the isosurface `iso` seen by `camera` (see passes.py); AO only when ao_samples > 0.

    step and ao_step are in voxels; ao_radius in world units (default: ao.default_radius)."""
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
    o = np.empty(6)
    o[:3] = m_inv @ (camera.position - l2w[:3, 3])
    o[3:] = camera.position
    cx, cy = camera.principal_point
    cov = np.empty((H, W), np.float32)
    pos = np.empty((H, W, 3), np.float32)
    nrm = np.empty((H, W, 3), np.float32)
    vnrm = np.empty((H, W, 3), np.float32)
    depth = np.empty((H, W), np.float32)
    ao = np.empty((H, W), np.float32)
    count = np.zeros(H, np.int64)
    t0 = time.perf_counter()
    _cast_kernel(volume.values, volume.brick_state(iso), BRICK, volume.sign, iso, o, m_inv, rot,
                 camera.focal_px, cx, cy, int(ssaa), float(step), float(camera.clip_start),
                 float(camera.clip_end), int(ao_samples), radius, float(ao_step), bool(ao_falloff), int(seed),
                 cov, pos, nrm, vnrm, depth, ao, count)
    seconds = time.perf_counter() - t0
    meta = {"iso": iso, "step_voxels": float(step), "ssaa": int(ssaa), "inside": volume.inside,
            "grid": volume.grid_name, "seconds": seconds,
            "plain_march_samples": int(count.sum())}
    if ao_samples:
        meta.update(ao_samples=int(ao_samples), ao_radius=radius, ao_falloff=bool(ao_falloff), ao_seed=int(seed),
                    ao_step_voxels=float(ao_step))
    return GBuffer(coverage=cov, position=pos, normal=nrm, view_normal=vnrm, depth=depth,
                   ao=ao if ao_samples else None, meta=meta)
