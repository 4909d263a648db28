"""AO super-resolution (`--sr ao`, aosr.py): jitter, sample placement, the sample history, the joint bilateral
filter, and the accumulation converging on a still and a moving camera, against per-pixel ray-cast AO."""
import dataclasses
import os

import numpy as np
import pytest

from isosr_addon import aosr
from isosr_addon.ao import ao_at_points
from isosr_addon.camera import orbit_path
from isosr_addon.errors import IsoSRError
from isosr_addon.exr import read_exr
from isosr_addon.passes import AO_BACKGROUND, GBuffer, covered_box
from isosr_addon.pipeline import SRRenderer, SRSettings
from isosr_addon.raycast import render_gbuffer
from isosr_addon.scene import as_scene
from isosr_addon.volume import load_volume, volume_from_array

from conftest import ROOT, block_volume, camera_towards

NUT = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
NUT_ISO = 135.44


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_jitter_visits_every_cell_once_and_spreads(factor):
    order = aosr.jitter_order(factor)
    assert sorted(order.tolist()) == list(range(factor * factor))
    if factor == 4:   # every run of 4 phases covers the four 2x2 quadrants of the block
        for k in range(0, 16, 4):
            quads = {(c // 4 // 2, c % 4 // 2) for c in order[k:k + 4]}
            assert quads == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_samples_lie_at_the_claimed_pixels_and_cover_a_still_frame():
    cov = np.ones((12, 16), np.float32)
    seen = np.zeros(cov.shape, int)
    for phase in range(16):
        rows, cols = aosr.sample_pixels(cov, 4, phase)
        cell = aosr.jitter_order(4)[phase]
        assert len(rows) == 12 and np.all(rows % 4 == cell // 4) and np.all(cols % 4 == cell % 4)
        seen[rows, cols] += 1
    assert np.all(seen == 1)   # after 16 phases every HR pixel was sampled exactly once
    # a block whose phase pixel misses the surface samples its next covered pixel in jitter order instead
    cov[:4, :4] = 0
    cov[3, 2] = 1
    rows, cols = aosr.sample_pixels(cov, 4, 0)
    assert (3, 2) in set(zip(rows.tolist(), cols.tolist())) and len(rows) == 12
    # sizes not divisible by the factor: samples stay inside the frame, every pixel is reached
    cov = np.ones((10, 18), np.float32)
    seen = np.zeros(cov.shape, int)
    for phase in range(16):
        rows, cols = aosr.sample_pixels(cov, 4, phase)
        assert rows.max() < 10 and cols.max() < 18
        seen[rows, cols] += 1
    assert seen.min() >= 1


def test_sample_ao_is_ao_at_the_pixels_hit_point():
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 64, 48)[0]
    g = render_gbuffer(vol, cam, NUT_ISO)
    rows, cols = aosr.sample_pixels(g.coverage, 4, 5)
    got = aosr.sample_ao(vol, NUT_ISO, aosr.sample_points(g, rows, cols, 5, 4), 16, seed=3)
    want = ao_at_points(vol, NUT_ISO, g.position[rows, cols], g.normal[rows, cols], samples=16, seed=3)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k", [2, 3])
def test_edge_samples_are_the_sub_samples_of_a_finer_frame(k):
    """The edge pass keeps, per edge pixel, the k x k sub-samples nearest its quadrant centres: each is pixel
    (k r + i, k c + j) of a frame cast at k times the size (i, j in (k // 4, 3k // 4)), a camera computed
    independently; at k = 2 they are all four, and their mean is the 2 x 2 frame's pixel."""
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 64, 48)[0]
    g = render_gbuffer(vol, cam, NUT_ISO, edge_ssaa=k)
    e = g.edges
    assert len(e.pixels) == g.meta["edge_pixels"] > 50
    assert np.array_equal(np.flatnonzero(e.index >= 0), e.pixels)
    fine = render_gbuffer(vol, cam.with_size(k * cam.width, k * cam.height), NUT_ISO)
    r, c = np.divmod(e.pixels, cam.width)
    extent = 2 * vol.bounding_sphere()[1]
    for slot, (i, j) in enumerate([(a, b) for a in (k // 4, 3 * k // 4) for b in (k // 4, 3 * k // 4)]):
        fr, fc = k * r + i, k * c + j
        hit = fine.coverage[fr, fc] > 0
        assert np.array_equal(e.surface[:, slot] >= 0, hit)
        np.testing.assert_allclose(e.position[hit, slot], fine.position[fr[hit], fc[hit]], atol=1e-4 * extent)
        assert np.mean(np.sum(e.normal[hit, slot] * fine.normal[fr[hit], fc[hit]], -1) > 0.999) > 0.98
        np.testing.assert_allclose(e.depth[hit, slot], fine.depth[fr[hit], fc[hit]], rtol=1e-4)
    if k == 2:
        full = render_gbuffer(vol, cam, NUT_ISO, ssaa=2)
        hits = e.surface >= 0
        np.testing.assert_array_equal(hits.sum(1) / 4, full.coverage[r, c])
        on = hits.any(1)
        mean = (e.position * hits[..., None]).sum(1)[on] / hits.sum(1)[on, None]
        np.testing.assert_allclose(mean, full.position[r[on], c[on]], atol=1e-5 * extent)


def test_a_supersampled_frame_keeps_its_edge_pixels_sub_samples():
    """keep_edge_samples at ssaa 2 (edge AA at no finer k): the passes are the 2x2 frame's exactly, and its edge
    pixels keep their 2x2 sub-samples, the same rays as the edge pass of a 1-sample frame at the pixels both
    passes cast again; `--sr ao --ssaa 2` samples AO at them (its frame's geometry is the 2x2 frame's)."""
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 96, 64)[0]
    plain = render_gbuffer(vol, cam, NUT_ISO, ssaa=2)
    kept = render_gbuffer(vol, cam, NUT_ISO, ssaa=2, edge_ssaa=2, keep_edge_samples=True)
    assert plain.edges is None and len(kept.edges.pixels) > 100
    for name in ("coverage", "normal", "depth", "position"):
        np.testing.assert_array_equal(getattr(kept, name), getattr(plain, name))
    one = render_gbuffer(vol, cam, NUT_ISO, edge_ssaa=2)
    both, in_kept, in_one = np.intersect1d(kept.edges.pixels, one.edges.pixels, return_indices=True)
    assert len(both) > 0.5 * len(one.edges.pixels)
    np.testing.assert_array_equal(kept.edges.position[in_kept], one.edges.position[in_one])
    np.testing.assert_array_equal(kept.edges.surface[in_kept], one.edges.surface[in_one])
    vol, cam = pillars_scene()   # (depth steps: a pillar's silhouette over the slab)
    plain = render_gbuffer(vol, cam, 0.5, ssaa=2)
    g = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao", ssaa=2)).render(0, vector=False).gbuffer
    np.testing.assert_array_equal(g.depth, plain.depth)
    means = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao", ssaa=2, edge_ssaa=0)).render(0, vector=False)
    np.testing.assert_array_equal(means.gbuffer.depth, plain.depth)   # edge AA off: AO at the pixels' means
    assert not np.array_equal(g.ao, means.gbuffer.ao)


def test_samples_at_edge_pixels_take_every_sub_sample_that_hit():
    """At an edge pixel the AO samples are its sub-samples that hit (real surface points, not the pixel's mean),
    each once: the first in EDGE_SLOT_ORDER in the pixel's place, the others after every pixel's; elsewhere the
    pixel's own point."""
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 64, 48)[0]
    g = render_gbuffer(vol, cam, NUT_ISO, edge_ssaa=2)
    rows, cols = np.nonzero(g.coverage > 0)
    e = g.edges.index[rows, cols]
    pts = aosr.sample_points(g, rows, cols, 3, 4, every=True)
    on = np.flatnonzero(e >= 0)
    hits = g.edges.surface[e[on]] >= 0
    assert len(pts.surface) == len(rows) + int((hits.sum(1) - 1).clip(0).sum())
    off = e < 0
    np.testing.assert_array_equal(pts.position[:len(rows)][off], g.position[rows[off], cols[off]])
    first = np.array([next(s for s in aosr.EDGE_SLOT_ORDER if h[s]) for h in hits])
    np.testing.assert_array_equal(pts.position[on], g.edges.position[e[on], first])
    rest = hits & (np.arange(4)[None] != first[:, None])
    er, es = np.nonzero(rest)
    np.testing.assert_array_equal(pts.position[len(rows):], g.edges.position[e[on][er], es])
    np.testing.assert_array_equal(pts.normal[len(rows):], g.edges.normal[e[on][er], es])
    np.testing.assert_array_equal(pts.surface[len(rows):], g.edges.surface[e[on][er], es])
    assert rest.any(1).sum() > 20


def test_samples_at_edge_pixels_take_each_sub_sample_in_turn():
    """Without `every`: at an edge pixel the AO sample is one of its sub-samples that hit, the next every jitter
    cycle; elsewhere the pixel's own point."""
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 64, 48)[0]
    g = render_gbuffer(vol, cam, NUT_ISO, edge_ssaa=2)
    rows, cols = np.nonzero(g.coverage > 0)
    e = g.edges.index[rows, cols]
    seen = []
    for cycle in range(4):
        pts = aosr.sample_points(g, rows, cols, 16 * cycle + 3, 4, every=False)
        off = e < 0
        np.testing.assert_array_equal(pts.position[off], g.position[rows[off], cols[off]])
        np.testing.assert_array_equal(pts.surface[off], g.surface[rows[off], cols[off]])
        on = np.flatnonzero(e >= 0)
        slot = np.argmax(np.all(g.edges.position[e[on]] == pts.position[on, None], -1), 1)
        np.testing.assert_array_equal(g.edges.position[e[on], slot], pts.position[on])
        np.testing.assert_array_equal(g.edges.normal[e[on], slot], pts.normal[on])
        assert np.all(g.edges.surface[e[on], slot] >= 0)
        seen.append(slot)
    full = np.all(g.edges.surface[e[on]] >= 0, 1)   # all four hit: each cycle takes another
    assert full.sum() > 20
    assert np.all(np.sort(np.stack(seen)[:, full], 0) == np.arange(4)[:, None])


def plane_gbuffer(z_left=1.0, z_right=2.0, h=16, w=32):
    """Two fronto-parallel planes side by side (a depth step at the middle column), normals to the camera."""
    z = np.where(np.arange(w)[None, :] < w // 2, z_left, z_right) * np.ones((h, 1))
    pos = np.stack([np.arange(w)[None, :] * 0.01 * z, np.arange(h)[:, None] * 0.01 * z, -z], -1)
    nrm = np.zeros((h, w, 3), np.float32)
    nrm[..., 2] = 1.0
    return GBuffer(coverage=np.ones((h, w), np.float32), position=pos.astype(np.float32), normal=nrm,
                   view_normal=nrm, depth=z.astype(np.float32))


def test_bilateral_keeps_constants_and_does_not_bleed_across_depth_edges():
    g = plane_gbuffer()
    cam = camera_towards((0, 0, 0), (0, 0, 1), 5.0, width=32, height=16)
    value = np.where(np.arange(32)[None, :] < 16, 0.2, 0.8) * np.ones((16, 1), np.float32)
    count = np.zeros((16, 32), np.float32)
    rows, cols = aosr.sample_pixels(g.coverage, 4, 0)
    count[rows, cols] = 1.0
    out = aosr.bilateral(g, cam, value.astype(np.float32), count, 4)
    # each side is reconstructed from its own samples only: the depth step stops the kernel
    np.testing.assert_allclose(out[:, :16], 0.2, atol=1e-4)
    np.testing.assert_allclose(out[:, 16:], 0.8, atol=1e-4)
    # the bilinear baseline bleeds across the same edge
    lr = value[::4, ::4]
    bl = aosr.bilinear_ao(lr, np.ones_like(lr), g.coverage, 4)
    assert abs(bl[8, 15] - 0.2) > 0.05
    g.coverage[:, :4] = 0      # off the surface: AO background
    out = aosr.bilateral(g, cam, value.astype(np.float32), count, 4)
    assert np.all(out[:, :4] == 1.0) and np.all(np.isfinite(out))


def ball_on_slab():
    """A fog volume (48^3, 1-voxel ramp, iso 0.5): a ball of radius 12 resting on a slab, touching it. Its AO
    darkens smoothly as the ball's normal turns towards the slab: AO that changes with the normal."""
    x, y, z = np.meshgrid(*(np.arange(48, dtype=np.float32),) * 3, indexing="ij")
    ball = 12.0 - np.sqrt((x - 24) ** 2 + (y - 24) ** 2 + (z - 20.5) ** 2)
    return volume_from_array(np.clip(0.5 + np.maximum(ball, 8.5 - z), 0, 1))


def ball_on_slab_camera(width: int, height: int, turn: float = 0.0):
    """A camera on ball_on_slab from above one side, the contact in view; turn shifts its direction a little (a
    slow pan)."""
    return camera_towards((24, 24, 14), (1.0, 0.6 + turn, 0.7), 70.0, width=width, height=height, fov_deg=40.0)


def test_normal_fit_follows_ao_that_changes_with_the_normal_where_the_mean_blurs_it():
    """The default mode over 12 frames of a slow pan round a ball on a slab, against per-pixel AO (512 rays): the
    filter's normal fit is at least 15% closer (MSE; 27% when measured) than the mean of the same samples."""
    vol = ball_on_slab()
    cams = [ball_on_slab_camera(128, 96, 0.01 * k) for k in range(12)]
    ref = render_gbuffer(vol, cams[-1], 0.5, ao_samples=512)
    hit = ref.coverage > 0
    assert hit.mean() > 0.5 and ref.ao[hit].min() < 0.2
    errs = {}
    for fit in (aosr.FilterSettings().normal_fit, None):
        rend = SRRenderer(vol, 0.5, cams, SRSettings(sr="ao", ao_filter=aosr.FilterSettings(normal_fit=fit)))
        for i in range(12):
            got = rend.render(i, vector=False).gbuffer.ao
        errs[fit] = float(np.mean((got[hit] - ref.ao[hit]) ** 2))
    assert errs[aosr.FilterSettings().normal_fit] < 0.85 * errs[None], errs


def test_bilateral_window_is_wider_where_a_pixel_has_no_sample_of_its_own():
    """Taps reach ceil(truncate sigma) pixels; truncate_empty where the pixel has no sample (count 0), so sparse
    samples 4 pixels away still reach it at an empty history (at sigma 0.4 of the factor, 1.6 px: 2 sigma reaches 4,
    1.5 sigma 3)."""
    g = plane_gbuffer(1.0, 1.0)
    cam = camera_towards((0, 0, 0), (0, 0, 1), 5.0, width=32, height=16)
    value = np.zeros((16, 32), np.float32)
    count = np.zeros((16, 32), np.float32)
    value[8, 12], count[8, 12] = 0.3, 1.0
    value[8, 15], count[8, 15] = 0.9, 1.0
    fs = aosr.FilterSettings(sigma=0.4)
    out = aosr.bilateral(g, cam, value, count, 4, fs)
    assert abs(out[8, 8] - 0.3) < 1e-6          # empty pixel: the sample 4 px away is inside 2 sigma
    assert abs(out[8, 12] - 0.3) < 1e-6         # own sample (sigma 1.13): 1.5 sigma stops short of 3 px
    narrow = aosr.bilateral(g, cam, value, count, 4, dataclasses.replace(fs, truncate_empty=1.5))
    assert narrow[8, 8] == 1.0                  # nothing within 3 px: the background
    wide = aosr.bilateral(g, cam, value, count, 4, dataclasses.replace(fs, truncate=2.0))
    assert 0.3 + 1e-3 < wide[8, 12] < 0.9       # 2 sigma reaches the sample 3 px away


def bilateral_by_definition(g, focal, value, count, factor, fs):
    """bilateral_kernel's documented formula, tap by tap in float64 numpy: the independent path it is checked
    against (the weights, then the normal fit of fs.normal_fit or the mean); at edge pixels (g.edges) the mean of
    the formula at each sub-sample that hit. Returns (out, spread: the weighted standard deviation of the values
    about their mean at the pixel's mean point)."""
    H, W = g.shape
    out = np.full((H, W), AO_BACKGROUND)
    spread = np.zeros((H, W))
    sigma0 = fs.sigma * factor

    def at(r, c, p, n, depth):
        sigma = max(fs.sigma_min, sigma0 / np.sqrt(1.0 + count[r, c]))
        rad = min(factor, int(np.ceil((fs.truncate if count[r, c] > 0 else fs.truncate_empty) * sigma)))
        rr, cc = np.mgrid[max(r - rad, 0):min(r + rad + 1, H), max(c - rad, 0):min(c + rad + 1, W)]
        spatial = np.exp(-0.5 * ((rr - r) ** 2 + (cc - c) ** 2) / sigma ** 2) * count[rr, cc]
        n, p = n.astype(np.float64), p.astype(np.float64)
        x = (((g.position[rr, cc] - p) @ n) / (fs.plane_tol * depth / focal)) ** 2
        w = spatial * (np.maximum(1 - x / 4, 0) ** 4 * np.maximum(g.normal[rr, cc] @ n, 0) ** 8 + 1e-6)
        if not w.sum() > 0:
            return AO_BACKGROUND, 0.0
        v = value[rr, cc].astype(np.float64)
        m = (w * v).sum() / w.sum()
        spread = np.sqrt(max((w * v ** 2).sum() / w.sum() - m * m, 0.0))
        if fs.normal_fit is None:
            return m, spread
        # the normal fit: weighted ridge least squares of v ~ a + b . z, z the taps' normals along any orthonormal
        # pair of axes orthogonal to n (here from an SVD), solved as normal equations; the intercept, clipped
        axes = np.linalg.svd((n / np.linalg.norm(n))[None])[2][1:]
        X = np.concatenate([np.ones((w.size, 1)), g.normal[rr, cc].reshape(-1, 3).astype(np.float64) @ axes.T], 1)
        A = X.T @ (w.reshape(-1, 1) * X) + np.diag([0.0, fs.normal_fit, fs.normal_fit])
        return float(np.clip(np.linalg.solve(A, X.T @ (w * v).ravel())[0], 0.0, 1.0)), spread

    for r, c in zip(*np.nonzero(g.coverage > 0)):
        out[r, c], spread[r, c] = at(r, c, g.position[r, c], g.normal[r, c], g.depth[r, c])
        e = -1 if g.edges is None else g.edges.index[r, c]
        subs = [] if e < 0 else [s for s in range(4) if g.edges.surface[e, s] >= 0]
        if subs:
            out[r, c] = np.mean([at(r, c, g.edges.position[e, s], g.edges.normal[e, s], g.edges.depth[e, s])[0]
                                 for s in subs])
    return out, spread


@pytest.mark.parametrize("factor, cropped, fit", [(4, False, True), (2, False, True), (5, False, True),
                                                 (8, False, True), (4, True, True), (4, False, False)])
def test_bilateral_filter_is_its_documented_formula_on_a_real_frame(factor, cropped, fit):
    """The kernel against bilateral_by_definition on the nut's passes, with samples of 0-8 frames of
    history (a zero count where a pixel has none): every weight term, the windows, the normal fit (or, not fit,
    the mean) and the background. The factors give windows narrower than the kernel's vector of 8 taps (2), and
    wider, not a multiple of it (5, 8); cropped, the surface runs off every side of the frame (the kernel's taps
    past it)."""
    vol = load_volume(NUT)
    cam = orbit_path(*vol.bounding_sphere(), 1, 64, 48, azimuth_start=20.0)[0]
    if cropped:
        cam = cam.crop(21, 12, 18, 24)
    g = render_gbuffer(vol, cam, NUT_ISO, edge_ssaa=2, edge_grow=0)   # the discontinuities alone: the share below
    if cropped:
        assert all(side.any() for side in (g.coverage[0], g.coverage[-1], g.coverage[:, 0], g.coverage[:, -1]))
    assert len(g.edges.pixels) > 50
    rng = np.random.default_rng(1)
    count = np.where(g.coverage > 0, rng.integers(0, 9, g.shape) * (rng.random(g.shape) < 0.6), 0).astype(np.float32)
    value = np.where(count > 0, rng.random(g.shape), 0).astype(np.float32)
    assert (g.coverage > 0).mean() > 0.15 and ((count == 0) & (g.coverage > 0)).sum() > 100
    fs = aosr.FilterSettings() if fit else aosr.FilterSettings(normal_fit=None)
    assert (fs.normal_fit is not None) == fit
    spread = np.full(g.shape, np.nan, np.float32)
    got = aosr.bilateral(g, cam, value, count, factor, fs, spread=spread)
    want, want_spread = bilateral_by_definition(g, cam.focal_px, value, count, factor, fs)
    np.testing.assert_allclose(got, want, atol=2e-5)
    np.testing.assert_allclose(spread, want_spread, atol=2e-3)   # float32 sums of squares: sqrt of a difference
    assert np.median(spread[g.coverage > 0]) > 0.05                # random values: a real spread to get right
    flat = aosr.bilateral(GBuffer(**{**g.__dict__, "edges": None}), cam, value, count, factor, fs)
    edge = g.edges.index >= 0
    np.testing.assert_array_equal(flat[~edge], got[~edge])     # only the edge pixels are filtered again
    # a share that the data sets: 0.26 at factor 2, whose windows are narrow
    assert np.mean(np.abs(flat[edge] - got[edge]) > 1e-3) > (0.2 if factor == 2 else 0.3)
    # `only` (and the edge pixels among them): those pixels as the whole filter has them, the rest of out untouched
    only = np.zeros(g.shape, bool)
    only[10:30, 5:40] = True
    inside = GBuffer(**{**g.__dict__, "edges": g.edges.subset(only.flat[g.edges.pixels])})
    part = aosr.bilateral(inside, cam, value, count, factor, fs, only=only, out=np.full(g.shape, -7.0, np.float32))
    np.testing.assert_array_equal(part[only], got[only])
    assert np.all(part[~only] == -7.0) and (edge & only).sum() > 5


def splat_by_definition(history, g, camera, fs):
    """SampleHistory.splat computed sample by sample in numpy through Camera.project (the independent path it is
    checked against): nearest pixel of the raster position, the tangent-plane and normal tests there."""
    vsum, count = np.zeros(g.shape), np.zeros(g.shape)
    H, W = g.shape
    for points, normals, values in history.sets:
        xy, depth = camera.project(points)
        for (x, y), d, p, n, val in zip(xy, depth, points, normals, values):
            c, r = int(np.floor(x)), int(np.floor(H - y))     # raster (x right, y up) -> the pixel holding it
            if d <= 0 or not (0 <= r < H and 0 <= c < W) or g.coverage[r, c] <= 0:
                continue
            e = -1 if g.edges is None else g.edges.index[r, c]
            planes = [(g.position[r, c], g.normal[r, c], g.depth[r, c])] if e < 0 else \
                [(g.edges.position[e, s], g.edges.normal[e, s], g.edges.depth[e, s]) for s in range(4)
                 if g.edges.surface[e, s] >= 0]    # an edge pixel: any of its sub-samples
            if any(abs(m @ (p - q)) <= fs.plane_tol * z / camera.focal_px and m @ n >= fs.reproject_normal
                   for q, m, z in ((q, m.astype(np.float64), z) for q, m, z in planes)):
                vsum[r, c] += val
                count[r, c] += 1
    return np.where(count > 0, vsum / np.maximum(count, 1), 0.0), count


def test_sample_history_lands_each_sample_on_its_surface_point_and_drops_another_surface():
    """AO samples kept as surface points: on a still camera each lands on its own pixel; 3 degrees on, nearly
    all land again, each on a pixel whose world point lies within a pixel footprint of the sample's (checked
    with a value that is a linear function of the point); on another surface behind, none lands; and only the
    last `keep` sets are kept."""
    vol = load_volume(NUT)
    cams = orbit_path(*vol.bounding_sphere(), 2, 96, 64, azimuth_start=30, azimuth_end=33)
    g0, g1 = (render_gbuffer(vol, c, NUT_ISO, edge_ssaa=2) for c in cams)
    assert len(g1.edges.pixels) > 100
    rows, cols = np.nonzero(g0.coverage > 0)
    scale = 1.0 / (2.0 * vol.bounding_sphere()[1])
    linear = lambda p: 0.5 + scale * (p[..., 0] + 0.5 * p[..., 1])     # AO-like values in about [0, 1]
    pts = aosr.sample_points(g0, rows, cols, 0, 4, every=False)      # a sub-sample at each edge pixel
    h = aosr.SampleHistory().with_samples(pts, linear(pts.position), keep=4)
    fs = aosr.FilterSettings()
    v, k = h.splat(g0, cams[0], fs)[:2]                               # a still camera: each on its own pixel
    assert np.array_equal(k > 0, g0.coverage > 0) and np.all(k[rows, cols] == 1.0)
    np.testing.assert_allclose(v[rows, cols], linear(pts.position), atol=1e-6)
    v, k = h.splat(g1, cams[1], fs)[:2]                               # 3 degrees on
    assert k.sum() > 0.9 * len(rows)
    rv, rk = splat_by_definition(h, g1, cams[1], fs)
    np.testing.assert_array_equal(k, rk)
    np.testing.assert_allclose(v, rv, atol=1e-6)
    on = (k > 0) & (g1.edges.index < 0)   # (an edge pixel's mean point may lie between its surfaces)
    foot = g1.depth[on] / cams[1].focal_px                            # world size of a pixel there
    assert np.all(np.abs(v[on] - linear(g1.position[on])) <= scale * 1.5 * foot * 1.5 + 1e-6)
    behind = GBuffer(**{**g0.__dict__, "position": g0.position - 50.0 * g0.normal, "edges": None})
    h_behind = aosr.SampleHistory().with_samples(aosr.sample_points(behind, rows, cols, 0, 4),
                                                 np.full(len(rows), 0.3), keep=4)
    v, k = h_behind.splat(g0, cams[0], fs)[:2]
    assert np.all(k == 0) and np.all(v == 0)
    for _ in range(5):
        h = h.with_samples(aosr.sample_points(g0, rows[:3], cols[:3], 0, 4), np.zeros(3), keep=4)
    assert len(h.sets) == 4 and all(len(s[2]) == 3 for s in h.sets)


def corner_scene():
    """A block standing on a slab: AO darkens the concave contact, the camera looks down at it."""
    vol = block_volume((40, 40, 30), [((2, 2, 2), (38, 38, 8)), ((14, 14, 8), (26, 26, 20))])
    cam = camera_towards((20, 20, 8), (1.0, 0.7, 0.9), 60.0, width=96, height=72, fov_deg=45.0)
    return vol, cam


def test_accumulation_on_a_still_converges_towards_per_pixel_ao():
    vol, cam = corner_scene()
    ref = render_gbuffer(vol, cam, 0.5, ao_samples=256)
    hit = ref.coverage > 0
    assert ref.ao[hit].min() < 0.8 and (ref.ao[hit] < 0.95).mean() > 0.05   # real occlusion to resolve
    err = lambda ao: float(np.mean((ao[hit] - ref.ao[hit]) ** 2))
    still = [cam] * 16
    for temporal, expect in ((True, "better"), (False, "same")):
        rend = SRRenderer(vol, 0.5, still, SRSettings(sr="ao", temporal=temporal))
        errs = [err(rend.render(i, vector=False).gbuffer.ao) for i in range(16)]
        if expect == "better":   # at least 3 dB better, with every covered pixel sampled once
            assert errs[-1] < 0.5 * errs[0], errs
            assert np.all(rend._ao._prev.count[hit] >= 1.0 - 1e-4)
        else:
            assert 0.5 * errs[0] < errs[-1] < 2.0 * errs[0], errs
    # --accumulate 16 on one frame does what 16 frames of a still camera do
    acc = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao", accumulate=16)).render(0).gbuffer.ao
    assert err(acc) < 0.5 * errs[0]
    # more sub-frames than the history holds: the frame keeps all of its own (each pixel sampled twice)
    many = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao", accumulate=40))
    assert 40 > many.settings.ao_filter.history
    many.render(0, vector=False)
    assert len(many._ao._prev.history.sets) == 40 and np.all(many._ao._prev.count[hit] >= 2.0 - 1e-4)
    # the geometry is the full-resolution ray-cast's, exactly, with the same edge supersampling
    g = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao")).render(0).gbuffer
    exact = render_gbuffer(vol, cam, 0.5, edge_ssaa=SRSettings().edge_ssaa)
    assert exact.meta["edge_pixels"] > 0
    np.testing.assert_array_equal(g.depth, exact.depth)
    np.testing.assert_array_equal(g.view_normal, exact.view_normal)


def pillars_scene():
    """Two pillars on a slab seen from above: their silhouettes lie over the slab, a depth step."""
    vol = block_volume((48, 48, 40), [((2, 2, 2), (46, 46, 8)), ((10, 18, 8), (16, 30, 36)),
                                      ((26, 14, 8), (32, 24, 28))])
    return vol, camera_towards((24, 24, 16), (1.0, 0.6, 1.2), 70.0, width=96, height=72, fov_deg=45.0)


def still_ao(vol, cam, g, fs, edge_taps=True, rays=64, every_edge_of=None):
    """AO of 16 jittered sub-frames of a still camera (`rays` rays a sample), sampled and filtered as --sr ao does
    on the passes g (edge samples as g.edges has them; edge_taps=False: each edge pixel one tap at its mean);
    every_edge_of: the passes with all edge pixels, whose others g does not split take the mean AO of their
    sub-samples (aosr.pixel_samples)."""
    h = aosr.SampleHistory()
    scene = as_scene(vol, 0.5)
    for ph in range(16):
        pts, ao = aosr.pixel_samples(scene, g if every_edge_of is None else every_edge_of, g,
                                     *aosr.sample_pixels(g.coverage, 4, ph), ph, 4, rays, ph, every_edge_of is not None)
        h = h.with_samples(pts, ao, fs.history)
    splat = h.splat(g, cam, fs)
    return aosr.bilateral(g, cam, splat.value, splat.count, 4, fs, rays=rays,
                          edge_samples=splat[2:] if edge_taps else None)


def test_creases_are_filtered_better_at_the_pixel_mean_than_at_sub_samples():
    """Why split_edges leaves creases out (those whose faces turn less than the splat's normal test: the block on
    a slab has no sharper ones): at the block-on-slab's edge pixels that are not split (creases and
    silhouettes over the background), AO taken and filtered at every edge pixel's sub-samples is at least 1%
    further (in MSE) from the reference (2 x 2 samples, 256 AO rays) than at the pixels' mean points, whose
    normal, between the faces', gathers the crease's own samples (2.9% when written; 5% before the sub-samples
    were taps of their own, Splat.edge_value)."""
    vol, cam = corner_scene()
    ref = render_gbuffer(vol, cam, 0.5, ssaa=2, ao_samples=256)
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    fs = aosr.FilterSettings()
    split = aosr.split_edges(g, cam, fs.plane_tol)
    crease = (g.edges.index >= 0) & (split.index < 0) & (g.coverage > 0)
    err = lambda gv: float(np.mean((still_ao(vol, cam, gv, fs)[crease] - ref.ao[crease]) ** 2))
    assert err(GBuffer(**{**g.__dict__, "edges": None})) < 0.99 * err(g)


def test_split_edges_are_depth_steps_not_creases():
    """aosr.split_edges: a block on a slab seen from above has creases and silhouettes over the background but no
    surface behind another, so almost no edge pixel's mean point lies off its surfaces; where one does, its
    sub-samples that hit span a depth step (more than plane_tol footprints between nearest and farthest)."""
    vol, cam = corner_scene()
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    split = aosr.split_edges(g, cam, aosr.FilterSettings().plane_tol)
    assert len(g.edges.pixels) > 500 and len(split.pixels) < 0.03 * len(g.edges.pixels)
    vol, cam = pillars_scene()
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    split = aosr.split_edges(g, cam, 2.0)
    assert len(split.pixels) > 30
    z = np.where(split.surface >= 0, split.depth, np.nan)
    foot = g.depth.flat[split.pixels] / cam.focal_px
    assert np.all(np.nanmax(z, 1) - np.nanmin(z, 1) > 2.0 * foot)
    assert aosr.split_edges(render_gbuffer(vol, cam, 0.5), cam, 2.0) is None   # no edge pass, no edges


def test_sharp_creases_are_split_and_keep_their_samples():
    """split_edges with normal_tol = reproject_normal: the pillars' edge pixels where a sub-sample's normal turns
    from the pixel's mean normal beyond the splat's normal test are split as well (only such pixels are added).
    Their samples, which the splat would test against the mean normal and drop, stay on their sub-samples: a
    still's AO there is at least 5x closer (MSE; 22x when written) to the reference (2 x 2 samples, 256 AO rays)
    than without, and no further elsewhere."""
    vol, cam, ref, g, fs, split = pillars_split()
    turned = GBuffer(**{**g.__dict__, "edges": aosr.split_edges(g, cam, fs.plane_tol, fs.reproject_normal)})
    added = (turned.edges.index >= 0) & (split.edges.index < 0)
    assert added.sum() >= 10 and np.all(turned.edges.index[split.edges.index >= 0] >= 0)
    e = g.edges.index[added]
    n = g.normal[added] / np.linalg.norm(g.normal[added], axis=1, keepdims=True)
    dots = np.einsum("esk,ek->es", g.edges.normal[e], n)
    assert np.all(np.any((g.edges.surface[e] >= 0) & (dots < fs.reproject_normal), 1))
    rest = (g.coverage > 0) & ~added
    errs = {}
    for name, gv in (("turned", turned), ("off the plane only", split)):
        ao = still_ao(vol, cam, gv, fs)
        errs[name] = [float(np.mean((ao[m] - ref.ao[m]) ** 2)) for m in (added, rest)]
    assert errs["turned"][0] < errs["off the plane only"][0] / 5, errs
    assert errs["turned"][1] < 1.02 * errs["off the plane only"][1], errs


def test_edge_pixels_not_split_take_the_mean_of_their_sub_samples_ao():
    """aosr.pixel_samples: at an edge pixel that split_edges leaves out, AO is the mean over its sub-samples that
    hit (within noise of 1024-ray AO there, not of AO at its mean point), one sample at the pixel's point; its
    other samples are sample_points'. On the block on a slab a 256-ray still's AO at those edge pixels comes at
    least 3x closer (MSE; 6.5x when written) to the reference (2 x 2 samples, 256 AO rays) than with AO at their
    mean points, and no further elsewhere: one sample, not four (four outweighed the interior's own)."""
    vol, cam = corner_scene()
    ref = render_gbuffer(vol, cam, 0.5, ssaa=2, ao_samples=256)
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    fs = aosr.FilterSettings()
    split = GBuffer(**{**g.__dict__, "edges": aosr.split_edges(g, cam, fs.plane_tol, fs.reproject_normal)})
    rows, cols = np.nonzero(g.coverage > 0)
    pts, ao = aosr.pixel_samples(as_scene(vol, 0.5), g, split, rows, cols, 0, 4, 256, 0)
    plain = aosr.sample_points(split, rows, cols, 0, 4)
    for a, b in zip(pts, plain):
        np.testing.assert_array_equal(a, b)
    mine = (g.edges.index[rows, cols] >= 0) & (split.edges.index[rows, cols] < 0)
    own = np.zeros(len(ao), bool)   # the first len(rows) are the pixels' own (split ones' sub-samples follow)
    own[:len(rows)] = mine
    assert own.sum() > 500
    e = g.edges.index[rows[mine], cols[mine]]
    hit = g.edges.surface[e] >= 0
    exact = np.zeros(hit.shape)
    exact[hit] = ao_at_points(vol, 0.5, g.edges.position[e][hit], g.edges.normal[e][hit], samples=1024, seed=9)
    mean = exact.sum(1) / hit.sum(1)
    at_mean = ao_at_points(vol, 0.5, pts.position[own], pts.normal[own], samples=1024, seed=9)
    d_own, d_at_mean = (float(np.mean((a - mean) ** 2)) for a in (ao[own], at_mean))
    assert np.abs(ao[own] - mean).max() < 0.03 and d_own < 0.5 * d_at_mean, (d_own, d_at_mean)
    rest = aosr.SurfacePoints(*(a[~own] for a in plain))   # the other points: sample_ao's, as their own call
    np.testing.assert_array_equal(ao[~own], aosr.sample_ao(vol, 0.5, rest, 256, seed=0))
    edge = (g.edges.index >= 0) & (split.edges.index < 0) & (g.coverage > 0)
    errs = {}
    for every in (True, False):
        out = still_ao(vol, cam, split, fs, rays=256, every_edge_of=g if every else None)
        errs[every] = [float(np.mean((out[m] - ref.ao[m]) ** 2)) for m in (edge, (g.coverage > 0) & ~edge)]
    assert errs[True][0] < errs[False][0] / 3, errs
    assert errs[True][1] < 1.05 * errs[False][1], errs


def test_stratified_ao_converges_faster_than_independent_rays():
    """Why FilterSettings.rays_power > 1: the AO rays are stratified (ao.py), so at fixed surface points the
    estimate's variance falls at least as fast as rays^-rays_power (block on a slab: rays^-1.9 from 16 to 256
    rays when written; four training volumes rays^-1.6..-1.7), faster than independent rays' 1 / rays."""
    vol, cam = corner_scene()
    g = render_gbuffer(vol, cam, 0.5)
    rows, cols = np.nonzero(g.coverage >= 1)
    pts = aosr.SurfacePoints(g.position[rows, cols], g.normal[rows, cols], np.zeros(len(rows), np.int32))
    var = [float(np.mean(np.subtract(*(aosr.sample_ao(vol, 0.5, pts, rays, seed=s) for s in (1, 2))) ** 2)) / 2
           for rays in (16, 256)]
    assert var[0] / var[1] > 16.0 ** aosr.FilterSettings().rays_power, var


def pillars_split():
    """pillars_scene with its reference (2 x 2 samples, 256 AO rays), its edge-supersampled passes g, the default
    FilterSettings and g with the edges of aosr.split_edges."""
    vol, cam = pillars_scene()
    ref = render_gbuffer(vol, cam, 0.5, ssaa=2, ao_samples=256)
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    fs = aosr.FilterSettings()
    return vol, cam, ref, g, fs, GBuffer(**{**g.__dict__, "edges": aosr.split_edges(g, cam, fs.plane_tol)})


def test_edge_pixels_over_a_depth_step_take_their_ao_at_their_sub_samples():
    """Two pillars on a slab seen from above: where a pillar's silhouette lies over the slab, an edge pixel's mean
    point floats between the two (aosr.split_edges). 16 jittered sub-frames sampled and filtered there at the
    sub-samples come at least 3 dB closer to the reference (2 x 2 samples, 256 AO rays) than the same sampled
    and filtered at the pixels' mean points, and no worse at the other edge pixels (creases, silhouettes over the
    background: those keep their means) and elsewhere."""
    vol, cam, ref, g, fs, split = pillars_split()
    at_step = split.edges.index >= 0
    edge = (g.edges.index >= 0) & (g.coverage > 0)
    assert at_step.sum() > 30 and edge.sum() > 10 * at_step.sum()
    assert np.all(edge[at_step])
    errs = {}
    for name, gv in (("sub-samples", split), ("pixel means", GBuffer(**{**g.__dict__, "edges": None}))):
        ao = still_ao(vol, cam, gv, fs)
        errs[name] = [float(np.mean((ao[m] - ref.ao[m]) ** 2))
                      for m in (at_step, edge & ~at_step, (g.coverage > 0) & ~edge)]
    new, old = errs["sub-samples"], errs["pixel means"]
    assert new[0] < 0.5 * old[0], errs
    assert new[1] < 1.05 * old[1] and new[2] < 1.05 * old[2], errs


def test_an_edge_pixels_sub_samples_are_taps_of_their_own():
    """Where a pillar's silhouette lies over the slab, an edge pixel's samples come from both surfaces. Kept per
    sub-sample (Splat.edge_value, edge_count) and filtered as taps at their own points, a still's AO there is at
    least 1.6x closer (MSE; 1.9x when written) to the reference (2 x 2 samples, 256 AO rays) than with the pixel
    as one tap at its mean point, which mixes them; no worse elsewhere. The splat's sub-samples hold what landed
    on them: each edge pixel's count is its sub-samples' total."""
    vol, cam, ref, g, fs, split = pillars_split()
    at_step = split.edges.index >= 0
    rest = (g.coverage > 0) & ~at_step
    errs = {}
    for taps in (True, False):
        ao = still_ao(vol, cam, split, fs, edge_taps=taps)
        errs[taps] = [float(np.mean((ao[m] - ref.ao[m]) ** 2)) for m in (at_step, rest)]
    assert errs[True][0] < errs[False][0] / 1.6, errs
    assert errs[True][1] < 1.02 * errs[False][1], errs
    rows, cols = np.nonzero(g.coverage > 0)
    pts = aosr.sample_points(split, rows, cols, 0, 4)
    splat = aosr.SampleHistory().with_samples(pts, np.arange(len(pts.surface), dtype=np.float32), 1).splat(
        split, cam, fs)
    e = split.edges
    hit = e.surface >= 0
    assert np.array_equal(splat.edge_count > 0, hit)   # a still camera: each sub-sample its own sample
    np.testing.assert_array_equal(splat.edge_count.sum(1), splat.count.flat[e.pixels])


def test_more_rays_a_sample_narrow_the_window_as_more_samples_would():
    """FilterSettings.tuned_rays: with every pixel's count equal, samples of 4 x tuned_rays rays give the filter
    (the weighted mean: the taps' common scale cancels) what 4^rays_power x the count of tuned_rays samples gives
    (stratified rays: rays_power > 1); tuned_rays None: rays change nothing."""
    vol, cam = corner_scene()
    g = render_gbuffer(vol, cam, 0.5, edge_ssaa=2)
    rng = np.random.default_rng(3)
    value = rng.random(g.shape).astype(np.float32)
    one = (g.coverage > 0).astype(np.float32)
    fs = aosr.FilterSettings(normal_fit=None)
    many_rays = aosr.bilateral(g, cam, value, one, 4, fs, rays=4 * fs.tuned_rays)
    assert fs.rays_power > 1.0
    many_samples = aosr.bilateral(g, cam, value, 4.0 ** fs.rays_power * one, 4, fs, rays=fs.tuned_rays)
    np.testing.assert_allclose(many_rays, many_samples, atol=1e-5)
    four = aosr.bilateral(g, cam, value, 4 * one, 4, fs, rays=fs.tuned_rays)   # 1 / rays would give this
    assert np.abs(many_rays - four).max() > 0.01
    default = aosr.bilateral(g, cam, value, one, 4, fs, rays=fs.tuned_rays)
    assert np.abs(many_rays - default).max() > 0.05
    untuned = dataclasses.replace(fs, tuned_rays=None)
    np.testing.assert_array_equal(aosr.bilateral(g, cam, value, one, 4, untuned, rays=64), default)


def test_accumulation_under_a_moving_camera_converges_as_on_a_still_one():
    """AO belongs to the surface, so samples kept as surface points stay exact while the camera pans (0.4 px a
    frame here): after 24 frames the error against per-pixel AO is within 1.5x that of a still camera at the
    last frame's view. (A per-pixel buffer warped from frame to frame blurred the history: 2.7x here.)"""
    vol, _ = corner_scene()
    cams = [camera_towards((20 + 0.2 * k, 20, 8), (1.0, 0.7, 0.9), 60.0, width=96, height=72, fov_deg=45.0)
            for k in range(24)]
    ref = render_gbuffer(vol, cams[-1], 0.5, ao_samples=512)
    hit = ref.coverage > 0
    err = lambda ao: float(np.mean((ao[hit] - ref.ao[hit]) ** 2))
    pan = SRRenderer(vol, 0.5, cams, SRSettings(sr="ao"))
    errs = [err(pan.render(i, vector=False).gbuffer.ao) for i in range(24)]
    still = SRRenderer(vol, 0.5, [cams[-1]] * 24, SRSettings(sr="ao"))
    for i in range(24):
        still_err = err(still.render(i, vector=False).gbuffer.ao)
    assert errs[-1] < 0.25 * errs[0], errs
    assert errs[-1] < 1.5 * still_err, (errs[-1], still_err)


def test_unresolved_pixels_are_those_without_samples_whose_spread_exceeds_the_threshold():
    count = np.array([[0, 1, 0, 0], [0, 0, 2, 0]], np.float32)
    spread = np.array([[0.5, 0.9, 0.01, 0.3], [0.2, 0.0, 0.8, 0.03]], np.float32)
    rows, cols = aosr.unresolved_pixels(count, spread, 0.02, 10)
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (0, 3), (1, 0), (1, 3)]
    rows, cols = aosr.unresolved_pixels(count, spread, 0.02, 2)   # over budget: the widest spreads, raster order
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (0, 3)]
    assert len(aosr.unresolved_pixels(count, spread, 0.02, 0)[0]) == 0


