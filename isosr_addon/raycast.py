"""The isosurface ray-caster: one parallel numba kernel from camera and scene (scene.py) to G-buffer passes.

Per pixel, k x k sub-samples at the centres of a regular sub-pixel grid; each ray is clipped to the near/far
planes and the scene's cut-aways (kernels.trace), to the depths of its tile of the frame where bricks that may
hold a surface project (proxy_tiles: a tile none reaches casts nothing), and for every surface to its volume's
box (the nearest hit over surfaces wins, and marching stops at the nearest so far), marched in array-index
space with a step of `step` voxels (skipping bricks, and inside the others trilinear cells, that lie wholly on
the ray's side of the isovalue), and the first crossing of the isovalue in either direction (outside -> inside,
or inside -> outside for a camera inside the solid) is refined by regula falsi. Normals are the outward gradient of
the trilinear field by central differences at +-0.5 voxel; where the ray enters the box already inside the solid
(the solid is cut by the box), the box face is the surface and its normal is the face's; where a cut-away opens
the solid, the cut face is the surface, with the cut's normal. Ambient occlusion (ao.py) is computed in the same
pass when asked for.
"""
from __future__ import annotations

import math
import time

import numba
import numpy as np

from .ao import AO_STEP, default_radius
from .camera import Camera
from .errors import IsoSRError
from .kernels import PROXY_TILE, SP_H, SP_M, SP_T, cast_kernel, edge_kernel, mark_around_kernel, proxy_tiles_kernel
from .passes import AO_BACKGROUND, DEPTH_BACKGROUND, EdgeSamples, GBuffer, covered_box
from .scene import Scene, as_scene
from .volume import Volume

DEFAULT_STEP = 0.25
# edge pixels (edge_map): a neighbour's point more than EDGE_PLANE_TOL pixel footprints off the pixel's tangent
# plane, or normals apart by more than acos(EDGE_CREASE_COS) = 18 degrees. On frame 21 of bench_ao's 1080p orbit
# of the training volumes vtk_bolt, niivue_ct_head and aneurism these are 0.6%, 0.9% and 3.3% of the frame and
# hold 99% of 1-sample geometry's colour error: 2x2 samples there alone lift colour (with the reference's AO)
# from 48.4 / 43.6 / 37.5 dB to 68.5 / 64.8 / 57.8 against 2x2 everywhere (bench/edge_pixels_1080.json; in a
# numpy prototype a plane tolerance of 2 footprints and no crease test gave about 4 / 10 / 6 dB less)
EDGE_PLANE_TOL = 1.0
EDGE_CREASE_COS = 0.95
# pixels: edge_map grown by this much (a square) before its pixels are cast again, because a feature thinner than
# a pixel between two centres leaves no discontinuity in 1-sample passes, and an upscaler moves an edge by a pixel
# or closes a one-pixel gap (recast_edges). At sr="ao" on the training volumes niivue_ct_head / vtk_bolt /
# aneurism, 1-degree orbits (ad hoc trials in the note of this change), one pixel lifted colour at 1080p by
# +0.49 / +0.71 / +0.46 dB and normals by +3.2 / +5.7 / +1.7 dB (frames 16-22 of 24) for 1.06-1.18x the frame
# time (1.8 / 2.0 / 1.3x the edge pixels); at 640x360 colour +0.92 / +0.30 / +1.12 dB, flicker x0.98 / 0.99 / 1.00
EDGE_GROW = 1


def check_iso(iso) -> float:
    try:
        iso = float(iso)
    except (TypeError, ValueError):
        raise IsoSRError(f"isovalue must be a number, got {iso!r}") from None
    if not math.isfinite(iso):
        raise IsoSRError(f"isovalue must be finite, got {iso}")
    return iso


