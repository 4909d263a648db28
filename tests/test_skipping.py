"""Empty-space skipping changes the cost of a march, never its result: same hits as a plain march."""
import os

import numpy as np
import pytest

from conftest import ROOT
from isosr_addon.camera import orbit_path
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume

PASSES = ("coverage", "depth", "position", "normal", "view_normal", "surface")


def assert_same_passes(got, want, name=""):
    """Every geometry pass bit for bit: skipping and the proxy tiles change the cost, never the result."""
    for p in PASSES:
        np.testing.assert_array_equal(getattr(got, p), getattr(want, p), err_msg=f"{name}: {p}")


@pytest.mark.parametrize("iso,elev", [(135.44, 25.0), (60.0, -40.0), (220.0, 80.0)])
def test_skipping_matches_plain_march(iso, elev):
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 120, 90, azimuth_start=20.0, elevation=elev, distance=1.6)[0]
    fast = render_gbuffer(vol, cam, iso, step=0.5)
    state = vol.brick_state(iso)
    assert (state != 0).mean() > 0.2  # skipping really happens here
    plain = render_gbuffer(vol, cam, iso, step=0.5, skip_empty=False)
    assert fast.hit.sum() > 100
    assert_same_passes(fast, plain)   # the bisection brackets the grid's samples, however the march got there