def test_refinement_samples_where_the_filter_blurs_and_brings_ao_closer():
    """filter_frame on the block on a slab, the camera panning: the pixels it refines had no sample of their own
    and a spread above the threshold, within the budget; the (value, count) it returns are the splat of the
    history it returns (its extra samples land on their own pixels); over 12 frames the refined AO is at least
    10% closer (MSE) to per-pixel AO (512 rays) than the unrefined."""
    vol, _ = corner_scene()
    cams = [camera_towards((20 + 0.2 * k, 20, 8), (1.0, 0.7, 0.9), 60.0, width=96, height=72, fov_deg=45.0)
            for k in range(12)]
    fs = aosr.FilterSettings()
    assert fs.refine_spread > 0
    g = render_gbuffer(vol, cams[0], 0.5, edge_ssaa=2)
    pts = aosr.sample_points(g, *aosr.sample_pixels(g.coverage, 4, 0), 0, 4)
    ao = aosr.sample_ao(vol, 0.5, pts, 16, seed=0)
    asked = []

    def sample(rows, cols):
        more = aosr.sample_points(g, rows, cols, 0, 4)
        asked.append((rows, cols, len(more.surface)))
        return more, aosr.sample_ao(vol, 0.5, more, 16, seed=99)

    out, hist, splat = aosr.filter_frame(g, cams[0], aosr.SampleHistory(), pts, ao, 4, fs, sample)
    rows, cols, n_more = asked[0]
    spread = np.empty(g.shape, np.float32)
    base = aosr.SampleHistory().with_samples(pts, ao, 8).splat(g, cams[0], fs)
    first = aosr.bilateral(g, cams[0], base.value, base.count, 4, fs, spread=spread, edge_samples=base[2:])
    assert 0 < len(rows) <= fs.refine_budget * len(ao)
    assert np.all(base.count[rows, cols] == 0) and np.all(spread[rows, cols] > fs.refine_spread)
    assert len(hist.sets) == 1 and len(hist.sets[0][2]) == len(ao) + n_more   # one sub-frame, all its samples
    again = hist.splat(g, cams[0], fs)
    for a, b in zip(again, splat):
        np.testing.assert_allclose(a, b, atol=1e-6)
    # the pixels near them filtered again (the normal fit), the result is the filter's in full
    np.testing.assert_allclose(out, aosr.bilateral(g, cams[0], splat.value, splat.count, 4, fs,
                                                   edge_samples=splat[2:]), atol=1e-5)
    assert not np.array_equal(out, first)
    # and so with the mean, whose new samples are added as taps to their neighbours' sums (bilateral_scatter_kernel)
    mean = dataclasses.replace(fs, normal_fit=None)
    out_m, _, splat_m = aosr.filter_frame(g, cams[0], aosr.SampleHistory(), pts, ao, 4, mean, sample)
    np.testing.assert_allclose(out_m, aosr.bilateral(g, cams[0], splat_m.value, splat_m.count, 4, mean,
                                                     edge_samples=splat_m[2:]), atol=1e-5)
    assert len(asked) == 2 and np.abs(out_m - out).max() > 0.01   # the fit is not the mean

    ref = render_gbuffer(vol, cams[-1], 0.5, ao_samples=512)
    hit = ref.coverage > 0
    errs = {}
    for x in (0.0, fs.refine_spread):
        s = SRSettings(sr="ao", ao_filter=dataclasses.replace(fs, refine_spread=x))
        rend = SRRenderer(vol, 0.5, cams, s)
        for i in range(12):
            got = rend.render(i, vector=False).gbuffer.ao
        errs[x] = float(np.mean((got[hit] - ref.ao[hit]) ** 2))
    assert errs[fs.refine_spread] < 0.9 * errs[0.0], errs