def check_edge_ssaa(edge_ssaa) -> int:
    """edge_ssaa as an int, or a one-line IsoSRError unless it is an integer from 0 (off) to 16."""
    if int(edge_ssaa) != edge_ssaa or not 0 <= edge_ssaa <= 16:
        raise IsoSRError(f"edge supersampling must be an integer from 0 (off) to 16, got {edge_ssaa}")
    return int(edge_ssaa)


def render_gbuffer(scene: Scene | Volume, camera: Camera, iso: float | None = None, step: float = DEFAULT_STEP,
                   ssaa: int = 1, ao_samples: int = 0, ao_radius: float | None = None, ao_falloff: bool = True,
                   seed: int = 0, ao_step: float = AO_STEP, skip_empty: bool = True, edge_ssaa: int = 0,
                   edge_grow: int = EDGE_GROW, keep_edge_samples: bool = False) -> GBuffer:
    """Passes of the scene (or of the isosurface `iso` of a volume) seen by `camera` (see passes.py); AO only
    when ao_samples > 0; DiffCol and IndexOB when the scene has colours (scene.Scene.has_colors). With edge_ssaa
    larger than ssaa, the pixels within edge_grow of where the geometry is discontinuous are cast again with
    edge_ssaa x edge_ssaa sub-samples (edge_pixels): each equals that pixel of a frame cast with ssaa=edge_ssaa.
    keep_edge_samples with ssaa > 1 and edge_ssaa <= ssaa: those pixels are cast again at ssaa, their values
    unchanged, for their sub-samples (GBuffer.edges: where AO is sampled at a depth step, aosr.split_edges).

    step and ao_step are in voxels; ao_radius in world units (default: ao.default_radius of the scene);
    skip_empty=False marches every sample (the baseline that skipping is measured and tested against)."""
    scene = as_scene(scene, iso)
    if not (step > 0 and math.isfinite(step)):
        raise IsoSRError(f"step must be a positive number of voxels, got {step}")
    if int(ssaa) != ssaa or ssaa < 1 or ssaa > 16:
        raise IsoSRError(f"supersampling must be an integer from 1 to 16, got {ssaa}")
    edge_ssaa = check_edge_ssaa(edge_ssaa)
    if int(ao_samples) != ao_samples or ao_samples < 0:
        raise IsoSRError(f"AO samples must be a non-negative integer, got {ao_samples}")
    radius = default_radius(scene) if ao_radius is None else float(ao_radius)
    if ao_samples and not (radius > 0 and math.isfinite(radius)):
        raise IsoSRError(f"AO radius must be a positive distance in world units, got {ao_radius}")
    H, W = camera.height, camera.width
    packed = scene.pack()
    if not skip_empty:   # no brick or cell marked skippable
        vols, bricks, cells, sp, clips, lut = packed
        packed = (vols,) + tuple(tuple(np.zeros_like(g) for g in grids) for grids in (bricks, cells)) + \
            (sp, clips, lut)
    # zeroed: the kernel writes these at covered pixels only (a miss costs no write; see cast_kernel)
    cov = np.zeros((H, W), np.float32)
    pos = np.zeros((H, W, 3), np.float32)
    nrm = np.zeros((H, W, 3), np.float32)
    vnrm = np.zeros((H, W, 3), np.float32)
    color = np.zeros((H, W, 3) if scene.has_colors else (1, 1, 3), np.float32)
    depth = np.empty((H, W), np.float32)
    ao = np.empty((H, W) if ao_samples else (1, 1), np.float32)
    surface = np.empty((H, W), np.int32)
    t0 = time.perf_counter()
    tiles = proxy_tiles(scene.proxy(), packed[3], camera) if skip_empty else NO_TILES
    passes = (cov, pos, nrm, vnrm, depth, ao, color, surface)
    rays_ao = (int(ao_samples), radius, float(ao_step), bool(ao_falloff), int(seed))

    # no map: of shape (0, 0), so that a 1 x 1 frame is not taken for one with a map of zeros (nothing cast)
    rays = _cast(packed, tiles, camera, int(ssaa), np.zeros((0, 0), np.uint8), float(step), rays_ao,
                 bool(scene.has_colors), passes, EdgeSamples.empty((0, 0)))
    first = scene.surfaces[0]
    meta = {"iso": first.iso, "step_voxels": float(step), "ssaa": int(ssaa), "inside": first.volume.inside,
            "grid": first.volume.grid_name}
    edges = None
    if edge_ssaa > ssaa or (keep_edge_samples and ssaa > 1):   # the second pass: the edge pixels, each again
        edge_ssaa = max(edge_ssaa, ssaa)
        kmap = edge_pixels(cov, surface, pos, nrm, depth, camera, edge_ssaa, edge_grow)
        edges = EdgeSamples.empty((H, W), np.flatnonzero(kmap))
        rays += _cast(packed, tiles, camera, int(ssaa), kmap, float(step), rays_ao, bool(scene.has_colors), passes,
                      edges)
        meta.update(edge_ssaa=edge_ssaa, edge_pixels=len(edges.pixels))
    meta.update(seconds=time.perf_counter() - t0, primary_rays=rays)
    meta.update(scene.meta())
    if ao_samples:
        meta.update(ao_samples=int(ao_samples), ao_radius=radius, ao_falloff=bool(ao_falloff), ao_seed=int(seed),
                    ao_step_voxels=float(ao_step))
    g = GBuffer(coverage=cov, position=pos, normal=nrm, view_normal=vnrm, depth=depth,
                ao=ao if ao_samples else None, meta=meta, surface=surface, edges=edges)
    if scene.has_colors:
        g.diffuse_color, g.object_index = color, scene.object_index(surface)
    return g


