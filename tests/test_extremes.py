"""Numbers stay finite at the extremes: isovalues at the data's min/max, tiny and odd image sizes, grazing
rays, a camera inside the solid, cut solids, NaN voxels."""
import numpy as np
import pytest

from conftest import SPHERE_C, SPHERE_R, block_volume, camera_towards
from isosr_addon.camera import Camera, look_at
from isosr_addon.passes import DEPTH_BACKGROUND
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import volume_from_array


def finite(g):
    for a in (g.coverage, g.position, g.normal, g.view_normal, g.depth) + ((g.ao,) if g.ao is not None else ()):
        assert np.all(np.isfinite(a))


@pytest.fixture(scope="module")
def blob():
    x = np.linspace(-1, 1, 24)
    v = np.exp(-4 * (x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)).astype(np.float32)
    return volume_from_array(v)


def cam_for(vol, w=32, h=32):
    c, r = vol.bounding_sphere()
    return camera_towards(c, (1, 0.7, 0.4), 3 * r, width=w, height=h, fov_deg=60)


def test_iso_above_max_is_empty_and_at_min_is_full(blob):
    lo, hi = blob.value_range()
    cam = cam_for(blob)
    empty = render_gbuffer(blob, cam, hi + 1e-3, ao_samples=8)
    finite(empty)
    assert empty.coverage.max() == 0 and np.all(empty.depth == DEPTH_BACKGROUND) and np.all(empty.ao == 1)
    # iso at the minimum: every voxel (and the background, 0 < min) is inside... only where the box is
    full = render_gbuffer(blob, cam, 0.0, ao_samples=8)
    finite(full)
    # the box is the surface: it covers what the camera sees of the box, with box-face normals
    box_px = full.coverage > 0
    assert box_px.sum() > 200
    n = full.normal[full.coverage == 1]
    assert np.allclose(np.abs(n).max(1), 1.0, atol=1e-5)  # axis-aligned faces
    at_max = render_gbuffer(blob, cam, hi)
    finite(at_max)
    assert at_max.coverage.sum() <= 1.0  # at most the single peak voxel


@pytest.mark.parametrize("w,h", [(1, 1), (1919, 1079), (3, 200)])
def test_odd_sizes(blob, w, h):
    cam = cam_for(blob, w, h)
    g = render_gbuffer(blob, cam, 0.5)
    finite(g)
    assert g.coverage.shape == (h, w)
    assert g.meta["primary_rays"] == w * h   # every pixel cast (a 1 x 1 frame once took no-map for a map of 0s)
    if w * h > 1:
        assert g.coverage.sum() > 0


def test_camera_inside_the_solid_sees_the_inner_wall(sphere):
    cam = Camera(matrix_world=look_at(SPHERE_C, np.add(SPHERE_C, (1, 0, 0))), width=32, height=24,
                 clip_start=1e-3).with_fov(np.radians(70))
    g = render_gbuffer(sphere, cam, 0.0, ao_samples=8)
    finite(g)
    assert np.all(g.coverage == 1)
    assert np.abs(g.depth[12, 16] - SPHERE_R) < 0.05  # centre ray leaves the sphere at the radius
    # outward normals face away from a camera inside
    assert np.all(g.view_normal[..., 2] < 0)


def test_camera_inside_the_box_but_outside_the_solid(sphere):
    c = np.add(SPHERE_C, (0, 0, 4.0))  # in the bounding box corner region, above the sphere
    cam = Camera(matrix_world=look_at(c, SPHERE_C), width=20, height=20, clip_start=1e-3).with_fov(np.radians(40))
    g = render_gbuffer(sphere, cam, 0.0)
    finite(g)
    assert abs(g.depth[10, 10] - (4.0 - SPHERE_R)) < 0.05


def test_grazing_rays_along_a_face_stay_finite():
    vol = block_volume((40, 40, 40), [((0, 0, 0), (40, 40, 20))])   # top face at z = 19.5
    # camera in the plane of the face, looking along it: half the rays graze it
    cam = Camera(matrix_world=look_at((-30.0, 20.0, 19.5), (20.0, 20.0, 19.5)), width=33, height=33,
                 clip_start=1e-3).with_fov(np.radians(30))
    g = render_gbuffer(vol, cam, 0.5, ao_samples=8, ssaa=2)
    finite(g)
    assert g.coverage[20:].min() == 1 and g.coverage[:14].max() == 0
    # the grazing rows are edges (depth steps along the face): cast again 3x3, still finite and as 3x3 gives
    e, three = (render_gbuffer(vol, cam, 0.5, ao_samples=9, **kw) for kw in (dict(edge_ssaa=3), dict(ssaa=3)))
    finite(e)
    assert e.meta["edge_pixels"] > 0
    again = e.depth != render_gbuffer(vol, cam, 0.5, ao_samples=9).depth
    assert np.array_equal(e.depth[again], three.depth[again])


def test_nan_voxels_are_background():
    v = np.zeros((16, 16, 16), np.float32)
    v[4:12, 4:12, 4:12] = 1.0
    v[0, 0, 0] = np.nan
    v[5, 5, 5] = np.inf
    vol = volume_from_array(v)
    assert vol.nonfinite_count == 2 and np.all(np.isfinite(vol.values))
    for edge in (0, 2):
        g = render_gbuffer(vol, cam_for(vol), 0.5, ao_samples=8, edge_ssaa=edge)
        finite(g)
        assert g.coverage.sum() > 10


def test_a_volume_past_the_dense_limit_is_refused_with_the_memory_it_would_take(tmp_path):
    """Two voxels 1024 apart span 1024^3 voxels: refused before any dense allocation, with the size it needs."""
    from isosr_addon.errors import IsoSRError
    from isosr_addon.volume import MAX_DENSE_VOXELS, import_openvdb, load_volume

    vdb = import_openvdb()
    g = vdb.FloatGrid()
    g.name = "density"
    acc = g.getAccessor()
    acc.setValueOn((0, 0, 0), 1.0)
    acc.setValueOn((1023, 1023, 1023), 1.0)
    path = str(tmp_path / "huge.vdb")
    vdb.write(path, grids=[g])
    assert 1024 ** 3 > MAX_DENSE_VOXELS
    with pytest.raises(IsoSRError, match=r"spans \[1024, 1024, 1024\] voxels \(preparing it would take about 8\.0 GiB\)"):
        load_volume(path)
