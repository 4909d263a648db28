"""The camera model against Blender's own (bpy): projection, sensor fit, shift; orbits and camera files."""
import math

import numpy as np
import pytest

from isosr_addon.camera import Camera, load_camera_path, look_at, orbit_path, save_camera_path
from isosr_addon.errors import IsoSRError


@pytest.fixture(scope="module")
def bpy():
    import bpy as _bpy

    _bpy.ops.wm.read_homefile(use_empty=True)
    return _bpy


@pytest.mark.parametrize("fit,w,h,shift", [("AUTO", 160, 90, (0.0, 0.0)), ("AUTO", 90, 160, (0.1, -0.05)),
                                           ("VERTICAL", 160, 90, (0.0, 0.2)), ("HORIZONTAL", 64, 64, (-0.3, 0))])
def test_projection_matches_blender(bpy, fit, w, h, shift):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = w, h
    scene.render.resolution_percentage = 100
    data = bpy.data.cameras.new("c")
    data.lens, data.sensor_width, data.sensor_height, data.sensor_fit = 35.0, 32.0, 18.0, fit
    data.shift_x, data.shift_y = shift
    obj = bpy.data.objects.new("c", data)
    scene.collection.objects.link(obj)
    rng = np.random.default_rng(1)
    from isosr_addon.camera import look_at

    m = look_at((3.0, -4.0, 2.0), (0.1, 0.2, -0.3))
    obj.matrix_world = Matrix(m.tolist())
    bpy.context.view_layer.update()
    cam = Camera(matrix_world=np.array(obj.matrix_world), width=w, height=h, lens=35.0, sensor_width=32.0,
                 sensor_height=18.0, sensor_fit=fit, shift_x=shift[0], shift_y=shift[1])
    pts = rng.uniform(-1, 1, (50, 3))
    xy, depth = cam.project(pts)
    for p, q, z in zip(pts, xy, depth):
        ref = world_to_camera_view(scene, obj, Vector(p.tolist()))  # normalised (0..1 from bottom-left), depth
        assert abs(q[0] - ref.x * w) < 1e-4 and abs(q[1] - ref.y * h) < 1e-4
        assert abs(z - ref.z) < 1e-6 * abs(z)  # Blender computes in float32
    assert math.isclose(cam.fov, data.angle, rel_tol=1e-6) if fit != "VERTICAL" else \
        math.isclose(cam.fov, data.angle_y, rel_tol=1e-6)
    # pixel rays go through the projected pixel centres
    d = cam.pixel_directions()
    xy2, z2 = cam.project(cam.position + 2.5 * d)
    assert np.allclose(z2, 2.5) and np.allclose(xy2[0, 0], (0.5, h - 0.5)) and np.allclose(xy2[-1, -1], (w - 0.5, 0.5))


def test_orbit_looks_at_centre_and_frames_the_sphere():
    cams = orbit_path((1.0, 2.0, 3.0), 2.0, 8, 160, 90, elevation=30)
    assert len(cams) == 8
    for c in cams:
        xy, z = c.project(np.array([[1.0, 2.0, 3.0]]))
        assert np.allclose(xy[0], (80, 45)) and z[0] > 2.0
        # the sphere fits the narrow side: its angular radius is inside the vertical half-fov
        ang = math.asin(2.0 / np.linalg.norm(c.position - (1, 2, 3)))
        assert ang < math.atan(45 / c.focal_px)
    az = [math.degrees(math.atan2(c.position[1] - 2, c.position[0] - 1)) % 360 for c in cams]
    assert np.allclose(np.diff(az) % 360, 45.0)  # a full turn without repeating the first frame


def test_camera_file_round_trip(tmp_path):
    cams = orbit_path((0, 0, 0), 1.0, 3, 40, 30, fov_deg=55)
    path = str(tmp_path / "camera.json")
    save_camera_path(path, cams)
    back = load_camera_path(path)
    for a, b in zip(cams, back):
        assert np.allclose(a.matrix_world, b.matrix_world) and math.isclose(a.lens, b.lens)
        assert (a.width, a.height, a.clip_start) == (b.width, b.height, b.clip_start)
    assert load_camera_path(path, 80, 60)[0].width == 80
    # a hand-written file with a field of view instead of a lens
    (tmp_path / "fov.json").write_text('{"width": 10, "height": 10, "frames": [{"matrix_world": '
                                       '[[1,0,0,0],[0,1,0,0],[0,0,1,5],[0,0,0,1]], "fov_deg": 90}]}')
    c = load_camera_path(str(tmp_path / "fov.json"))[0]
    assert math.isclose(math.degrees(c.fov), 90.0) and math.isclose(c.focal_px, 5.0)


@pytest.mark.parametrize("text,msg", [("{", "not valid JSON"), ('{"frames": []}', "non-empty 'frames'"),
                                      ('{"frames": [{"lens": 50}]}', "matrix_world"),
                                      ('{"frames": [{"matrix_world": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}',
                                       "image size")])
def test_bad_camera_files(tmp_path, text, msg):
    p = tmp_path / "c.json"
    p.write_text(text)
    with pytest.raises(IsoSRError, match=msg):
        load_camera_path(str(p))


@pytest.mark.parametrize("matrix,msg", [
    ([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "no shear"),
    ([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "mirroring"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.1, 1]], "projection row"),
    ([[2, 0, 0, 5], [0, 3, 0, 0], [0, 0, 4, 0], [0, 0, 0, 1]], None),   # scale is allowed, as in Blender
])
def test_camera_matrix_must_be_a_rigid_placement(matrix, msg):
    if msg is None:
        assert np.allclose(Camera(matrix_world=np.array(matrix, float)).rotation, np.eye(3))
        return
    with pytest.raises(IsoSRError, match=msg):
        Camera(matrix_world=np.array(matrix, float))


def test_points_at_depth_are_on_each_pixels_ray_at_that_depth():
    """The fused kernel against its definition: position + depth * pixel_directions() where hit, 0 elsewhere;
    and each point projects back to its pixel centre at that depth."""
    from isosr_addon.camera import look_at

    cam = Camera(matrix_world=look_at((3.0, -2.0, 1.5), (0.0, 0.0, 0.0)), width=40, height=30, shift_x=0.1)
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 9.0, (30, 40)).astype(np.float32)
    hit = rng.random((30, 40)) > 0.3
    p = cam.points_at_depth(depth, hit)
    want = np.where(hit[..., None], cam.position + depth[..., None].astype(np.float64) * cam.pixel_directions(), 0.0)
    assert np.array_equal(p, want.astype(np.float32)) and not p[~hit].any()
    xy, z = cam.project(p[hit])
    rows, cols = np.nonzero(hit)
    assert np.allclose(z, depth[hit], rtol=1e-5)
    assert np.allclose(xy[:, 0], cols + 0.5, atol=1e-3) and np.allclose(xy[:, 1], 30 - rows - 0.5, atol=1e-3)


def test_camera_arrays_are_c_ordered_whatever_the_matrix_came_as():
    """Blender's matrices arrive transposed (Fortran order): the camera's arrays are C order all the same, so the
    kernels never compile a second version for a Blender render (the warm-up compiles the C one)."""
    m = np.asfortranarray(look_at(np.array([3.0, -2.0, 1.0]), np.zeros(3)))
    cam = Camera(matrix_world=m)
    assert cam.matrix_world.flags.c_contiguous and cam.rotation.flags.c_contiguous
    np.testing.assert_array_equal(cam.rotation, Camera(matrix_world=np.ascontiguousarray(m)).rotation)
