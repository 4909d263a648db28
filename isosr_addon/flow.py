"""Screen-space flow between frames and backward warping by it.

Flow of a pixel of frame t towards another frame's camera = raster position of the pixel's surface point in
that camera minus the pixel's own raster position (pixels, x right, y up; see camera.py). Cycles' Vector pass
holds XY = flow towards t-1 and ZW = minus the flow towards t+1 (`vector_pass`).

Background fill: a pixel without coverage moves like the point on its ray at `fill_depth` (the depth of the
volume's centre), so flow stays smooth across silhouettes. Points that lie behind the other camera get zero
flow. The first frame (no previous camera) has zero XY; the last (no next camera) zero ZW.
"""
from __future__ import annotations

import numpy as np

from .camera import Camera
from .kernels import inside_frame, vector_kernel, warp_kernel


def flow_points(position: np.ndarray, coverage: np.ndarray, camera: Camera, fill_depth: float) -> np.ndarray:
    """(H, W, 3) float64 world points whose motion is each pixel's flow: the hit, or the background fill."""
    rays = camera.pixel_directions()
    return np.where((coverage > 0)[..., None], position.astype(np.float64), camera.position + fill_depth * rays)


def flow_towards(points: np.ndarray, other: Camera) -> np.ndarray:
    """(H, W, 2) float32 flow in pixels of the points (H, W, 3) of this frame's pixels towards `other`'s frame."""
    xy_other, z_other = other.project(points)
    H, W = points.shape[:2]
    x = np.arange(W) + 0.5
    y = H - np.arange(H) - 0.5
    here = np.stack(np.broadcast_arrays(x[None, :], y[:, None]), -1)
    flow = xy_other - here
    flow[z_other <= 0] = 0.0
    return flow.astype(np.float32)


def screen_flow(position: np.ndarray, coverage: np.ndarray, camera: Camera, other: Camera,
                fill_depth: float) -> np.ndarray:
    """(H, W, 2) float32 flow in pixels from `camera`'s frame towards `other`'s, for world positions (H, W, 3)."""
    return flow_towards(flow_points(position, coverage, camera, fill_depth), other)


def vector_pass(position, coverage, camera: Camera, previous: Camera | None, following: Camera | None,
                fill_depth: float) -> np.ndarray:
    """(H, W, 4) float32 Cycles Vector pass: XY towards the previous frame, ZW = -(flow towards the next); the
    points and flows of flow_points / flow_towards, in one parallel pass (kernels.vector_kernel)."""
    H, W = coverage.shape
    out = np.zeros((H, W, 4), np.float32)
    if previous is None and following is None:
        return out
    others = np.zeros((2, 16), np.float64)
    for k, cam in enumerate((previous, following)):
        if cam is not None:
            others[k, :9] = cam.rotation.reshape(-1)
            others[k, 9:12] = cam.position
            others[k, 12:15] = (cam.focal_px, *cam.principal_point)
            others[k, 15] = 1.0
    cx, cy = camera.principal_point
    vector_kernel(np.ascontiguousarray(position, np.float32), np.ascontiguousarray(coverage, np.float32),
                  np.ascontiguousarray(camera.rotation, np.float64), np.asarray(camera.position, np.float64),
                  float(camera.focal_px), float(cx), float(cy), float(fill_depth), others, out)
    return out


def flow_targets(flow: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each pixel's flow (H, W, 2) lands in a height x width frame: continuous array coordinates
    (col, row) of pixel centres, each (H, W), and whether that is inside the frame."""
    H, W = flow.shape[:2]
    # raster (x, y up) -> continuous array coordinates (col, row) of pixel centres
    col = np.arange(W)[None, :] + np.asarray(flow[..., 0], np.float64)
    row = np.arange(H)[:, None] - np.asarray(flow[..., 1], np.float64)
    return col, row, inside_frame(col, row, height, width)


def warp(image: np.ndarray, flow: np.ndarray, fill=0.0) -> np.ndarray:
    """Backward warp: out[pixel] = image bilinearly sampled at pixel + flow (pixels, y up).

    image (H, W) or (H, W, C) of the other frame; flow (H, W, 2) of this frame towards it. Samples that fall
    outside the other frame take `fill`."""
    img = np.asarray(image, np.float32)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    col, row, _ = flow_targets(flow, *img.shape[:2])
    out = np.empty(col.shape + img.shape[2:], np.float32)
    warp_kernel(np.ascontiguousarray(img), np.ascontiguousarray(col), np.ascontiguousarray(row), np.float32(fill), out)
    return out[..., 0] if squeeze else out
