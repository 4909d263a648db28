"""resolve.py: exact jittered samples kept over frames, resolved into upscaled geometry."""
import dataclasses
import functools

import numpy as np

from isosr_addon import pipeline, raycast
from isosr_addon.camera import orbit_path
from isosr_addon.pipeline import SRRenderer, SRSettings, jittered_lr_camera
from isosr_addon.raycast import recast_edges, render_gbuffer
from isosr_addon.resolve import GeometryHistory, ResolveSettings, resolve_geometry
from isosr_addon.scene import as_scene

from conftest import SPHERE_C, block_volume, camera_towards

# blocks on a floor: flat faces at several slants, silhouettes and depth steps
BLOCKS = block_volume((48, 48, 32), [((0, 0, 0), (48, 48, 6)), ((8, 8, 6), (20, 20, 24)),
                                     ((26, 10, 6), (40, 18, 16))])


def cameras(frames, degrees):
    c, r = BLOCKS.bounding_sphere()
    return orbit_path(c, r, frames, 90, 70, azimuth_start=20.0, azimuth_end=20.0 + degrees * (frames - 1),
                      elevation=35.0, distance=2.2)


def history_of(cams, rs=ResolveSettings(), volume=BLOCKS, iso=0.5):
    """The hits of each camera's jittered LR ray-cast (phase = its index), as a render keeps them."""
    h = GeometryHistory()
    for i, cam in enumerate(cams):
        g = render_gbuffer(volume, jittered_lr_camera(cam, 4, i)[0], iso)
        hit = g.coverage > 0
        h = h.with_samples(g.position[hit], g.normal[hit], rs.history)
    return h


def perturbed(g, cam):
    """g with its depth 3% too far, its normals turned 0.3 rad about the view axis, the positions following, and
    one pixel in five uncovered: an upscaler's error, well inside the hidden-sample tolerance."""
    c, s = np.cos(0.3), np.sin(0.3)
    turn = cam.rotation @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ cam.rotation.T
    out = dataclasses.replace(g, depth=g.depth * 1.03, normal=(g.normal @ turn.T).astype(np.float32),
                              coverage=g.coverage.copy())
    out.view_normal = (out.normal @ cam.rotation).astype(np.float32)
    out.position = cam.points_at_depth(out.depth, g.coverage > 0)
    out.coverage[::5, ::3][out.coverage[::5, ::3] > 0] = 0.0
    return out


def interior(g):
    """Fully covered pixels whose 3x3 neighbourhood lies on one flat face (equal normals)."""
    n = g.normal
    ok = g.coverage >= 1.0
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            sh = np.roll(np.roll(n, dr, 0), dc, 1)
            ok &= np.abs(sh - n).max(-1) < 1e-4
            ok &= np.roll(np.roll(g.coverage, dr, 0), dc, 1) >= 1.0
    ok[[0, -1], :] = ok[:, [0, -1]] = False
    return ok


def test_a_still_camera_s_jitter_cycle_resolves_the_exact_geometry():
    """After 16 jitter phases every pixel of a still camera has its own exact sample: on flat faces the resolved
    normal and depth are the exact ones but for the upscaler's weak prior (0.3 against ~1.6 of sample weight,
    so under 0.2 of its error stays), the position lies on the pixel's ray at the resolved depth, and the
    pixels the upscaler left uncovered are covered again."""
    cam = cameras(1, 0.0)[0]
    exact = render_gbuffer(BLOCKS, cam, 0.5)
    g = perturbed(exact, cam)
    dropped = (exact.coverage >= 1.0) & (g.coverage == 0)
    own = resolve_geometry(g, cam, history_of([cam] * 16), ResolveSettings())
    assert own >= (exact.coverage >= 1.0).sum()   # every covered pixel has a sample of its own
    at = interior(exact)
    assert at.sum() > 1000
    before = perturbed(exact, cam)
    for name in ("normal", "depth"):
        e0 = np.abs(getattr(before, name) - getattr(exact, name))[at].max()
        e1 = np.abs(getattr(g, name) - getattr(exact, name))[at].max()
        assert e1 < 0.2 * e0, (name, e1, e0)
    np.testing.assert_allclose(g.view_normal, g.normal @ cam.rotation, atol=1e-5)
    hit = g.coverage > 0
    np.testing.assert_allclose(g.position[hit], cam.points_at_depth(g.depth, hit)[hit], rtol=0, atol=1e-4)
    assert (g.coverage[dropped] == 1.0).all()


