"""Frames of passes for a camera sequence: ray-cast, flow from the neighbouring cameras, EXR (+ PNG preview)."""
from __future__ import annotations

import os

import numpy as np

from . import __version__
from .ao import AO_STEP
from .camera import Camera
from .exr import DEFAULT_CODEC, write_exr
from .flow import vector_pass
from .passes import GBuffer
from .pngio import linear_to_srgb, write_png
from .raycast import DEFAULT_STEP, render_gbuffer
from .scene import as_scene
from .shading import DEFAULT_BACKGROUND, shade
from .volume import Volume

AO_DEFINITION = ("isosr-ao-1: 1 - mean(occluded * w(d)), cosine-weighted hemisphere, w = (1-(d/R)^2)^2 "
                 "with falloff, else 1 (see isosr_addon/ao.py)")


def frame_name(frame: int, ext: str) -> str:
    return f"{frame:04d}.{ext}"


def centre_depth(volume: Volume, camera: Camera) -> float:
    """Depth of the volume's centre along the camera's view axis (the flow's background fill)."""
    centre, radius = volume.bounding_sphere()
    d = camera.view_depth(centre)
    return d if d > 0 else radius


def render_frame(volume: Volume, cameras: list[Camera], index: int, iso: float, step: float = DEFAULT_STEP,
                 ssaa: int = 1, ao_samples: int = 0, ao_radius: float | None = None, ao_falloff: bool = True,
                 seed: int = 0, ao_step: float = AO_STEP, flow: bool | None = None, edge_ssaa: int = 0) -> GBuffer:
    """Passes of cameras[index]; the Vector pass from its neighbours when flow (default: more than one camera)."""
    cam = cameras[index]
    g = render_gbuffer(volume, cam, iso, step=step, ssaa=ssaa, ao_samples=ao_samples, ao_radius=ao_radius,
                       ao_falloff=ao_falloff, seed=seed, ao_step=ao_step, edge_ssaa=edge_ssaa)
    if flow is None:
        flow = len(cameras) > 1
    if flow:
        prev = cameras[index - 1] if index > 0 else None
        nxt = cameras[index + 1] if index + 1 < len(cameras) else None
        g.vector = vector_pass(g.position, g.coverage, cam, prev, nxt, centre_depth(volume, cam))
    g.meta.update(camera=cam.to_dict(), volume=as_scene(volume, iso).surfaces[0].volume.path,
                  isosr_version=__version__)
    if g.ao is not None:
        g.meta["ao_definition"] = AO_DEFINITION
    return g


def preview_rgba(combined: np.ndarray) -> np.ndarray:
    """(H, W, 4) display-ready sRGB of a Combined pass: premultiplied RGBA over mid-grey (reads in any viewer)."""
    a = combined[..., 3:4]
    rgb = combined[..., :3] + np.asarray(DEFAULT_BACKGROUND, np.float32) * (1 - a)
    return np.concatenate([linear_to_srgb(rgb), np.ones_like(a)], -1)


def preview_u8(combined: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8: preview_rgba quantized as write_png does it, in one parallel pass (what frames write)."""
    from .kernels import preview_kernel

    out = np.empty(combined.shape[:2] + (4,), np.uint8)
    preview_kernel(np.ascontiguousarray(combined, np.float32), np.asarray(DEFAULT_BACKGROUND, np.float32), out)
    return out


def write_frame(g: GBuffer, out_dir: str, frame: int, preview: bool = False, combined: np.ndarray | None = None,
                passes: tuple[str, ...] | None = None, precision: str = "half", codec: str = DEFAULT_CODEC
                ) -> list[str]:
    """Write DIR/NNNN.exr (and NNNN.png with preview); returns the paths written. combined: the shaded frame
    (default: shading.shade of the passes); passes: EXR pass names to keep (default all); precision: "half"
    (colour-like passes 16-bit, passes.exr_dtype) or "full"; codec: exr.EXR_CODECS."""
    if combined is None:
        combined = shade(g.view_normal, g.coverage, g.ao,
                         **({} if g.diffuse_color is None else dict(color=g.diffuse_color)))
    channels = g.exr_channels(combined, precision)
    if passes is not None:
        channels = {k: v for k, v in channels.items() if k.split(".")[1] in passes}
    paths = [os.path.join(out_dir, frame_name(frame, "exr"))]
    write_exr(paths[0], channels, dict(g.meta, frame=frame, exr_precision=precision), codec=codec)
    if preview:
        paths.append(os.path.join(out_dir, frame_name(frame, "png")))
        write_png(paths[1], preview_u8(combined))
    return paths