@pytest.mark.parametrize("w,h", [(1, 1), (3, 61), (97, 5), (203, 117)])
def test_refinement_at_odd_sizes_stays_finite_and_in_range(w, h):
    """The block on a slab through the default mode (refinement on) at frame sizes the factor and the scatter's
    row bands do not divide, down to one pixel: AO finite and in [0, 1], coverage exact; where the frame is big
    enough to hold a contact, refinement ran (the history holds more samples than the regular ones)."""
    vol, _ = corner_scene()
    cams = [camera_towards((20 + 0.3 * k, 20, 8), (1.0, 0.7, 0.9), 60.0, width=w, height=h, fov_deg=45.0)
            for k in range(4)]
    rend = SRRenderer(vol, 0.5, cams, SRSettings(sr="ao"))
    for i in range(4):
        g = rend.render(i, vector=False).gbuffer
        assert g.ao.shape == (h, w) and np.all(np.isfinite(g.ao)) and g.ao.min() >= 0 and g.ao.max() <= 1
        np.testing.assert_array_equal(g.coverage, render_gbuffer(vol, cams[i], 0.5, edge_ssaa=2).coverage)
    if w * h > 10000:
        regular = len(aosr.sample_pixels(g.coverage, 4, 3)[0])
        assert len(rend._ao._prev.history.sets[-1][2]) > regular


