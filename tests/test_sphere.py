"""The ray-caster against an analytic sphere (an OpenVDB level set written to disk and loaded back)."""
import math

import numpy as np
import pytest

from conftest import ROOT, SPHERE_C, SPHERE_R, SPHERE_VOXEL, block_volume, camera_towards
from isosr_addon.metrics import colour
from isosr_addon.passes import depth_range, network_channels
from isosr_addon.raycast import edge_map, edge_pixels, render_gbuffer
from isosr_addon.volume import load_volume, save_vdb

DIST = 10.0


def test_loaded_as_level_set(sphere):
    assert sphere.grid_class == "level set" and sphere.inside == "below"
    assert np.allclose(sphere.voxel_size, SPHERE_VOXEL)


def test_depth_at_centre_is_analytic(sphere):
    cam = camera_towards(SPHERE_C, (1, 2, 0.5), DIST, width=65, height=65)
    g = render_gbuffer(sphere, cam, 0.0)
    assert g.coverage[32, 32] == 1.0
    assert abs(g.depth[32, 32] - (DIST - SPHERE_R)) < 0.5 * SPHERE_VOXEL
    # the hit lies on the sphere
    assert abs(np.linalg.norm(g.position[32, 32] - SPHERE_C) - SPHERE_R) < 0.5 * SPHERE_VOXEL


def test_normals_unit_and_analytic(sphere):
    cam = camera_towards(SPHERE_C, (-1, 0.3, 0.7), DIST, width=96, height=72)
    g = render_gbuffer(sphere, cam, 0.0)
    hit = g.coverage == 1
    n = g.normal[hit].astype(np.float64)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    analytic = g.position[hit] - np.array(SPHERE_C)
    analytic /= np.linalg.norm(analytic, axis=1, keepdims=True)
    # away from the silhouette: surfaces facing the camera by more than ~17 degrees
    facing = g.view_normal[hit][:, 2] > 0.3
    ang = np.degrees(np.arccos(np.clip((n * analytic).sum(1), -1, 1)))[facing]
    assert facing.sum() > 1000 and ang.max() < 2.0
    # view normal = world normal in camera space, pointing at the viewer in the middle
    assert np.allclose(g.view_normal[hit], n @ cam.rotation, atol=1e-4)
    assert g.view_normal[36, 48, 2] > 0.99


def test_coverage_area_matches_disc(sphere):
    cam = camera_towards(SPHERE_C, (0.3, -1, 0.2), DIST, width=160, height=120, fov_deg=50)
    g = render_gbuffer(sphere, cam, 0.0, ssaa=4)
    r_px = cam.focal_px * math.tan(math.asin(SPHERE_R / DIST))
    area = math.pi * r_px ** 2
    assert abs(g.coverage.sum() / area - 1) < 0.01
    partial = (g.coverage > 0) & (g.coverage < 1)
    assert partial.any(), "antialiased edge expected"


PASSES = ("coverage", "position", "normal", "view_normal", "depth", "ao", "surface")


def edges_of(g, cam, k=2):
    return edge_map(g.coverage, g.surface, g.position, g.normal, g.depth, cam, k) > 0


