"""Ground-truth AO against analytic values of the cosine-weighted visibility integral."""
import numpy as np

from conftest import SPHERE_C, block_volume, camera_towards
from isosr_addon.ao import ao_at_points
from isosr_addon.raycast import render_gbuffer

FLOOR = ((0, 0, 0), (80, 80, 10))        # top face at z = 9.5
WALL_X = ((0, 0, 0), (10, 80, 60))       # face at x = 9.5
WALL_Y = ((0, 0, 0), (80, 10, 60))       # face at y = 9.5
SHAPE = (80, 80, 60)
ISO = 0.5
AO_KW = dict(samples=1024, radius=500.0, falloff=False)


def floor_points(xs, y=40.0):
    pts = np.array([[x, y, 9.5] for x in xs], float)
    return pts, np.tile([0.0, 0.0, 1.0], (len(xs), 1))


def test_open_floor_is_unoccluded():
    vol = block_volume(SHAPE, [FLOOR])
    pts, nrm = floor_points([20.0, 40.0, 60.0])
    assert np.all(ao_at_points(vol, ISO, pts, nrm, **AO_KW) > 0.995)


def test_floor_at_a_wall_is_half_occluded():
    vol = block_volume(SHAPE, [FLOOR, WALL_X])
    pts, nrm = floor_points([10.0])
    ao = ao_at_points(vol, ISO, pts, nrm, **AO_KW)
    assert abs(ao[0] - 0.5) < 0.03


def test_floor_in_a_corner_is_quarter_open():
    vol = block_volume(SHAPE, [FLOOR, WALL_X, WALL_Y])
    ao = ao_at_points(vol, ISO, [[10.0, 10.0, 9.5]], [[0, 0, 1.0]], **AO_KW)
    assert abs(ao[0] - 0.25) < 0.03


def wall_ao(a, h, half_len):
    """Analytic cosine-weighted AO next to a wall of height h at distance a, over a floor; the wall is cut off
    where rays would leave the box sideways (|y| > half_len). occluded(phi) = h^2 cos^2 / (a^2 + h^2 cos^2) / 2."""
    phi = np.linspace(np.pi / 2, 3 * np.pi / 2, 200001)[1:-1]
    c2 = np.cos(phi) ** 2
    reach = np.abs(a * np.tan(phi)) < half_len
    occl = np.where(reach, 0.5 * h * h * c2 / (a * a + h * h * c2), 0.0)
    integral = np.sum(0.5 * (occl[1:] + occl[:-1]) * np.diff(phi))   # trapezoid rule (np.trapz is gone in numpy 2)
    return 1.0 - integral / np.pi


def test_ao_rises_with_distance_from_the_wall_as_analytic():
    long_shape = (80, 400, 60)
    vol = block_volume(long_shape, [((0, 0, 0), (80, 400, 10)), ((0, 0, 0), (10, 400, 60))])
    xs = [10.0, 11.0, 13.0, 17.0, 25.0, 41.0]
    pts, nrm = floor_points(xs, y=200.0)
    ao = ao_at_points(vol, ISO, pts, nrm, **AO_KW)
    assert np.all(np.diff(ao) > 0), ao
    # rays start AO_OFFSET = 1 voxel above the floor: the wall (top at z = 59.5) rises 49 voxels above them
    expected = np.array([wall_ao(x - 9.5, 49.0, 200.0) for x in xs])
    assert np.abs(ao - expected).max() < 0.02, (ao, expected)


def test_falloff_only_brightens_and_radius_limits():
    vol = block_volume(SHAPE, [FLOOR, WALL_X])
    pts, nrm = floor_points([12.0, 20.0])
    hard = ao_at_points(vol, ISO, pts, nrm, samples=512, radius=30.0, falloff=False)
    soft = ao_at_points(vol, ISO, pts, nrm, samples=512, radius=30.0, falloff=True)
    near = ao_at_points(vol, ISO, pts, nrm, samples=512, radius=5.0, falloff=False)
    assert np.all(soft > hard) and np.all(near > hard)
    assert near[1] > 0.999  # the wall is 10.5 voxels away: out of reach for R = 5


def test_convex_sphere_is_open(sphere):
    cam = camera_towards(SPHERE_C, (0.4, -1, 0.3), 10.0, width=48, height=48)
    g = render_gbuffer(sphere, cam, 0.0, ao_samples=128, ao_radius=20.0, ao_falloff=False)
    assert g.hit.sum() > 200 and g.ao[g.hit].min() >= 0.99


def test_render_path_matches_point_path_and_is_deterministic():
    """AO fused into the ray-caster equals the point-wise AO at the same hits (up to the sample rotation)."""
    vol = block_volume(SHAPE, [FLOOR, WALL_X, WALL_Y])
    cam = camera_towards((25.0, 25.0, 9.5), (0.6, 0.5, 1.0), 50.0, width=40, height=30)
    kw = dict(ao_samples=256, ao_radius=40.0, ao_falloff=True, seed=3)
    g = render_gbuffer(vol, cam, ISO, **kw)
    assert np.array_equal(g.ao, render_gbuffer(vol, cam, ISO, **kw).ao)
    hit = g.coverage == 1
    ref = ao_at_points(vol, ISO, g.position[hit], g.normal[hit], samples=256, radius=40.0, falloff=True, seed=9)
    err = np.abs(g.ao[hit] - ref)
    assert hit.sum() > 500 and err.mean() < 0.01 and err.max() < 0.06
    assert g.ao[hit].min() < 0.5 < g.ao[hit].max()


def test_supersampled_pixels_split_their_ao_rays_so_that_edges_stay_about_as_quiet_as_one_point():
    """An edge pixel cast 2x2 (edge_ssaa 2) shares its 64 AO rays among the sub-samples that hit, interleaved
    (kernels.ao_point): each sub-sample's 16 rays cover the whole hemisphere. Its seed-to-seed AO noise (ball on
    a slab: silhouettes, the contact) is then within a few times that of 64 rays at one point of the pixel (2.8x
    when measured); runs of consecutive rays, a quarter of the elevations each, gave 16x."""
    from test_aosr import ball_on_slab, ball_on_slab_camera

    vol = ball_on_slab()
    cam = ball_on_slab_camera(96, 72)
    edged = {s: render_gbuffer(vol, cam, 0.5, edge_ssaa=2, ao_samples=64, seed=s) for s in (1, 2, 3, 4)}
    point = {s: render_gbuffer(vol, cam, 0.5, ao_samples=64, seed=s) for s in (1, 2, 3, 4)}
    edge = np.zeros(edged[1].shape, bool)
    edge.flat[edged[1].edges.pixels] = True
    sel = edge & (edged[1].coverage > 0) & (point[1].coverage > 0)
    assert sel.sum() > 300

    def noise(frames):   # half the mean squared difference of two seeds, two pairs
        return np.mean([np.mean((frames[a].ao - frames[b].ao)[sel] ** 2) / 2 for a, b in ((1, 2), (3, 4))])

    assert noise(point) > 0
    assert noise(edged) < 6 * noise(point), (noise(edged), noise(point))