def test_ao_mode_rejects_bad_settings():
    vol, cam = corner_scene()
    for kw in ({"ao_upscale": "nearest"}, {"ao_rays": 0}, {"accumulate": 0}, {"factor": 0}, {"ssaa": 1.5},
               {"sr": "everything"}):
        with pytest.raises(IsoSRError):
            SRRenderer(vol, 0.5, [cam], SRSettings(**{"sr": "ao", **kw}))


def test_render_cli_defaults_to_sr_ao_and_a_named_geometry_upscaler_picks_geometry(tmp_path, capsys):
    import json

    from isosr_addon.cli import main

    args = [NUT, "--iso", str(NUT_ISO), "--size", "32x24"]
    method = lambda out: json.load(open(out / "timings.json"))["method"]  # noqa: E731
    assert main(["render", *args, "--out", str(tmp_path / "default")]) == 0
    assert method(tmp_path / "default") == "ao:bilateral"
    assert main(["render", *args, "--upscale", "bilinear", "--out", str(tmp_path / "bilinear")]) == 0
    assert method(tmp_path / "bilinear") == "bilinear"
    # the classical upscaler given the networks' accumulated geometry and AO: another method (resume tells them apart)
    assert main(["render", *args, "--upscale", "bilinear", "--upscale-accumulated", "--edge-ssaa", "0",
                 "--accumulate", "2", "--out", str(tmp_path / "bilinear_acc")]) == 0
    assert method(tmp_path / "bilinear_acc") == "bilinear:accumulated"
    capsys.readouterr()
    assert main(["render", *args, "--upscale-accumulated", "--out", str(tmp_path / "alone")]) == 2
    assert "--upscale-accumulated: with --upscale" in capsys.readouterr().err
    assert main(["render", *args, "--model", "fast", "--out", str(tmp_path / "fast")]) == 0
    assert method(tmp_path / "fast").endswith("isosr_fast_x4.onnx")
    capsys.readouterr()
    assert main(["render", *args, "--sr", "ao", "--model", "fast", "--out", str(tmp_path / "both")]) == 2
    err = capsys.readouterr().err
    assert "leave out --source, --upscale and --model" in err and err.count("\n") == 1, err