def test_samples_reproject_from_a_moving_camera_and_hidden_ones_are_ignored():
    """Samples of 16 earlier frames of an orbit (1 degree apart) land where their surface is in the last one:
    on flat faces the resolved depth and normal come within 0.35 of the upscaler's error (pixels without a
    sample of their own keep more of it). Samples farther than hidden_tol behind the upscaled surface change
    nothing: with the upscaled depth halved, every covered pixel keeps its values."""
    cams = cameras(17, 1.0)
    cam = cams[-1]
    exact = render_gbuffer(BLOCKS, cam, 0.5)
    hist = history_of(cams[:16])
    g = perturbed(exact, cam)
    resolve_geometry(g, cam, hist, ResolveSettings())
    at = interior(exact)
    before = perturbed(exact, cam)
    for name in ("normal", "depth"):
        e0 = np.abs(getattr(before, name) - getattr(exact, name))[at].mean()
        e1 = np.abs(getattr(g, name) - getattr(exact, name))[at].mean()
        assert e1 < 0.35 * e0, (name, e1, e0)

    near = perturbed(exact, cam)
    near.depth *= 0.5
    near.position = cam.points_at_depth(near.depth, near.coverage > 0)
    kept = dataclasses.replace(near, normal=near.normal.copy(), depth=near.depth.copy(),
                              coverage=near.coverage.copy())
    resolve_geometry(near, cam, hist, ResolveSettings())
    covered = kept.coverage > 0
    np.testing.assert_array_equal(near.depth[covered], kept.depth[covered])
    np.testing.assert_array_equal(near.normal[covered], kept.normal[covered])


def test_an_empty_history_or_frame_changes_nothing():
    cam = cameras(1, 0.0)[0]
    exact = render_gbuffer(BLOCKS, cam, 0.5)
    g = perturbed(exact, cam)
    ref = perturbed(exact, cam)
    assert resolve_geometry(g, cam, GeometryHistory(), ResolveSettings()) == 0
    np.testing.assert_array_equal(g.normal, ref.normal)
    away = cam.crop(0, 0, 90, 70)   # samples behind a camera turned around see nothing
    turned = dataclasses.replace(away, matrix_world=away.matrix_world @ np.diag([-1.0, 1.0, -1.0, 1.0]))
    assert resolve_geometry(g, turned, history_of([cam] * 4), ResolveSettings()) == 0
    np.testing.assert_array_equal(g.normal, ref.normal)


def test_the_upscaler_s_detail_is_kept_and_only_its_offset_corrected(sphere):
    """On a sphere, where the normal turns from pixel to pixel, an upscaler whose normals are exact but for a
    constant offset b: with the full transport (a sample carries to a neighbour the upscaled normal's change
    between them) every pixel's error stays along b, where the plain mean of the neighbours' samples (transport
    0) adds the curvature's, about 0.02 a pixel here; the error is linear in the transport (the default 0.5 lies
    halfway); and where a pixel has a sample of its own (4 jitter phases: one pixel in four) it shrinks to 0.3 /
    1.3 of b."""
    cam = camera_towards(SPHERE_C, (0.3, 0.4, 1.0), 9.0, width=96, height=96)
    exact = render_gbuffer(sphere, cam, 0.0)
    b = np.array([0.05, -0.03, 0.04], np.float32)
    unit = b / np.linalg.norm(b)
    covered = exact.coverage > 0
    own = np.zeros(exact.shape, bool)
    for phase in range(4):
        _, dy, dx = jittered_lr_camera(cam, 4, phase)
        own[dy::4, dx::4] = True
    hist = history_of([cam] * 4, volume=sphere, iso=0.0)
    inner = exact.coverage >= 1.0
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            inner &= np.roll(np.roll(exact.coverage, dr, 0), dc, 1) >= 1.0
    assert inner.sum() > 2000
    err = {}
    for transport in (0.0, 0.5, 1.0):
        g = dataclasses.replace(exact, normal=exact.normal + b * covered[..., None], coverage=exact.coverage.copy(),
                                depth=exact.depth.copy(), position=exact.position.copy(),
                                view_normal=exact.view_normal.copy())   # (resolved in place)
        resolve_geometry(g, cam, hist, ResolveSettings(transport=transport))
        err[transport] = (g.normal - exact.normal)[inner]
    across = {t: np.linalg.norm(e - (e @ unit)[:, None] * unit, axis=1) for t, e in err.items()}
    assert across[1.0].max() < 2e-3 < 0.01 < across[0.0].max(), (across[1.0].max(), across[0.0].max())
    np.testing.assert_allclose(err[0.5], 0.5 * (err[0.0] + err[1.0]), atol=1e-5)
    along = err[1.0] @ unit
    assert (along >= -1e-4).all() and (along <= np.linalg.norm(b) + 1e-4).all()
    assert along[own[inner]].max() < 0.3 / 1.3 * np.linalg.norm(b) + 1e-4, along[own[inner]].max()