def test_brick_ranges_equal_the_cell_corner_definition_in_a_fraction_of_the_memory():
    import tracemalloc

    from isosr_addon.volume import _brick_minmax

    def by_corners(v, b):   # the definition: min/max over the 8 corners of every cell, then over b^3 cells
        corners = [v[i:i + v.shape[0] - 1, j:j + v.shape[1] - 1, k:k + v.shape[2] - 1]
                   for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        cmin, cmax = np.minimum.reduce(corners), np.maximum.reduce(corners)
        nb = [-(-n // b) for n in cmin.shape]
        pad = [(0, nb[a] * b - cmin.shape[a]) for a in range(3)]
        shape = (nb[0], b, nb[1], b, nb[2], b)
        return (np.pad(cmin, pad, constant_values=np.inf).reshape(shape).min(axis=(1, 3, 5)),
                np.pad(cmax, pad, constant_values=-np.inf).reshape(shape).max(axis=(1, 3, 5)))

    rng = np.random.default_rng(0)
    for shape in [(3, 3, 3), (9, 9, 9), (10, 17, 33), (64, 40, 25)]:
        v = rng.random(shape, dtype=np.float32)
        for got, want in zip(_brick_minmax(v, 8), by_corners(v, 8)):
            np.testing.assert_array_equal(got, want)
    v = rng.random((130, 130, 66), dtype=np.float32)
    tracemalloc.start()
    _brick_minmax(v, 8)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.5 * v.nbytes    # the 8-corner version peaks near 10x the volume


def corner_uniform(v, sign, iso):
    """The definition in numpy: a trilinear cell whose 8 corners all satisfy sign * (v - iso) > 0, or none do."""
    g = sign * (v.astype(np.float64) - iso) > 0
    above = sum(g[i:i + v.shape[0] - 1, j:j + v.shape[1] - 1, k:k + v.shape[2] - 1].astype(np.int8)
                for i in (0, 1) for j in (0, 1) for k in (0, 1))
    return (above == 0) | (above == 8)


@pytest.mark.parametrize("shape", [(3, 3, 3), (5, 7, 9), (12, 10, 17), (9, 4, 33)])
def test_uniform_cell_bits_equal_the_corner_definition(shape):
    from isosr_addon.volume import volume_from_array

    rng = np.random.default_rng(sum(shape))
    v = np.cumsum(rng.normal(size=shape), axis=2).astype(np.float32)   # smooth along z: runs of uniform cells
    vol = volume_from_array(v, padded=True)
    for inside, iso in (("above", 0.3), ("below", -0.7), ("above", float(v.max()) + 1)):
        vol.inside = inside
        bits = vol.uniform_cells(iso)
        nz = shape[2] - 1
        assert bits.shape == (shape[0] - 1, shape[1] - 1, -(-nz // 8)) and bits.dtype == np.uint8
        unpacked = np.unpackbits(bits, axis=2, bitorder="little")
        want = corner_uniform(v, vol.sign, iso)
        np.testing.assert_array_equal(unpacked[..., :nz].astype(bool), want)
        assert not unpacked[..., nz:].any()   # the padding bits never mark a cell that does not exist
        if iso > v.max():
            assert want.all()
        elif min(shape) > 3:
            assert 0 < want.mean() < 1


@pytest.mark.parametrize("iso,elev", [(135.44, 25.0), (60.0, -40.0)])
def test_cell_skipping_alone_matches_plain_march(monkeypatch, iso, elev):
    """With no brick skippable, only the uniform-cell walk skips: the same hits as a march of every sample."""
    from isosr_addon.volume import Volume

    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 120, 90, azimuth_start=20.0, elevation=elev, distance=1.6)[0]
    plain = render_gbuffer(vol, cam, iso, step=0.5, skip_empty=False)
    monkeypatch.setattr(Volume, "brick_state", lambda self, iso, size=8: np.zeros(self.bricks(size)[0].shape,
                                                                                  np.int8))
    cells = render_gbuffer(vol, cam, iso, step=0.5)
    assert corner_uniform(vol.values, vol.sign, iso).mean() > 0.8   # the cells skip most of the box
    assert cells.hit.sum() > 100
    assert_same_passes(cells, plain)
    # the march reads the bits: with every cell marked uniform, rays walk through the surface
    real = Volume.uniform_cells
    monkeypatch.setattr(Volume, "uniform_cells", lambda self, iso: np.full_like(real(self, iso), 255))
    wrong = render_gbuffer(vol, cam, iso, step=0.5)
    assert wrong.hit.sum() < 0.5 * plain.hit.sum()


def no_proxy(monkeypatch):
    """Every camera ray marched from the camera, as before the proxy tiles (raycast.proxy_tiles)."""
    import isosr_addon.raycast as rc

    monkeypatch.setattr(rc, "proxy_tiles", lambda proxy, sp, camera: rc.NO_TILES)


def tiles(scene, cam):
    """The proxy tiles (lo, hi) of a scene seen by cam (raycast.proxy_tiles as it is at the call: no_proxy's
    after it)."""
    from isosr_addon.raycast import proxy_tiles

    return proxy_tiles(scene.proxy(), scene.pack()[3], cam)


def proxy_cases(sphere):
    """(name, scene, camera): a real volume framed, close up and from below, a moved pair of spheres with a box
    cut-away through them, and nested isosurfaces cut by a plane."""
    from conftest import SPHERE_C, camera_towards
    from isosr_addon.scene import Clip, Scene, Surface
    from test_scene import moved, radial_density

    nut = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = nut.bounding_sphere()
    for elev, dist in ((25.0, 3.0), (-40.0, 3.0), (60.0, 0.9)):
        yield (f"nut {elev} {dist}", Scene([Surface(nut, 135.44)]),
               orbit_path(c, r, 1, 160, 90, azimuth_start=20.0, elevation=elev, distance=dist)[0])
    C = np.asarray(SPHERE_C)
    pair = Scene([Surface(sphere, 0.0), Surface(moved(sphere, (2.0, 1.0, 0.0), 0.6), 0.0)],
                 [Clip.box(C + [6.0, 0, 0], (4.5, 6.0, 6.0))])
    yield "pair, box cut", pair, camera_towards(C, (1, 0.4, 0.2), 12.0, width=97, height=75, fov_deg=50)
    vol = radial_density()
    nested = Scene([Surface(vol, 0.0), Surface(vol, 1.0)], [Clip.plane(C, (0, 0.3, 1))])
    yield "nested, plane cut", nested, camera_towards(C, (0, 0.2, 1), 10.0, width=81, height=64, fov_deg=50)


@pytest.mark.parametrize("edge_ssaa,proxy_brick", [(0, 4), (2, 8)])
def test_proxy_tiles_change_the_cost_never_the_result(monkeypatch, sphere, edge_ssaa, proxy_brick):
    """The proxy tiles start each camera ray's march on its own sample grid where a brick that may hold a surface
    begins and stop it where the last ends: the passes are bit for bit those of marching from the camera, while
    most of a framed volume's tiles cast nothing; with the small volumes' 4^3 bricks and with the march's 8^3."""
    import isosr_addon.volume as V
    from isosr_addon.kernels import PROXY_TILE
    from isosr_addon.raycast import proxy_tiles

    if proxy_brick == V.BRICK:
        monkeypatch.setattr(V, "PROXY_FINE_BRICKS", 0)
    cases = list(proxy_cases(sphere))
    fast = {}
    for k, (name, scene, cam) in enumerate(cases):
        assert {size for _, size in scene.proxy()} == {proxy_brick}, name
        g = fast[name] = render_gbuffer(scene, cam, edge_ssaa=edge_ssaa)
        lo, hi = tiles(scene, cam)
        if proxy_brick < V.BRICK:   # inside the 8^3 bricks' tiles and depths, and on the framed views fewer
            c_lo, c_hi = proxy_tiles([(s.volume.brick_state(s.iso), V.BRICK) for s in scene.surfaces],
                                     scene.pack()[3], cam)
            used = lo <= hi
            assert (c_lo[used] <= c_hi[used]).all(), name
            assert (lo[used] >= c_lo[used] * (1 - 1e-9)).all() and (hi[used] <= c_hi[used] * (1 + 1e-9)).all()
            if k < 2:
                assert used.mean() < (c_lo <= c_hi).mean(), name
        assert lo.shape == (-(-cam.height // PROXY_TILE), -(-cam.width // PROXY_TILE)), name
        # every covered pixel lies in a used tile, within its depths
        lo_px, hi_px = (a.repeat(PROXY_TILE, 0).repeat(PROXY_TILE, 1)[:cam.height, :cam.width] for a in (lo, hi))
        hit = g.coverage > 0
        assert hit.sum() > 200 and (lo_px[hit] <= g.depth[hit]).all() and (g.depth[hit] <= hi_px[hit]).all(), name
        if k < 2:   # framed (a third of the frame covered), the used tiles are not much more than the surface's
            assert g.coverage.mean() > 0.5 * (lo <= hi).mean(), name
    no_proxy(monkeypatch)
    for name, scene, cam in cases:
        want, got = render_gbuffer(scene, cam, edge_ssaa=edge_ssaa), fast[name]
        assert_same_passes(got, want, name)
        assert got.meta["primary_rays"] == want.meta["primary_rays"]
        # and the march of every sample, skipping nothing
        assert_same_passes(got, render_gbuffer(scene, cam, edge_ssaa=edge_ssaa, skip_empty=False), name)


def test_proxy_tiles_with_bricks_behind_and_around_the_camera(monkeypatch, sphere):
    """Bricks wholly nearer than clip_start are left out, and one the near plane cuts counts as its part beyond it:
    a camera inside the solid marches every tile from clip_start, one inside the box beside the sphere (part of
    the volume behind it) culls tiles, and both give the plain cast's passes bit for bit; a frame the volume
    misses casts nothing."""
    from conftest import SPHERE_C, SPHERE_R, camera_towards
    from isosr_addon.scene import Scene, Surface

    C = np.asarray(SPHERE_C)
    scene = Scene([Surface(sphere, 0.0)])
    inside = camera_towards(C, (1, 0, 0), 0.5, width=64, height=48, fov_deg=60)
    beside = camera_towards(C + [0, 0, SPHERE_R + 0.1], (1, 0, 0.02), 2.0, width=96, height=64, fov_deg=70)
    assert np.abs(beside.position - C).max() < SPHERE_R + 0.5   # in the volume's box (its narrow band's)
    lo, hi = tiles(scene, inside)
    assert (lo <= inside.clip_start).all() and (hi > lo).all()
    lo, hi = tiles(scene, beside)
    assert 0.05 < (lo <= hi).mean() < 0.95
    got = [render_gbuffer(scene, cam, edge_ssaa=2) for cam in (inside, beside)]
    assert got[0].coverage.mean() == 1.0 and 0.05 < got[1].coverage.mean() < 0.95
    away = camera_towards(C + [0, 30.0, 0], (1, 0, 0), 10.0, width=64, height=48, fov_deg=40)
    lo, hi = tiles(scene, away)
    assert lo.shape == (6, 8) and not (lo <= hi).any()
    assert render_gbuffer(scene, away).coverage.max() == 0
    no_proxy(monkeypatch)
    for g, cam in zip(got, (inside, beside)):
        assert_same_passes(g, render_gbuffer(scene, cam, edge_ssaa=2))


def test_refined_hits_converge_to_the_crossing():
    """kernels.refine_crossing (regula falsi, Illinois): camera rays of the demo volume refined with the shipped
    number of steps lie where the same bracket refined to convergence (40 steps) does, the median within 1e-7
    voxel of view depth (the 10 bisection steps used before left ~6e-5, up to their bracket's 1.2e-4) and every
    one within 5e-3 voxel; the steps never change whether a ray hits (crossing_check asserts it)."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from crossing_check import TRUTH_STEPS, errors, hits
    from isosr_addon import kernels
    from isosr_addon.scene import as_scene

    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 480, 270, azimuth_start=50.0, elevation=25.0)[0]
    res = hits(as_scene(vol, 135.44), cam, 400, [kernels.CROSSING_STEPS, 1, TRUTH_STEPS])
    voxel = float(vol.voxel_size.min())
    shipped = errors(res[kernels.CROSSING_STEPS], res[TRUTH_STEPS], voxel)
    assert shipped["hits"] > 150
    err = np.abs(res[kernels.CROSSING_STEPS][:, 0] - res[TRUTH_STEPS][:, 0])[res[TRUTH_STEPS][:, 1] >= 0] / voxel
    assert np.median(err) < 1e-7 and shipped["depth_max"] < 5e-3
    assert errors(res[1], res[TRUTH_STEPS], voxel)["depth_max"] > shipped["depth_max"]   # the steps do refine


def test_edge_map_over_the_covered_box_equals_the_whole_frame():
    """raycast.edge_map runs edge_kernel over the covered box grown by a pixel only: on a framed view and a
    close-up (surface at the frame's border) it marks exactly the pixels the kernel marks over the whole frame."""
    from isosr_addon.kernels import edge_kernel
    from isosr_addon.raycast import edge_map

    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    for dist in (None, 1.2):
        cam = orbit_path(c, r, 1, 160, 90, azimuth_start=40.0, elevation=25.0, distance=dist)[0]
        g = render_gbuffer(vol, cam, 135.44)
        whole = np.full(g.shape, 7, np.uint8)
        edge_kernel(g.coverage, g.surface, g.position, g.normal, g.depth, float(cam.focal_px), 1.0, 0.95, 2, 0,
                    g.shape[0], 0, g.shape[1], whole)
        got = edge_map(g.coverage, g.surface, g.position, g.normal, g.depth, cam, 2, 1.0, 0.95)
        np.testing.assert_array_equal(got, whole)
        assert 0 < (got > 0).sum() < got.size