def test_render_cli_ao_mode_writes_exact_geometry(tmp_path):
    from isosr_addon.cli import main

    out, ref = tmp_path / "ao", tmp_path / "gb"
    args = [NUT, "--iso", str(NUT_ISO), "--size", "90x50", "--frames", "3"]
    assert main(["render", *args, "--sr", "ao", "--out", str(out)]) == 0
    # the same edge supersampling through gbuffer's flag (render's default)
    assert main(["gbuffer", *args, "--ao-samples", "0", "--edge-ssaa", str(SRSettings().edge_ssaa),
                 "--out", str(ref)]) == 0
    for n in (1, 2, 3):
        a, _ = read_exr(str(out / f"{n:04d}.exr"))
        b, _ = read_exr(str(ref / f"{n:04d}.exr"))
        np.testing.assert_array_equal(a["ViewLayer.Depth.Z"], b["ViewLayer.Depth.Z"])
        np.testing.assert_array_equal(a["ViewLayer.Normal.X"], b["ViewLayer.Normal.X"])
        ao = a["ViewLayer.Ambient Occlusion.R"]
        assert np.all(np.isfinite(ao)) and ao.min() >= 0 and ao.max() <= 1
    # --accumulate is for --sr ao and the networks' accumulation (test_pipeline), not a classical upscaler
    assert main(["render", *args, "--upscale", "bilinear", "--accumulate", "4", "--out", str(tmp_path / "x")]) == 2