def test_recast_edges_on_a_one_sample_frame_equals_the_ray_caster_s_own_edge_pass():
    """Two paths to one result: the edge pass of render_gbuffer(edge_ssaa=2) and recast_edges on the frame's
    1-sample passes (what an upscaled frame gets after the resolve) cast the same pixels with the same rays, the
    map grown (the default of both) or not; grown by a pixel, they cast the ring around the edges too, each as the
    2x2-sample frame's pixel."""
    cam = cameras(1, 0.0)[0]
    scene = as_scene(BLOCKS, 0.5)
    full = render_gbuffer(BLOCKS, cam, 0.5, ssaa=2)
    counts = {}
    for grow in (0, 1):
        edged = render_gbuffer(BLOCKS, cam, 0.5, edge_ssaa=2, edge_grow=grow)
        one = render_gbuffer(BLOCKS, cam, 0.5)
        count = recast_edges(scene, cam, one, 2, grow=grow)
        assert count == len(edged.edges.pixels) > 100
        for name in ("coverage", "position", "normal", "view_normal", "depth"):
            np.testing.assert_array_equal(getattr(one, name), getattr(edged, name), err_msg=name)
        assert 0 < np.count_nonzero((one.coverage > 0) & (one.coverage < 1)) <= count
        counts[grow] = count
    assert counts[1] > 1.5 * counts[0]
    edged = render_gbuffer(BLOCKS, cam, 0.5, edge_ssaa=2, edge_grow=0)   # the discontinuities: the ring is the rest
    grown, before = render_gbuffer(BLOCKS, cam, 0.5), render_gbuffer(BLOCKS, cam, 0.5)
    recast_edges(scene, cam, grown, 2)
    changed = (grown.coverage != before.coverage) | np.any(grown.normal != before.normal, -1)
    core = np.zeros(changed.shape, bool)
    core.flat[edged.edges.pixels] = True
    assert (changed & ~core).any()   # the ring: where one sample differs from 2x2 though no edge was seen
    for name in ("coverage", "normal", "depth"):
        np.testing.assert_allclose(getattr(grown, name)[changed], getattr(full, name)[changed], rtol=0, atol=1e-6,
                                   err_msg=name)


def test_a_geometry_sr_render_casts_its_resolved_edges_again_as_the_supersampled_ray_cast(monkeypatch):
    """An upscaled render with accumulated geometry (bilinear here: no model needed) and edge_ssaa 2: the pixels
    it changes against edge_ssaa 0 hold the 2x2-sample ray-cast's geometry exactly; they include nearly all the
    pixels a silhouette crosses (fractional coverage of the 2x2 frame), and the coverage error against that frame
    falls to under a third; the edge map grown by a pixel (the default) at least halves the normals' error left
    where the upscaled edges lie a pixel off."""
    cams = cameras(6, 0.5)
    exact = render_gbuffer(BLOCKS, cams[-1], 0.5, ssaa=2)

    def render(k):
        s = SRSettings(upscale="bilinear", classical_geometry="accumulated", ao=False, edge_ssaa=k)
        return SRRenderer(BLOCKS, 0.5, cams, s).render(len(cams) - 1, vector=False).gbuffer

    out = {k: render(k) for k in (0, 2)}
    monkeypatch.setattr(pipeline, "recast_edges", functools.partial(raycast.recast_edges, grow=0))
    ungrown = render(2)
    normal_err = {name: np.abs(g.normal - exact.normal).max(-1).mean() for name, g in (("grown", out[2]),
                                                                                      ("ungrown", ungrown))}
    assert normal_err["grown"] < 0.5 * normal_err["ungrown"], normal_err
    changed = np.any(out[2].normal != out[0].normal, -1) | (out[2].coverage != out[0].coverage)
    assert changed.sum() > 100
    for name in ("coverage", "normal", "depth"):
        np.testing.assert_allclose(getattr(out[2], name)[changed], getattr(exact, name)[changed], rtol=0,
                                   atol=1e-6, err_msg=name)
    partial = (exact.coverage > 0) & (exact.coverage < 1)
    assert changed[partial].mean() > 0.9, changed[partial].mean()
    err = {k: np.abs(g.coverage - exact.coverage).mean() for k, g in out.items()}
    assert err[2] < err[0] / 3, err