NO_TILES = (np.zeros((0, 0)),) * 2   # cast_kernel's (tlo, thi) for marching every camera ray in full


def _cast(packed, tiles, camera: Camera, k: int, kmap: np.ndarray, step: float, rays_ao: tuple, with_color: bool,
          passes: tuple, edges: EdgeSamples) -> int:
    """cast_kernel into passes (coverage, position, normal, view_normal, depth, ao, color, surface: render_gbuffer's
    arrays) with k x k sub-rays a pixel, or kmap's at its pixels (edges: their sub-samples); rays_ao: (samples,
    radius, step, falloff, seed). Returns the primary rays cast."""
    vols, bricks, cells, sp, clips, lut = packed
    samples, radius, ao_step, falloff, seed = rays_ao
    cov, pos, nrm, vnrm, depth, ao, color, surface = passes
    cx, cy = camera.principal_point
    count = np.zeros(cov.shape[0], np.int64)
    cast_kernel(vols, bricks, cells, sp, clips, lut, camera.position, camera.rotation, camera.focal_px, cx, cy,
                int(k), kmap, float(step), float(camera.clip_start), float(camera.clip_end), samples, radius,
                ao_step, falloff, seed, DEPTH_BACKGROUND, AO_BACKGROUND, with_color, cov, pos, nrm, vnrm, depth, ao,
                color, surface, count, edges.index, edges.position, edges.normal, edges.depth, edges.surface,
                PROXY_TILE, *tiles)
    return int(count.sum())