def test_space_to_depth_round_trip_and_layout():
    x = np.arange(2 * 8 * 12, dtype=np.float32).reshape(2, 8, 12)
    s2d = aosr.space_to_depth(x, 4)
    assert s2d.shape == (32, 2, 3)
    assert s2d[1 * 16 + 2 * 4 + 3, 1, 2] == x[1, 4 + 2, 8 + 3]    # channel c f^2 + dy f + dx at (f r + dy, f c + dx)
    np.testing.assert_array_equal(aosr.depth_to_space(s2d, 4), x)


def test_net_features_pad_and_encode_the_passes():
    vol, cam = corner_scene()
    cam = cam.with_size(70, 50)   # not a multiple of 16: padded
    rend = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao"))
    g = rend.render(0, vector=False).gbuffer
    feats = aosr.net_features(g, cam, g.ao, rend._ao._prev.count, 4)
    assert feats.shape == (len(aosr.NET_PLANES) * 16, 16, 20) and np.all(np.isfinite(feats))   # HR 64x80
    planes = aosr.depth_to_space(feats, 4)
    np.testing.assert_array_equal(planes[0, :50, :70], g.coverage)
    assert np.all(planes[0, 50:] == 0) and np.all(planes[0, :, 70:] == 0)
    np.testing.assert_array_equal(planes[5, :50, :70], np.where(g.coverage > 0, g.ao, 1.0))
    assert np.abs(planes[4]).max() <= 1.0 and 0 < planes[6].max() <= 1.0
    assert np.abs(planes[4][planes[0] > 0]).max() > 0.01   # the block relief is there to be read


