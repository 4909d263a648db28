"""Exact geometry samples resolved into an upscaled frame (the temporal upsamplers' "resolve", after TAAU/FSR2).

A geometry-SR render casts one jittered LR ray-cast a frame (pipeline.jittered_lr_camera: LR pixel centres on
exact HR pixel centres, one per 4x4 block, another pixel of the block each frame) for its AO. Its hits are exact
surface points, normals included; kept as points over frames they reproject exactly however the camera moves
(a surface point stays where it is), so after a jitter cycle most HR pixels of a slow camera have a real sample
near them. Each pixel's geometry becomes the Gaussian-weighted mean of the samples near it on its front surface,
with the upscaler's own value as a weak prior where it covers: the upscaler fills only what no sample reaches
(disocclusions, the frame's new edges, the first frames). A sample's normal moved to a neighbouring pixel carries
part of the upscaled normal's change between the two pixels: within the window the upscaler supplies detail, the
samples its offset. Pure numpy + numba.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .passes import GBuffer


@dataclass(frozen=True)
class ResolveSettings:
    """How kept samples replace upscaled geometry. Picked on training volumes at 640x360, 1-degree orbits
    (niivue_ct_head / aneurism, the fast network, frames 17-23): normals +2.42 / +2.45 dB, colour +2.15 / +1.75 dB
    over the network's geometry; nearest-pixel replacement without the neighbours and the prior gave +1.45 / +1.71,
    sigma 0.7 or 1.0 less, a prior of 0.6-2.0 less (/tmp trial recorded in the note of this change). The normals'
    transport (the module docstring), frames 33-39 of a 40-frame orbit of niivue_ct_head / vtk_bolt / aneurism,
    against none: at 0.5 normals +0.39 / +0.48 / +0.09 dB, colour +0.33 / +0.35 / +0.08 dB, flicker x1.04 / 1.00
    / 1.05; at 1.0 normals +0.52 / +0.70 / +0.09 dB, colour +0.52 / +0.60 / +0.14 dB, but flicker x1.15 / 1.07 /
    1.13 (the network's own shimmer carried along). A 48- or 64-sub-frame history: -0.19..+0.13 dB normals (ad
    hoc trials, in the note of this change)."""

    history: int = 32          # sub-frames whose samples are kept (two jitter cycles)
    sigma: float = 0.5         # pixels: a sample's weight at a pixel centre, exp(-d^2 / (2 sigma^2)), 3x3 pixels
    prior: float = 0.3         # weight of the upscaled value where it covers (a centred sample weighs 1)
    hidden_tol: float = 0.05   # a sample farther than this fraction of the upscaled depth behind it is hidden
    front_tol: float = 0.01    # samples within this fraction of a pixel's front depth belong to its surface
    transport: float = 0.5     # share of the upscaled normal's change a sample carries to a neighbouring pixel
    # pixels: a sample nearer than this to a pixel's centre is that pixel's ray-cast (a jittered sub-frame's of
    # this camera) and outweighs the rest (0: off). A still's `accumulate` 16 (every pixel its own) on the training
    # volumes (640x360, the fast network; ad hoc trial in the note of this change): colour +0.31 / +0.00 / +0.00
    # dB, normals +1.23 / +0.06 / 0.00 (niivue_ct_head / vtk_bolt / aneurism); on a 1-degree orbit +0.006 / +0.001
    # dB colour
    centre_tol: float = 0.01


@dataclass(frozen=True)
class GeometryHistory:
    """Exact surface samples of the last sub-frames: `sets` (oldest first) of (points, normals) (K, 3) float32
    world. Immutable: a frame's history is a snapshot (the Blender engine's roll-back holds it)."""

    sets: tuple = ()

    def with_samples(self, points: np.ndarray, normals: np.ndarray, keep: int) -> "GeometryHistory":
        new = (np.ascontiguousarray(points, np.float32), np.ascontiguousarray(normals, np.float32))
        return GeometryHistory((self.sets + (new,))[-max(1, int(keep)):])


def resolve_geometry(g: GBuffer, camera: Camera, history: GeometryHistory, rs: ResolveSettings) -> int:
    """Resolve history's samples into g (H, W) in place: coverage, depth, normal, view_normal and position (world
    positions required) where samples lie near a pixel on its front surface (module docstring). Returns the
    number of pixels with a sample of their own."""
    from .kernels import SPLAT_BAND, front_samples_kernel, project_samples_kernel, resolve_geometry_kernel, \
        splat_geometry_kernel

    if not history.sets or g.position is None:
        return 0
    H, W = g.shape
    points = np.concatenate([s[0] for s in history.sets])
    normals = np.concatenate([s[1] for s in history.sets])
    n = len(points)
    col, row, z = (np.empty(n, np.float32) for _ in range(3))
    target = np.empty(n, np.int64)
    cx, cy = camera.principal_point
    rot = np.ascontiguousarray(camera.rotation, np.float64)
    campos = np.asarray(camera.position, np.float64)
    project_samples_kernel(points, normals, float(camera.focal_px), rot, campos,
                           float(cx), float(cy), H, W, col, row, z, target)
    front = np.full((H, W), np.inf, np.float32)
    band_start, order = np.zeros(-(-H // SPLAT_BAND) + 1, np.int64), np.empty(n, np.int64)
    front_samples_kernel(target, z, g.coverage, g.depth, float(rs.hidden_tol), front, band_start, order)
    acc = np.zeros((H, W, 5), np.float32)
    splat_geometry_kernel(order, band_start, target, col, row, z, normals, front, g.coverage, g.depth, g.normal,
                          float(rs.transport), float(rs.front_tol), float(rs.sigma), float(rs.centre_tol), acc)
    resolve_geometry_kernel(acc, front, float(rs.prior), rot, campos, float(camera.focal_px), float(cx), float(cy),
                            g.coverage, g.depth, g.normal, g.view_normal, g.position)
    return int(np.count_nonzero(front < np.inf))