def recast_edges(scene: Scene, camera: Camera, g: GBuffer, k: int, step: float = DEFAULT_STEP,
                 grow: int = EDGE_GROW) -> int:
    """The pixels of g (H, W), an upscaled frame's geometry with world positions, within `grow` pixels of where it
    is discontinuous (edge_pixels, one surface taken for all) cast again with k x k samples, in place: coverage,
    position, normal, view_normal and depth become the exact k x k ray-cast's there (no AO, no colours). Returns
    how many. On the training volumes vtk_bolt / niivue_ct_head / aneurism (the fast network's resolved geometry,
    640x360, frames 33-39 of a 1-degree orbit; ad hoc, in the note of that change) growing by one pixel lifted
    colour by +5.89 / +2.16 / +0.67 dB and normals by +4.62 / +2.97 / +2.81 dB, the re-cast pixels from 2.9 / 3.4
    / 5.6% of the frame to 4.9 / 5.3 / 7.0%."""
    H, W = g.shape
    surface = np.zeros((H, W), np.int32)
    kmap = edge_pixels(g.coverage, surface, g.position, g.normal, g.depth, camera, k, grow)
    edges = EdgeSamples.empty((H, W), np.flatnonzero(kmap))
    if len(edges.pixels):
        packed = scene.pack()
        passes = (g.coverage, g.position, g.normal, g.view_normal, g.depth, np.empty((1, 1), np.float32),
                  np.zeros((1, 1, 3), np.float32), surface)
        _cast(packed, proxy_tiles(scene.proxy(), packed[3], camera), camera, 1, kmap, float(step),
              (0, 1.0, 1.0, True, 0), False, passes, edges)
    return len(edges.pixels)


def proxy_tiles(proxy, sp: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (ceil(H / PROXY_TILE), ceil(W / PROXY_TILE)) float64: per tile of the frame, the view depths
    between which its camera rays may meet a surface of the packed scene (kernels.proxy_tiles_kernel; lo > hi:
    none), so that the cast marches only there. proxy: per surface (brick state, brick size), Scene.proxy."""
    H, W = camera.height, camera.width
    parts = 2 * numba.get_num_threads()   # partial tiles, one per slab set of bricks (the kernel's threads)
    lo = np.full((parts, -(-H // PROXY_TILE), -(-W // PROXY_TILE)), np.inf)
    hi = np.full(lo.shape, -np.inf)
    cx, cy = camera.principal_point
    rot, pos = np.ascontiguousarray(camera.rotation, np.float64), np.asarray(camera.position, np.float64)
    near = (1.0 - 1e-6) * float(camera.clip_start)   # rays start at clip_start
    for j in range(sp.shape[0]):
        m, t, h = sp[j, SP_M:SP_M + 9].reshape(3, 3), sp[j, SP_T:SP_T + 3], sp[j, SP_H:SP_H + 3]
        state, size = proxy[j]
        proxy_tiles_kernel(state, float(size), m, t, h, rot, pos, float(camera.focal_px), float(cx), float(cy),
                           float(H), near, PROXY_TILE, lo, hi)
    return lo.min(0), hi.max(0)


def edge_pixels(coverage: np.ndarray, surface: np.ndarray, position: np.ndarray, normal: np.ndarray,
                depth: np.ndarray, camera: Camera, k: int, grow: int = EDGE_GROW) -> np.ndarray:
    """(H, W) uint8: k at the pixels within `grow` pixels (a square) of edge_map's, 0 elsewhere: the pixels an
    edge pass casts again (EDGE_GROW)."""
    kmap = edge_map(coverage, surface, position, normal, depth, camera, k)
    if grow > 0:
        near = np.zeros(kmap.shape, bool)
        mark_around_kernel(*np.nonzero(kmap), int(grow), near)
        kmap[near] = k
    return kmap


def edge_map(coverage: np.ndarray, surface: np.ndarray, position: np.ndarray, normal: np.ndarray,
             depth: np.ndarray, camera: Camera, k: int, plane_tol: float = EDGE_PLANE_TOL,
             crease_cos: float = EDGE_CREASE_COS) -> np.ndarray:
    """(H, W) uint8: k at the pixels of a G-buffer's passes where the geometry is discontinuous within their 8
    neighbours (silhouettes, another surface, depth steps, creases: kernels.edge_kernel), 0 elsewhere."""
    out = np.zeros(coverage.shape, np.uint8)
    box = covered_box(coverage, 1, 1)   # a pixel farther from the surface has no covered neighbour
    if box is None:
        return out
    rows, cols = box
    edge_kernel(coverage, surface, position, normal, depth, float(camera.focal_px), float(plane_tol),
                float(crease_cos), int(k), rows.start, rows.stop, cols.start, cols.stop, out)
    return out