def _net_features_numpy(g, camera, ao, count, factor, value, multiple=4):
    """aosr.net_features written plane by plane in numpy (the twin the kernel is checked against)."""
    H, W = g.shape
    f, m = factor, factor * multiple
    Hp, Wp = -(-H // m) * m, -(-W // m) * m
    planes = np.zeros((len(aosr.NET_PLANES), Hp, Wp), np.float32)
    cov = np.clip(g.coverage, 0, 1).astype(np.float32)
    hit = cov > 0
    planes[0, :H, :W] = cov
    planes[1:4, :H, :W] = np.moveaxis(np.where(hit[..., None], g.view_normal, 0.0), -1, 0)
    depth = np.where(hit, g.depth, 0.0).astype(np.float64)
    blocks = lambda a: a.reshape(Hp // f, f, Wp // f, f)
    dsum, dcount = np.zeros((Hp, Wp)), np.zeros((Hp, Wp))
    dsum[:H, :W], dcount[:H, :W] = depth, hit
    mean = blocks(dsum).sum((1, 3)) / np.maximum(blocks(dcount).sum((1, 3)), 1)
    mean_hr = np.repeat(np.repeat(mean, f, 0), f, 1)[:H, :W]
    foot = np.maximum(np.where(hit, g.depth, 1.0) / camera.focal_px, 1e-30)
    planes[4, :H, :W] = np.where(hit, np.clip((depth - mean_hr) / foot / aosr.NET_RELIEF, -1, 1), 0.0)
    planes[5, :H, :W] = np.where(hit, ao, 1.0)
    planes[6, :H, :W] = np.minimum(count, aosr.NET_COUNT_CAP) / aosr.NET_COUNT_CAP
    planes[7, :H, :W] = np.where(hit & (count > 0), value, planes[5, :H, :W])
    return aosr.space_to_depth(planes, f)


def test_net_features_kernel_equals_the_numpy_twin():
    """The one-pass kernel gives the planes of the plane-by-plane numpy version, on a frame not a multiple of
    16, on a second frame (history counts up to 2, fractional coverage at 2x2 supersampling) and on a box cut
    out of the frame (strided views)."""
    vol, cam = corner_scene()
    cams = [cam.with_size(70, 50), cam.with_size(70, 50)]
    rend = SRRenderer(vol, 0.5, cams, SRSettings(sr="ao", ssaa=2))
    for i in range(2):
        g = rend.render(i, vector=False).gbuffer
    value, count = rend._ao._prev.value, rend._ao._prev.count
    assert 0 < g.coverage[g.coverage < 1].max() and count.max() > 1.5
    got = aosr.net_features(g, cams[1], g.ao, count, 4, value)
    np.testing.assert_allclose(got, _net_features_numpy(g, cams[1], g.ao, count, 4, value), atol=2e-6)
    box = (slice(3, 41), slice(9, 60))
    sub = GBuffer(coverage=g.coverage[box], position=g.position[box], normal=g.normal[box],
                  view_normal=g.view_normal[box], depth=g.depth[box])
    np.testing.assert_allclose(aosr.net_features(sub, cams[1], g.ao[box], count[box], 4, value[box]),
                               _net_features_numpy(sub, cams[1], g.ao[box], count[box], 4, value[box]), atol=2e-6)


def test_covered_box_is_aligned_and_holds_the_surface():
    cov = np.zeros((100, 130), np.float32)
    assert covered_box(cov, 16, 8) is None
    cov[40:45, 70:90] = 1
    rs, cs = covered_box(cov, 16, 8)
    assert rs.start % 16 == 0 and cs.start % 16 == 0 and (rs.stop - rs.start) % 16 == 0
    assert rs.start <= 32 and rs.stop >= 53 and cs.start <= 62 and cs.stop >= 98
    assert cov[rs, cs].sum() == cov.sum()
    cov[95:, 125:] = 1   # reaching the frame's corner: clipped to the frame
    rs, cs = covered_box(cov, 16, 8)
    assert rs.stop == 100 and cs.stop == 130


def test_the_default_mode_stays_finite_inside_the_solid_and_on_an_empty_frame(sphere):
    """`--sr ao` over 4 frames from inside the sphere (every pixel covered, the wall a radius away) and of an
    isovalue above the data (nothing covered): finite passes, AO in [0, 1], the background's AO where nothing is."""
    from isosr_addon.camera import Camera, look_at

    from conftest import SPHERE_C

    inside = [Camera(matrix_world=look_at(SPHERE_C, np.add(SPHERE_C, (1.0, 0.1 * i, 0.0))), width=37, height=23,
                     clip_start=1e-3).with_fov(np.radians(70)) for i in range(4)]
    for iso, full in ((0.0, True), (float(sphere.value_range()[1]) + 1.0, False)):
        renderer = SRRenderer(sphere, iso, inside, SRSettings(sr="ao"))
        for i in range(4):
            f = renderer.render(i)
            g = f.gbuffer
            assert all(np.all(np.isfinite(x)) for x in (g.ao, g.depth, g.vector, f.combined))
            assert np.all(g.coverage == (1.0 if full else 0.0))
            assert 0.0 <= g.ao.min() and g.ao.max() <= 1.0
            if not full:
                assert np.all(g.ao == AO_BACKGROUND)


def test_the_window_floor_is_a_fraction_of_the_ao_radius_in_pixels():
    """aosr.window_floor: sigma_min_radius of the AO radius projected at the median covered depth, so the same view
    at twice the size has twice the floor in pixels (AO is as smooth on the surface); None: sigma_min; an empty
    frame: sigma_min."""
    from isosr_addon.ao import default_radius

    vol, cam = corner_scene()
    big = camera_towards((20, 20, 8), (1.0, 0.7, 0.9), 60.0, width=192, height=144, fov_deg=45.0)
    fs = aosr.FilterSettings()
    g, gb = render_gbuffer(vol, cam, 0.5), render_gbuffer(vol, big, 0.5)
    floor = aosr.window_floor(fs, as_scene(vol, 0.5), cam, g)
    depth = float(np.median(g.depth[g.coverage > 0]))
    assert floor == pytest.approx(fs.sigma_min_radius * default_radius(as_scene(vol, 0.5)) * cam.focal_px / depth)
    assert aosr.window_floor(fs, as_scene(vol, 0.5), big, gb) == pytest.approx(2 * floor, rel=0.02)
    fixed = dataclasses.replace(fs, sigma_min_radius=None)
    assert aosr.window_floor(fixed, as_scene(vol, 0.5), cam, g) == fs.sigma_min
    empty = GBuffer(**{**g.__dict__, "coverage": np.zeros_like(g.coverage)})
    assert aosr.window_floor(fs, as_scene(vol, 0.5), cam, empty) == fs.sigma_min