@pytest.mark.parametrize("grow", [0, 1])
def test_edge_supersampling_casts_again_exactly_the_pixels_at_the_silhouette(sphere, grow):
    cam = camera_towards(SPHERE_C, (0.3, -1, 0.2), DIST, width=160, height=120, fov_deg=50)
    one = render_gbuffer(sphere, cam, 0.0, ao_samples=4, seed=2)
    four = render_gbuffer(sphere, cam, 0.0, ssaa=2, ao_samples=4, seed=2)
    edge = render_gbuffer(sphere, cam, 0.0, ao_samples=4, seed=2, edge_ssaa=2, edge_grow=grow)
    m = edge_pixels(one.coverage, one.surface, one.position, one.normal, one.depth, cam, 2, grow) > 0
    if grow:   # the discontinuities and the pixels beside them
        raw = edges_of(one, cam)
        assert m[raw].all() and 1.5 * raw.sum() < m.sum() < 3 * raw.sum()
    # an edge pixel is that pixel of the 2x2 frame, every other one of the 1-sample frame: every pass, AO too
    for name in PASSES:
        got = getattr(edge, name)
        assert np.array_equal(got[m], getattr(four, name)[m]), name
        assert np.array_equal(got[~m], getattr(one, name)[~m]), name
    assert edge.meta["edge_pixels"] == m.sum() and edge.meta["primary_rays"] == one.meta["primary_rays"] + 4 * m.sum()
    # a sphere's only edge is its silhouette: every pixel it crosses is cast again, and none farther than 2 px
    # (grown: 3)
    partial = (four.coverage > 0) & (four.coverage < 1)
    assert partial.sum() > 150 and m[partial].all()
    r_px = cam.focal_px * math.tan(math.asin(SPHERE_R / DIST))
    rows, cols = np.nonzero(m)
    off = np.hypot(cols + 0.5 - cam.principal_point[0], cam.height - (rows + 0.5) - cam.principal_point[1]) - r_px
    assert np.abs(off).max() < 2.0 + grow and m.sum() < (5 + 4 * grow) * partial.sum()


def test_edge_pixels_find_depth_steps_and_creases_inside_the_covered_area():
    # two boxes, the near one (8 voxels wide) in front of the far one's face: the near box's outline over the far
    # box is a depth step with the surface on both sides, and its own edges are 90-degree creases
    vol = block_volume((40, 40, 40), [((4, 4, 4), (36, 36, 10)), ((16, 16, 10), (24, 24, 30))])
    cam = camera_towards((20.0, 20.0, 20.0), (0.35, 0.25, 1.0), 60.0, width=120, height=120, fov_deg=35)
    one = render_gbuffer(vol, cam, 0.5)
    m = edges_of(one, cam)
    inner = one.coverage > 0
    for dr in (-1, 0, 1):   # pixels whose 8 neighbours are all covered: not the outer silhouette
        for dc in (-1, 0, 1):
            inner &= np.roll(np.roll(one.coverage > 0, dr, 0), dc, 1)
    # the pixels where one sample differs from 2x2 by more than a hundredth of the depth range or 0.05 in the
    # normal are the ones that alias: all of them marked, while flat faces are not
    four = render_gbuffer(vol, cam, 0.5, ssaa=2)
    near, far = depth_range(*vol.bounding_sphere(), [cam])
    a, b = network_channels(one, near, far), network_channels(four, near, far)
    aliased = inner & ((np.abs(a[4] - b[4]) > 0.01) | (np.abs(a[1:4] - b[1:4]).max(0) > 0.05))
    assert aliased.sum() > 40 and m[aliased].mean() > 0.97
    assert m[inner].mean() < 0.25


def test_edge_supersampling_gives_most_of_2x2_colour_at_a_fraction_of_its_rays():
    nut = load_volume(f"{ROOT}/demo_data/vtk_nut.vdb")
    c, r = nut.bounding_sphere()
    cam = camera_towards(c, (0.6, 0.5, 0.7), 2.6 * r, width=192, height=108, fov_deg=40)
    near, far = depth_range(c, r, [cam])
    shade = lambda g: colour(network_channels(g, near, far, with_ao=True))
    four = render_gbuffer(nut, cam, 135.44, ssaa=2)
    mse = {k: float(((shade(render_gbuffer(nut, cam, 135.44, edge_ssaa=k)) - shade(four)) ** 2).mean())
           for k in (0, 2)}
    edge = render_gbuffer(nut, cam, 135.44, edge_ssaa=2)
    assert mse[2] < 0.05 * mse[0]   # > 13 dB closer to the 2x2 frame (ad hoc: 0.8% of mse[0])
    assert edge.meta["primary_rays"] < 0.4 * four.meta["primary_rays"]


