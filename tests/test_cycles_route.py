"""The Cycles G-buffer route (Volume to Mesh in a temporary scene) agrees with the ray-caster."""
import os

import numpy as np
import pytest

from conftest import ROOT, SPHERE_C, SPHERE_VOXEL, camera_towards
from isosr_addon.camera import Camera, look_at
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume, save_vdb

bpy = pytest.importorskip("bpy")


def both_routes(vol, cam, iso, samples=16):
    from isosr_addon import cycles_ref
    from isosr_addon.ao import default_radius

    ours = render_gbuffer(vol, cam, iso, ssaa=2)
    scenes_before = set(bpy.data.scenes.keys())
    scene = cycles_ref.build_scene(vol.path, vol.grid_name, iso, default_radius(vol), ao=False)
    theirs, _ = cycles_ref.render(scene, cam, samples)
    cycles_ref.remove_scene(scene)
    assert set(bpy.data.scenes.keys()) == scenes_before     # the user's file is left as it was
    return ours, theirs


def agreement(ours, theirs):
    inner = (ours.coverage > 0.999) & (theirs.coverage > 0.999)
    depth = np.abs(ours.depth - theirs.depth)[inner]
    cosang = np.clip((ours.view_normal * theirs.view_normal).sum(-1)[inner], -1, 1)
    return inner.mean(), depth, np.degrees(np.arccos(cosang))


def test_routes_agree_on_a_sphere(sphere):
    cam = camera_towards(SPHERE_C, (1, 0.3, 0.5), 10.0, width=64, height=48)
    ours, theirs = both_routes(sphere, cam, 0.0)
    frac, depth, angle = agreement(ours, theirs)
    assert frac > 0.2
    assert np.median(depth) < SPHERE_VOXEL and np.percentile(depth, 95) < SPHERE_VOXEL
    assert np.median(angle) < 2.0 and np.percentile(angle, 95) < 5.0
    assert np.abs(ours.coverage.mean() - theirs.coverage.mean()) < 0.01


def test_routes_agree_on_a_real_volume():
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = camera_towards(c, (0.8, 0.5, 0.6), 2.6 * r, width=80, height=60)
    ours, theirs = both_routes(vol, cam, 135.44)
    frac, depth, angle = agreement(ours, theirs)
    voxel = float(vol.voxel_size.max())
    assert frac > 0.1
    assert np.median(depth) < voxel and np.percentile(depth, 90) < voxel
    assert np.median(angle) < 5.0


def test_a_known_point_lands_on_the_same_pixel_with_fit_and_shift(tmp_path):
    """A small cube off-centre, seen by a camera with vertical sensor fit, shift and a long lens: the centroid of
    its coverage is the same pixel in both routes and where Camera.project puts the cube's centre."""
    v = np.zeros((40, 40, 40), np.float32)
    v[24:30, 8:14, 18:24] = 1.0
    path = str(tmp_path / "cube.vdb")
    save_vdb(path, v, np.diag([0.1, 0.1, 0.1, 1.0]))
    vol = load_volume(path)
    # voxels 24..29 are inside: the centre is index 26.5 (and 10.5, 20.5)
    centre_world = vol.index_to_world[:3, :3] @ np.array([26.5, 10.5, 20.5]) + vol.index_to_world[:3, 3]
    cam = Camera(look_at((7.0, -5.0, 4.0), (2.0, 2.0, 2.0)), width=90, height=60, lens=70.0, sensor_fit="VERTICAL",
                 sensor_height=24.0, shift_x=0.08, shift_y=-0.05, clip_start=0.01, clip_end=100.0)
    ours, theirs = both_routes(vol, cam, 0.5)
    xy, _ = cam.project(centre_world[None, None, :])
    expect = np.array([xy[0, 0, 0], cam.height - xy[0, 0, 1]])   # raster (y up) -> (col, row) + 0.5
    for g in (ours, theirs):
        rows, cols = np.mgrid[0:cam.height, 0:cam.width] + 0.5
        w = g.coverage
        assert w.sum() > 4
        centroid = np.array([(cols * w).sum(), (rows * w).sum()]) / w.sum()
        assert np.abs(centroid - expect).max() < 0.75
