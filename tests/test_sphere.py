"""The ray-caster against an analytic sphere (an OpenVDB level set written to disk and loaded back)."""
import math

import numpy as np
import pytest

from conftest import SPHERE_C, SPHERE_R, SPHERE_VOXEL, camera_towards
from isosr_addon.raycast import render_gbuffer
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
