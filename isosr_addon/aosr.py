"""AO super-resolution: exact full-resolution geometry, ambient occlusion sampled sparsely and upscaled.

The mode this CPU favours (`render --sr ao`): the primary ray-cast is cheap at full size and the AO rays are what
costs, so the mask, normals and depth are ray-cast at full size and AO is computed at one HR pixel of each
factor x factor block per frame, then accumulated over frames and filtered to full size, guided by the geometry.

- **Jitter** (`jitter_order`): frame i samples the block's pixel at phase i mod factor^2 of the ordered-dither
  (Bayer) order, so a still camera has sampled every HR pixel exactly once after factor^2 frames, and every
  run of 4 consecutive phases covers each 2x2 quadrant of the block (Halton(2,3) truncated to the 4x4 grid
  misses cells). Where that pixel misses the surface, the block's next covered pixel in the same order is
  sampled instead, so silhouettes keep their samples (`sample_pixels`).
- **Samples**: AO by ao.py's definition at the pixel's exact hit point and normal, `rays` rays, re-stratified
  every frame (the frame index is the seed); at an edge-supersampled pixel, at each of its sub-samples that hit,
  as the reference samples it: its mean point may lie between two surfaces, and AO varies within the pixel and
  is not linear in the normal. Kept as samples of their own where the filter is evaluated at the sub-samples
  (`split_edges`, `sample_points`), else averaged into one sample of the pixel (`pixel_samples`).
- **Accumulation** (`SampleHistory`): the samples of the last `history` sub-frames are kept as points on the
  surface (world point, normal, AO) and projected into each new frame as they are, each counted at the nearest
  pixel where it shows that pixel's surface (tangent-plane distance and normal tests; at an edge pixel, on the
  nearest of its sub-samples that does: `Splat`), else dropped. AO is a
  property of the surface, not of the view, so a sample stays exact while the camera moves, and it is never
  resampled: carrying a per-pixel buffer through a warp instead interpolates it at every frame, a blur that
  grows with the history (against the 1-spp floor it cost engine 2.1 dB AO at 1080p: scripts/ao_error_budget.py,
  bench/ao_error_budget_1080*.json). Disocclusions start empty.
- **Filter** (`bilateral`): joint bilateral upsampling (Kopf et al. 2007) of the accumulated samples, weighted
  by their counts, with the geometry's tangent planes and normals as the range terms; the spatial width
  shrinks as a pixel's own history grows, the more so the more rays its samples have (`tuned_rays`), so a still
  camera converges to per-pixel samples. At an edge pixel it is evaluated at each of its sub-samples and
  averaged, as the reference averages its sub-samples' AO, and there an edge pixel's taps are its sub-samples
  with their own samples: its mean point, with the samples of two surfaces, matches neither. Not the
  samples' weighted mean: a weighted least-squares fit of them as linear in their normals (the guide of a
  guided filter is the normal), ridge-regularized, evaluated at the pixel's own normal (`normal_fit`,
  kernels.fit_value). Across a window of a curved surface AO changes with the direction the surface faces
  (towards a wall, into a crevice), which the mean blurs: on 1080p frames of the held-out volumes the fit gained
  0.1-1.3 dB AO for +0.04-0.06 s a frame, about what 8 more rays a sample cost (README, `--sr ao`).
- **Refinement** (`filter_frame`): the filter also measures how far the samples it gathers spread about its
  result; where that exceeds `refine_spread` at a pixel without a sample of its own, AO varies within the
  window (a crevice, a contact shadow, a rim) and the filter would blur it, so that pixel gets a sample this
  frame, added to its neighbours' filter sums as a tap. At most `refine_budget` per regular sample; they join
  the frame's samples in the history.

Arrays: HR passes as in passes.py; value, count (H, W) float32 (the mean and number of the samples on a pixel,
`rays` rays each).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .ao import ao_at_points
from .camera import Camera
from .errors import IsoSRError
from .kernels import (bilateral_edges_kernel, bilateral_kernel, bilateral_scatter_kernel, block_sample_kernel,
                      guide_planes_kernel, guide_right_pad, mark_around_kernel, net_features_kernel, parallel_threads,
                      splat_add_kernel, splat_targets_kernel)
from .passes import AO_BACKGROUND, EdgeSamples, GBuffer, covered_box
from .sr import OnnxNetwork

AO_UPSCALERS = ("bilateral", "network", "bilinear")


def bayer(n: int) -> np.ndarray:
    """(n, n) int ordered-dither matrix (n a power of 2): the rank of each cell in the jitter sequence."""
    m = np.zeros((1, 1), np.int64)
    while m.shape[0] < n:
        m = np.block([[4 * m, 4 * m + 2], [4 * m + 3, 4 * m + 1]])
    return m


def jitter_order(factor: int) -> np.ndarray:
    """(factor^2,) int: cell indices (row * factor + col within a block) in sampling order, each once."""
    n = factor * factor
    if factor & (factor - 1) == 0:
        return np.argsort(bayer(factor).ravel(), kind="stable")
    stride = next(s for s in range(n // 2 + 1, n + 1) if np.gcd(s, n) == 1)  # spreads the cells out
    return (np.arange(n) * stride) % n


def sample_pixels(coverage: np.ndarray, factor: int, phase: int) -> tuple[np.ndarray, np.ndarray]:
    """HR (rows, cols) int64 of this frame's AO samples, blocks in row-major order: per factor x factor block
    the pixel of jitter phase `phase`, or the block's next covered pixel in jitter order; blocks without
    coverage have none."""
    H, W = coverage.shape
    order = np.roll(jitter_order(factor), -(phase % (factor * factor))).astype(np.int64)
    cell = np.empty((-(-H // factor), -(-W // factor)), np.int64)
    block_sample_kernel(np.ascontiguousarray(coverage, np.float32), int(factor), order, cell)
    br, bc = np.nonzero(cell >= 0)
    cell = cell[br, bc]
    return br * factor + cell // factor, bc * factor + cell % factor


class SurfacePoints(NamedTuple):
    """Where AO samples are taken: position, normal (N, 3) float32 world; surface (N,) int32 scene surface."""

    position: np.ndarray
    normal: np.ndarray
    surface: np.ndarray


REFINE_SEED = 1 << 24            # filter_frame's extra samples take AO seeds sub-frame + this
EDGE_SLOT_ORDER = (0, 3, 1, 2)   # an edge pixel's sub-samples in turn, diagonal ones first
EDGE_EVERY_SUB_SAMPLE = True     # an edge pixel's sample is one at each of its sub-samples that hit (sample_points)


def split_edges(g: GBuffer, camera: Camera, plane_tol: float, normal_tol: float = -1.0) -> EdgeSamples | None:
    """g.edges at the pixels where AO is filtered at the sub-samples, not at the pixel's mean point: a sub-sample
    that hit lies more than plane_tol pixel footprints off the pixel's tangent plane, or on another surface (a
    depth step, or a silhouette over another part: the mean point lies off both), or its normal turns from the
    pixel's mean normal to a dot product below normal_tol (a sharp crease: pass the splat's reproject_normal, so
    that the samples taken there, which the splat tests against the pixel's normal, are kept on their
    sub-samples rather than dropped; -1: never). None without edges."""
    e = g.edges
    if e is None or not len(e.pixels):
        return None
    r, c = np.divmod(e.pixels, g.shape[1])
    hit = e.surface >= 0
    off = np.abs(np.einsum("esk,ek->es", e.position - g.position[r, c][:, None], g.normal[r, c]))
    far = off > plane_tol * g.depth[r, c][:, None] / camera.focal_px
    other = e.surface != g.surface[r, c][:, None]
    n = g.normal[r, c] / np.maximum(np.linalg.norm(g.normal[r, c], axis=1, keepdims=True), 1e-12)
    turned = np.einsum("esk,ek->es", e.normal, n) < normal_tol
    return e.subset(np.any(hit & (far | other | turned), 1))


def sample_points(g: GBuffer, rows: np.ndarray, cols: np.ndarray, phase: int, factor: int,
                  every: bool | None = None) -> SurfacePoints:
    """The surface points of the HR pixels (rows, cols) of g: the pixel's own, and at an edge pixel (g.edges) its
    sub-samples that hit instead (the pixel's mean point there may lie between two surfaces, off both): all of
    them after the pixels' points with `every` (default EDGE_EVERY_SUB_SAMPLE), else one, the next in
    EDGE_SLOT_ORDER every jitter cycle (a still camera samples each of them in turn)."""
    every = EDGE_EVERY_SUB_SAMPLE if every is None else every
    pts = SurfacePoints(g.position[rows, cols], g.normal[rows, cols],
                        np.zeros(len(rows), np.int32) if g.surface is None else g.surface[rows, cols])
    if g.edges is None or not len(g.edges.pixels):
        return pts
    e = g.edges.index[rows, cols]
    at, e = np.flatnonzero(e >= 0), e[e >= 0]
    slot = np.full(len(e), -1, np.int64)
    first = 0 if every else (phase // (factor * factor)) % 4
    for k in range(4):   # the first sub-sample that hit, from this cycle's slot on
        s = EDGE_SLOT_ORDER[(first + k) % 4]
        slot = np.where((slot < 0) & (g.edges.surface[e, s] >= 0), s, slot)
    at, e, slot = at[slot >= 0], e[slot >= 0], slot[slot >= 0]
    pts.position[at], pts.normal[at] = g.edges.position[e, slot], g.edges.normal[e, slot]
    pts.surface[at] = g.edges.surface[e, slot]
    if not every:
        return pts
    rest = (g.edges.surface[e] >= 0) & (np.arange(4)[None] != slot[:, None])   # the other sub-samples that hit
    er, es = np.nonzero(rest)
    more = (g.edges.position[e[er], es], g.edges.normal[e[er], es], g.edges.surface[e[er], es])
    return SurfacePoints(*(np.concatenate([a, b.astype(a.dtype)]) for a, b in zip(pts, more)))


def sample_ao(scene, iso: float | None, points: SurfacePoints, rays: int, seed: int,
              radius: float | None = None) -> np.ndarray:
    """AO (N,) float32 at the surface points (sample_points), `rays` rays each (ao.py's definition); points whose
    supersampled normals cancel out (no direction) count as open."""
    ok = np.linalg.norm(points.normal, axis=1) > 0.5
    out = np.full(len(ok), AO_BACKGROUND, np.float32)
    if ok.any():
        out[ok] = ao_at_points(scene, iso, points.position[ok], points.normal[ok], samples=rays, radius=radius,
                               seed=seed, surface=points.surface[ok])
    return out


def pixel_samples(scene, g: GBuffer, split: GBuffer, rows: np.ndarray, cols: np.ndarray, phase: int, factor: int,
                  rays: int, seed: int, every_edge: bool = True) -> tuple[SurfacePoints, np.ndarray]:
    """The AO samples (points, AO (N,) float32) of the HR pixels (rows, cols): sample_ao at sample_points of
    `split` (g with the edges of split_edges). With every_edge, at g's other edge pixels AO is the mean over their
    sub-samples that hit instead, kept as one sample at the pixel's point: the reference's estimate of the pixel
    (AO varies within it and is not linear in the normal, so AO at the mean point and normal is off), yet one
    sample, as elsewhere (four there outweighed an interior neighbour's own one in the filter, across AO's
    gradients)."""
    points = sample_points(split, rows, cols, phase, factor)
    e = np.full(len(points.surface), -1, np.int64)
    if every_edge and g.edges is not None and len(g.edges.pixels):
        e[:len(rows)] = g.edges.index[rows, cols]   # (sample_points: the pixels' own first)
        if split.edges is not None:
            e[:len(rows)][split.edges.index[rows, cols] >= 0] = -1
    at = np.flatnonzero(e >= 0)
    if not len(at):
        return points, sample_ao(scene, None, points, rays, seed=seed)
    pr, ps = np.nonzero(g.edges.surface[e[at]] >= 0)
    sub = e[at][pr]
    rest = e < 0
    n = int(rest.sum())
    # one call: every point its own ray rotation (ao.py hashes the seed with the point's index)
    both = SurfacePoints(*(np.concatenate([a[rest], b[sub, ps].astype(a.dtype)]) for a, b in
                           zip(points, (g.edges.position, g.edges.normal, g.edges.surface))))
    values = sample_ao(scene, None, both, rays, seed=seed)
    ao = np.empty(len(e), np.float32)
    ao[rest] = values[:n]
    ao[at] = np.bincount(pr, values[n:], len(at)) / np.maximum(np.bincount(pr, minlength=len(at)), 1)
    return points, ao


@dataclass(frozen=True)
class FilterSettings:
    """Weights of the reprojection and the bilateral filter (pixels; footprints = world size of one pixel)."""

    history: int = 32           # sub-frames whose samples are kept (two jitter cycles: each pixel's own two)
    # spatial width at an empty history, in units of the factor (0.4 before the samples were kept as points: exact
    # counts narrow it sooner; tune_aosr.py). 0.8 with the normal fit won on the training volumes (+0.14 dB AO) but
    # lost on three of the four held-out ones (bench/ao_sr_1080.json's row `sigma 0.6`, run with 0.8 the default)
    sigma: float = 0.6
    sigma_min: float = 0.25     # pixels, where sigma_min_radius is None
    # the window's floor as this fraction of the AO radius projected at the frame's median covered depth
    # (window_floor): how far AO stays smooth grows with the resolution. On 16 x 256-ray stills of the training
    # volumes a floor of 0.25 px won at 640x360 (a fixed 0.5 lost 0.5-3.6 dB colour there) and 0.75 px at 1080p
    # (0.25 lost 0.8-1.8 dB); the AO radius is 35 px at 360 lines and 105 at 1080 on every shared volume
    sigma_min_radius: float | None = 0.007
    # a sample of r rays narrows its pixel's window as (r / tuned_rays)^rays_power samples would (the widths above
    # were tuned at 16 rays): its own samples decide more where they are less noisy; None: a sample counts 1
    # whatever its rays
    tuned_rays: int | None = 16
    # the power: the AO rays are stratified (ao.py), and their estimate's variance falls as rays^-1.6..-1.7 from 16
    # to 1024 rays at fixed points on four training volumes (ad hoc, this change's note), not as 1 / rays; with 1
    # (the variance of independent rays) a 256-ray still weighed its neighbours as if its own samples were 3x
    # noisier than they are
    rays_power: float = 1.6
    # spatial taps out to this many sigmas at a pixel with samples of its own (2 took ~1.5x the time, for <= 0.006
    # dB colour in the bench's temporal rows, <= 0.04 dB in its --accumulate 16 stills), and at one without, as
    # at an empty history (sparse samples need the width: 1.5 there lost up to 0.16 dB); bench/ao_sr_1080.json
    truncate: float = 1.5
    truncate_empty: float = 2.0
    plane_tol: float = 2.0      # tangent-plane distance, in pixel footprints (the normal term is (n_p . n_q)^8,
                                # fixed in bilateral_kernel)
    reproject_normal: float = 0.9
    # AO filtered at the sub-samples of the edge pixels whose mean point lies off their surfaces or whose faces turn
    # beyond reproject_normal (split_edges); False: at the pixels' mean points, sampled there too
    edge_points: bool = True
    # an edge pixel not split takes its sample as the mean of AO at its sub-samples that hit (the edge pass's 2x2,
    # as the reference averages them), not at its mean point and normal (pixel_samples; 4x the rays there): on
    # 640x360 stills (16 sub-frames, 256 rays, --ssaa 2) of the training volumes +0.5..+10 dB colour together
    # with the normal split (this change's note). The sub-samples sharing the pixel's rays as the reference's do
    # (every 4th of one lattice) cost what any pixel does but lost 0.26-0.51 dB colour on 16-ray orbits (640x360,
    # two training volumes) against these 4x rays; False: at the mean point; needs edge_points
    sample_every_edge: bool = True
    # a pixel without a sample of its own gets one this frame where the samples the filter gathers spread (weighted
    # standard deviation, AO units) by more than this: detail finer than the window (filter_frame); 0: never
    refine_spread: float = 0.01
    refine_budget: float = 0.5    # at most this many such samples per regular sample, the widest spread first
    # the filter fits AO as linear in the taps' normals (kernels.fit_value) with this ridge, in units of tap weight
    # x (normal component)^2, instead of taking their mean: AO changes with the direction a surface faces, and
    # the mean blurs that (training volumes, tune_aosr.py); None: the weighted mean
    normal_fit: float | None = 0.0625


@dataclass(frozen=True)
class SampleHistory:
    """The AO samples of the last sub-frames kept as points on the surface: `sets` (oldest first) of (points
    (K, 3) world, normals (K, 3), values (K,)) float32. AO belongs to the surface point, so a sample stays exact
    however the camera moves; it is projected into each new frame as it is, never resampled from a warped
    buffer (which blurs the history a little at every frame). Immutable: a frame's history is a snapshot."""

    sets: tuple = ()

    def with_samples(self, points: SurfacePoints, ao: np.ndarray, keep: int) -> "SampleHistory":
        """This history with the samples ao (N,) at `points` (sample_points) added, the oldest sets beyond `keep`
        dropped."""
        new = (np.ascontiguousarray(points.position, np.float32), np.ascontiguousarray(points.normal, np.float32),
               np.ascontiguousarray(ao, np.float32))
        return SampleHistory((self.sets + (new,))[-max(1, int(keep)):])

    def splat(self, g: GBuffer, camera: Camera, fs: "FilterSettings") -> "Splat":
        """The Splat of these samples in frame g."""
        return Splat.empty(g).add(self.sets, g, camera, fs)


class Splat(NamedTuple):
    """The kept samples that land on frame g's pixels and show their surfaces (SampleHistory.splat): value, count
    (H, W) float32 their mean and number on each pixel (0 and 0 where none); at an edge pixel (g.edges) also
    edge_value, edge_count (E, 4) float32 on each of its sub-samples (the pixel's are their total)."""

    value: np.ndarray
    count: np.ndarray
    edge_value: np.ndarray
    edge_count: np.ndarray

    @staticmethod
    def empty(g: GBuffer) -> "Splat":
        e = 0 if g.edges is None else len(g.edges.pixels)
        return Splat(np.zeros(g.shape, np.float32), np.zeros(g.shape, np.float32), np.zeros((e, 4), np.float32),
                     np.zeros((e, 4), np.float32))

    def add(self, sets, g: GBuffer, camera: Camera, fs: "FilterSettings") -> "Splat":
        """This splat with the samples of `sets` (SampleHistory.sets) added: a new Splat (these arrays are kept)."""
        vsum, count = self.value * self.count, self.count.copy()
        esum, ecount = self.edge_value * self.edge_count, self.edge_count.copy()
        cx, cy = camera.principal_point
        rot, pos = np.ascontiguousarray(camera.rotation, np.float64), np.asarray(camera.position, np.float64)
        e = EdgeSamples.empty((0, 0)) if g.edges is None else g.edges
        for points, normals, values in sets:
            target, slot = np.empty(len(values), np.int64), np.empty(len(values), np.int64)
            splat_targets_kernel(points, normals, g.position, g.normal, g.coverage, g.depth, float(camera.focal_px),
                                 rot, pos, float(cx), float(cy), float(fs.plane_tol), float(fs.reproject_normal),
                                 e.index, e.position, e.normal, e.depth, e.surface, target, slot)
            splat_add_kernel(target, slot, values, e.index, vsum, count, esum, ecount)
        mean = lambda v, n: np.divide(v, n, out=np.zeros_like(v), where=n > 0)
        return Splat(mean(vsum, count), count, mean(esum, ecount), ecount)


class Guide(NamedTuple):
    """bilateral's taps as planes (kernels.guide_planes_kernel): (8, h, w) float32 of position, normal, value,
    count over the covered box from HR pixel (r0, c0) on, padded by `pad` pixels (the window radius) before it."""

    planes: np.ndarray
    r0: int
    c0: int
    pad: int

    def update(self, rows: np.ndarray, cols: np.ndarray, value: np.ndarray, count: np.ndarray) -> None:
        """Take value and count (H, W) at the HR pixels (rows, cols) (new samples) into the planes."""
        i, j = rows - self.r0 + self.pad, cols - self.c0 + self.pad
        self.planes[6, i, j] = value[rows, cols]
        self.planes[7, i, j] = count[rows, cols]


def guide_planes(g: GBuffer, value: np.ndarray, count: np.ndarray, factor: int) -> Guide:
    """The Guide of bilateral's taps over the covered box of g, padded for the widest window (radius factor) and
    the kernel's vectors (kernels.guide_right_pad)."""
    box = covered_box(g.coverage, 1, 0)
    rows, cols = box if box is not None else (slice(0, 0), slice(0, 0))
    h, w = rows.stop - rows.start, cols.stop - cols.start
    planes = np.empty((8, h + 2 * factor, w + factor + guide_right_pad(factor)), np.float32)
    guide_planes_kernel(g.position, g.normal, value, count, rows.start - factor, cols.start - factor, planes)
    return Guide(planes, rows.start, cols.start, factor)


def bilateral(g: GBuffer, camera: Camera, value: np.ndarray, count: np.ndarray, factor: int,
              fs: FilterSettings = FilterSettings(), spread: np.ndarray | None = None, weight: np.ndarray | None = None,
              only: np.ndarray | None = None, out: np.ndarray | None = None, guide: Guide | None = None,
              rays: int = 16, edge_samples: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(H, W) float32 HR AO: the accumulated samples filtered by the joint bilateral kernel (AO 1 off the surface);
    at edge pixels (g.edges) the mean of the filter at each sub-sample that hit, the edge pixels' sub-samples as
    taps of their own with edge_samples (Splat's edge_value, edge_count), else each edge pixel as one tap at its
    mean point. spread and weight (H, W) float32, if given, get the weighted standard deviation of the samples
    about the result and the sum of the weights (at edge pixels, of the filter at the mean point); only (H, W)
    bool, if given, limits the filter to its pixels and the edge pixels within it, writing into out (the rest left
    as it is); guide: guide_planes of these value and count, if the caller holds them; rays: each sample's AO
    rays."""
    out = np.empty(g.shape, np.float32) if out is None else out
    none = np.zeros((0, 0), np.float32)
    args = _filter_args(camera, factor, fs, rays)
    guide = guide_planes(g, value, count, factor) if guide is None else guide
    bilateral_kernel(guide.planes, g.coverage, g.depth, guide.r0, guide.c0, *args, _ridge(fs), AO_BACKGROUND,
                     none.astype(bool) if only is None else only, out, none if spread is None else spread,
                     none if weight is None else weight, parallel_threads())
    if g.edges is not None and len(g.edges.pixels):
        e = g.edges
        rows = np.arange(len(e.pixels)) if only is None else np.flatnonzero(only.flat[e.pixels])
        if edge_samples is None:   # each sub-sample has its pixel's samples (as many: the window's width)
            r, c = np.divmod(e.pixels, g.shape[1])
            index, ev, ec = np.zeros((0, 0), np.int32), *(np.repeat(a[r, c][:, None], 4, 1) for a in (value, count))
        else:
            index, (ev, ec) = e.index, edge_samples
        bilateral_edges_kernel(rows, e.pixels, index, e.position, e.normal, e.depth, e.surface, ev, ec, value, count,
                               g.position, g.normal, g.coverage, *args, _ridge(fs), AO_BACKGROUND, out)
    return out


def window_floor(fs: FilterSettings, scene, camera: Camera, g: GBuffer) -> float:
    """The filter's minimum width in pixels for frame g: fs.sigma_min, or fs.sigma_min_radius of the scene's AO
    radius (ao.default_radius) projected at the median depth of g's covered pixels."""
    covered = g.coverage > 0
    if fs.sigma_min_radius is None or not covered.any():
        return fs.sigma_min
    from .ao import default_radius

    return float(fs.sigma_min_radius * default_radius(scene) * camera.focal_px / np.median(g.depth[covered]))


def _ridge(fs: FilterSettings) -> float:
    """The kernels' ridge: fs.normal_fit, or -1 for the weighted mean."""
    return -1.0 if fs.normal_fit is None else float(fs.normal_fit)


def _filter_args(camera: Camera, factor: int, fs: FilterSettings, rays: int) -> tuple:
    """The bilateral kernels' focal length and filter settings, in their order, for samples of `rays` rays."""
    count_scale = 1.0 if fs.tuned_rays is None else (rays / fs.tuned_rays) ** fs.rays_power
    return (float(camera.focal_px), int(factor), float(fs.sigma * factor), float(fs.sigma_min), float(count_scale),
            float(fs.truncate), float(fs.truncate_empty), float(fs.plane_tol))


def unresolved_pixels(count: np.ndarray, spread: np.ndarray, threshold: float,
                      budget: int) -> tuple[np.ndarray, np.ndarray]:
    """HR (rows, cols) int64 of the pixels without a sample of their own (count 0) whose filter spread (bilateral's)
    exceeds threshold, at most `budget` of them, the widest spread first; raster order."""
    flat = np.flatnonzero((spread > threshold) & (count == 0))
    if len(flat) > budget:
        flat = np.sort(flat[np.argpartition(-spread.flat[flat], budget)[:budget]]) if budget > 0 else flat[:0]
    return np.divmod(flat, count.shape[1])


def filter_frame(g: GBuffer, camera: Camera, history: SampleHistory, points: SurfacePoints, ao: np.ndarray,
                 factor: int, fs: FilterSettings, sample, rays: int = 16) -> tuple[np.ndarray, SampleHistory, Splat]:
    """One frame's HR AO (H, W) float32 from the kept samples (history) and this frame's (points, ao), refined
    where fs.refine_spread > 0: the unresolved_pixels get a sample each (at an edge pixel, one or more of its
    sub-samples), sample(rows, cols) -> (SurfacePoints, ao), added to the filter around them; rays: each sample's
    AO rays. Returns (AO, the history with all of this frame's samples as one sub-frame, and the Splat the filter
    read)."""
    now = history.with_samples(points, ao, fs.history)
    splat = now.splat(g, camera, fs)
    refine = fs.refine_spread > 0
    spread = np.empty(g.shape, np.float32) if refine else None
    weight = np.empty(g.shape, np.float32) if refine and fs.normal_fit is None else None   # (the scatter's)
    guide = guide_planes(g, splat.value, splat.count, factor)
    out = bilateral(g, camera, splat.value, splat.count, factor, fs, spread=spread, weight=weight, guide=guide,
                    rays=rays, edge_samples=splat[2:])
    rows, cols = unresolved_pixels(splat.count, spread, fs.refine_spread, int(fs.refine_budget * len(ao))) \
        if refine else (np.zeros(0, np.int64),) * 2
    if not len(rows):
        return out, now, splat
    more, more_ao = sample(rows, cols)
    # each lands on its own pixel (its point, or an edge pixel's sub-samples), which had no sample
    splat = splat.add(SampleHistory().with_samples(more, more_ao, 1).sets, g, camera, fs)
    value, count = splat.value, splat.count
    guide.update(rows, cols, value, count)
    near = np.zeros(g.shape, bool)   # (untouched pages of np.zeros cost nothing: only these pixels are written)
    mark_around_kernel(rows, cols, int(factor), near)   # the filter's largest window (bilateral: factor)
    if fs.normal_fit is None:
        # the mean's sums are kept (out, weight): the new samples are added as taps of their neighbours' sums, and
        # only their own pixels (a new window) and the edge pixels near them (filtered at their sub-samples) are
        # filtered again in full
        again = np.zeros(g.shape, bool)
        again[rows, cols] = True
        skip = again.copy()
        if g.edges is not None:
            skip.flat[g.edges.pixels] = True
            again.flat[g.edges.pixels] |= near.flat[g.edges.pixels]
        bilateral_scatter_kernel(rows, cols, value, count, g.position, g.normal, g.coverage, g.depth,
                                 *_filter_args(camera, factor, fs, rays), skip, out, weight)
    else:   # the fit's sums are not kept: every pixel within a window of a new sample is filtered again
        again = near
    bilateral(g, camera, value, count, factor, fs, only=again, out=out, guide=guide, rays=rays,
              edge_samples=splat[2:])
    points = SurfacePoints(*(np.concatenate(pair) for pair in zip(points, more)))
    return out, history.with_samples(points, np.concatenate([ao, more_ao]), fs.history), splat


def bilinear_ao(lr_ao: np.ndarray, lr_coverage: np.ndarray, coverage: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) HR AO from LR AO at the LR pixel centres, upsampled bilinearly and normalized by coverage (the
    background's AO does not bleed into the surface): the classical baseline at equal rays."""
    from .sr import upscale

    H, W = coverage.shape
    up = upscale(np.stack([lr_ao * lr_coverage, lr_coverage]), factor, "bilinear")[:, :H, :W]
    ao = np.where(up[1] > 1e-6, up[0] / np.maximum(up[1], 1e-6), AO_BACKGROUND)
    return np.where(coverage > 0, np.clip(ao, 0.0, 1.0), AO_BACKGROUND).astype(np.float32)


# --- the AO network (ao_upscale "network"): a residual over the bilateral result, run at LR -----------------
NET_COUNT_CAP = 4.0        # history counts above this look the same to the network
NET_RELIEF = 8.0           # depth relief within a block, in pixel footprints, mapped to [-1, 1]
NET_PLANES = ("coverage", "view_normal.x", "view_normal.y", "view_normal.z", "relief", "ao_bilateral",
              "history", "ao_samples")


def space_to_depth(x: np.ndarray, f: int) -> np.ndarray:
    """(C, f h, f w) -> (C f^2, h, w): channel c * f^2 + dy * f + dx holds pixel (f r + dy, f c + dx)."""
    C, H, W = x.shape
    return x.reshape(C, H // f, f, W // f, f).transpose(0, 2, 4, 1, 3).reshape(C * f * f, H // f, W // f)


def depth_to_space(x: np.ndarray, f: int) -> np.ndarray:
    """Inverse of space_to_depth: (C f^2, h, w) -> (C, f h, f w)."""
    C, h, w = x.shape[0] // (f * f), x.shape[1], x.shape[2]
    return x.reshape(C, f, f, h, w).transpose(0, 3, 1, 4, 2).reshape(C, h * f, w * f)


def net_features(g: GBuffer, camera: Camera, ao: np.ndarray, count: np.ndarray, factor: int,
                 value: np.ndarray | None = None, multiple: int = 4) -> np.ndarray:
    """(len(NET_PLANES) f^2, h, w) float32 network input: the HR planes of NET_PLANES folded to LR by
    space_to_depth, the HR frame padded (uncovered) to a multiple of factor x `multiple` (the network halves LR
    twice). relief: depth minus the block's mean covered depth, in pixel footprints / NET_RELIEF, clipped;
    ao_samples: the accumulated samples `value` where a pixel has any (count > 0), the bilateral AO elsewhere."""
    H, W = g.shape
    f, m = factor, factor * multiple
    Hp, Wp = -(-H // m) * m, -(-W // m) * m
    out = np.zeros((len(NET_PLANES) * f * f, Hp // f, Wp // f), np.float32)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)
    net_features_kernel(f32(g.coverage), f32(g.view_normal), f32(g.depth), f32(ao), f32(count),
                        f32(ao if value is None else value), float(camera.focal_px), int(f), NET_COUNT_CAP,
                        NET_RELIEF, out)
    return out


NET_MARGIN = 24            # LR pixels of context kept around the covered box (the U-Net's receptive field)


def apply_residual(ao: np.ndarray, residual: np.ndarray, coverage: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) AO: the bilateral result plus the network's (f^2, h, w) residual unfolded, clipped to [0, 1], AO
    background off the surface."""
    H, W = ao.shape
    r = depth_to_space(residual, factor)[0, :H, :W]
    return np.where(coverage > 0, np.clip(ao + r, 0.0, 1.0), AO_BACKGROUND).astype(np.float32)


class AONet(OnnxNetwork):
    """The AO network: input `features` (n, C, h, w), output `residual` (n, factor^2, h, w); its card is
    required (it names the factor)."""

    card_required = True

    def check_graph(self, ins: dict, outs: list) -> None:
        want = len(NET_PLANES) * self.factor ** 2
        if list(ins) != ["features"] or "residual" not in outs or ins["features"][1] != want:
            raise IsoSRError(f"model {self.path} is not an IsoSR AO network for this version (it takes "
                             f"{', '.join(f'{k} {v}' for k, v in ins.items())}; expected features (n, {want}, h, "
                             f"w) -> residual)")

    def run(self, features: np.ndarray) -> np.ndarray:
        return self.session.run(["residual"], {"features": np.ascontiguousarray(features[None], np.float32)})[0][0]