@pytest.mark.parametrize("voxel", [1e-4, 1e4])
def test_extreme_voxel_sizes_give_same_normalised_passes(tmp_path, sphere, voxel):
    """The same voxels stored with voxel size 1e-4 and 1e4 (camera scaled with them) render the same."""
    scale = voxel / SPHERE_VOXEL
    core = sphere.values[1:-1, 1:-1, 1:-1]
    path = str(tmp_path / "s.vdb")
    save_vdb(path, core, np.diag([voxel, voxel, voxel, 1.0]), sphere.background, "level set", "ls",
             sphere.active_bbox[0])
    big = load_volume(path)
    assert np.allclose(big.voxel_size, voxel)
    cam1 = camera_towards(SPHERE_C, (1, 1, 1), DIST, width=48, height=40)
    cams = camera_towards(np.array(SPHERE_C) * scale, (1, 1, 1), DIST * scale, width=48, height=40,
                          clip_start=1e-3 * scale, clip_end=1e6 * scale)
    g1 = render_gbuffer(sphere, cam1, 0.0, ao_samples=16)
    g2 = render_gbuffer(big, cams, 0.0, ao_samples=16, ao_radius=g1.meta["ao_radius"] * scale)
    for arr in (g2.coverage, g2.depth, g2.normal, g2.view_normal, g2.position, g2.ao):
        assert np.all(np.isfinite(arr))
    assert g1.hit.sum() > 300
    assert np.array_equal(g1.hit, g2.hit)
    assert np.abs(g2.depth[g1.hit] / scale - g1.depth[g1.hit]).max() < 0.01 * SPHERE_VOXEL
    assert np.abs(g2.normal - g1.normal).max() < 1e-4
    assert np.abs(g2.ao - g1.ao).max() < 1e-3


@pytest.mark.parametrize("voxel", [1e-4, 1e4])
def test_the_default_render_mode_is_the_same_at_extreme_voxel_sizes(voxel):
    """`--sr ao` (the default: full-res geometry, jittered AO accumulated and bilateral-filtered through the
    reprojection) over a 6-frame orbit of a tower on a slab (its foot a crease: real occlusion), at a size the
    factor does not divide: the same voxels at voxel size 1e-4 and 1e4 give the AO and shaded frames of voxel
    size 1, every value finite. The filter's and the reprojection's tolerances are in pixel footprints, so nothing
    in them may depend on the world's scale."""
    from conftest import block_volume
    from isosr_addon.camera import orbit_path
    from isosr_addon.pipeline import SRRenderer, SRSettings

    frames = {}
    for v in (1.0, voxel):
        vol = block_volume((40, 40, 40), [((0, 0, 0), (40, 40, 10)), ((12, 12, 10), (28, 28, 30))], voxel=v)
        c, r = vol.bounding_sphere()
        cams = orbit_path(c, r, 6, 74, 58, azimuth_start=30, azimuth_end=40, elevation=35)
        renderer = SRRenderer(vol, 0.5, cams, SRSettings(sr="ao"))
        frames[v] = [renderer.render(i) for i in range(6)]
    for a, b in zip(frames[1.0], frames[voxel]):
        for f in (a, b):
            assert all(np.all(np.isfinite(x)) for x in (f.gbuffer.ao, f.gbuffer.depth, f.gbuffer.vector, f.combined))
            assert f.gbuffer.ao.min() >= 0 and f.gbuffer.ao.max() <= 1
        hit = a.gbuffer.coverage > 0
        assert hit.sum() > 500 and np.array_equal(hit, b.gbuffer.coverage > 0)
        assert np.abs(a.gbuffer.ao - b.gbuffer.ao).max() < 1e-3
        assert np.abs(a.combined - b.combined).max() < 2e-3
    assert frames[1.0][-1].gbuffer.ao[hit].std() > 0.02   # real occlusion, not a constant that passes anyway
