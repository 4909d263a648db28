"""Screen-space flow against analytic camera motions, and warping by it."""
import math

import numpy as np
from dataclasses import replace

from conftest import SPHERE_C, camera_towards
from isosr_addon.flow import vector_pass, warp
from isosr_addon.gbuffer import centre_depth, render_frame
from isosr_addon.raycast import render_gbuffer


def interior(cov, margin=2):
    """Fully covered pixels whose neighbourhood is fully covered too (away from silhouettes)."""
    full = cov == 1
    out = full.copy()
    for dy in range(-margin, margin + 1):
        for dx in range(-margin, margin + 1):
            out &= np.roll(np.roll(full, dy, 0), dx, 1)
    return out


def shifted(cam, offset_cam):
    m = cam.matrix_world.copy()
    m[:3, 3] += cam.rotation @ np.asarray(offset_cam, float)
    return replace(cam, matrix_world=m)


def yawed(cam, theta):
    c, s = math.cos(theta), math.sin(theta)
    ry = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])
    return replace(cam, matrix_world=cam.matrix_world @ ry)


def test_translation_flow_is_f_delta_over_depth(sphere):
    cam0 = camera_towards(SPHERE_C, (1, -0.5, 0.4), 10.0, width=80, height=60)
    delta = 0.3
    cam1 = shifted(cam0, (delta, 0, 0))
    g1 = render_gbuffer(sphere, cam1, 0.0)
    v = vector_pass(g1.position, g1.coverage, cam1, cam0, None, centre_depth(sphere, cam1))
    hit = g1.coverage == 1
    assert np.allclose(v[hit, 0], cam1.focal_px * delta / g1.depth[hit], atol=1e-3)
    assert np.abs(v[hit, 1]).max() < 1e-3
    assert np.all(v[..., 2:] == 0)  # no next camera


def test_rotation_flow_is_depth_independent_and_analytic(sphere):
    cam0 = camera_towards(SPHERE_C, (0.2, 1, 0.3), 9.0, width=81, height=33)
    theta = math.radians(4.0)
    cam1 = yawed(cam0, theta)
    g1 = render_gbuffer(sphere, cam1, 0.0)
    v = vector_pass(g1.position, g1.coverage, cam1, cam0, cam0, centre_depth(sphere, cam1))
    cx, cy = cam1.principal_point
    f = cam1.focal_px
    row = 16                                  # its pixel centres lie on the optical axis' row
    assert cam1.height - row - 0.5 == cy
    x1 = np.arange(cam1.width) + 0.5
    alpha = np.arctan((x1 - cx) / f)
    expected = cx + f * np.tan(alpha - theta) - x1
    assert np.allclose(v[row, :, 0], expected, atol=1e-3)   # background fill obeys it as well
    assert np.allclose(v[row, :, 1], 0.0, atol=1e-3)
    assert np.allclose(v[..., 2:], -v[..., :2], atol=1e-6)  # ZW: the next camera is cam0 too


def test_warping_previous_frame_reproduces_current(sphere):
    cam0 = camera_towards(SPHERE_C, (-1, 0.2, 0.5), 10.0, width=96, height=64)
    cam1 = yawed(shifted(cam0, (0.6, 0.3, 0.0)), math.radians(-2.0))
    g0 = render_gbuffer(sphere, cam0, 0.0)
    g1 = render_gbuffer(sphere, cam1, 0.0)
    v = vector_pass(g1.position, g1.coverage, cam1, cam0, None, centre_depth(sphere, cam1))
    flow = v[..., :2]
    assert np.abs(flow[g1.hit]).max() > 2.0  # it really moved
    mask = interior(g1.coverage) & (warp(g0.coverage, flow) == 1)
    warped_n = warp(g0.normal, flow)
    warped_p = warp(g0.position, flow)
    assert mask.sum() > 1000
    assert np.abs(warped_n[mask] - g1.normal[mask]).max() < 0.02
    assert np.abs(warped_p[mask] - g1.position[mask]).max() < 0.02
    # without flow the frames differ: the check can fail
    assert np.abs(g0.normal[mask] - g1.normal[mask]).max() > 0.1


def test_first_frame_has_zero_flow_and_outside_is_filled(sphere):
    cam = camera_towards(SPHERE_C, (1, 0, 0), 10.0, width=16, height=16)
    g = render_gbuffer(sphere, cam, 0.0)
    v = vector_pass(g.position, g.coverage, cam, None, None, 10.0)
    assert np.all(v == 0)
    img = np.ones((16, 16), np.float32)
    out = warp(img, np.full((16, 16, 2), 100.0, np.float32), fill=-1.0)
    assert np.all(out == -1.0)


def test_the_fused_vector_pass_equals_the_flow_of_its_points(sphere):
    """vector_pass (one numba pass) = flow_towards(flow_points(...)) towards the previous and the next camera,
    the definition in numpy, bit for bit; and a missing neighbour leaves its half 0."""
    from isosr_addon.flow import flow_points, flow_towards

    cams = [camera_towards(SPHERE_C, (1, 0.2 * k, 0.3), 12.0, width=64, height=48) for k in range(3)]
    g = render_frame(sphere, cams, 1, 0.0, flow=False)
    pts = flow_points(g.position, g.coverage, cams[1], 9.0)
    v = vector_pass(g.position, g.coverage, cams[1], cams[0], cams[2], 9.0)
    assert np.array_equal(v[..., :2], flow_towards(pts, cams[0]))
    assert np.array_equal(v[..., 2:], -flow_towards(pts, cams[2]))
    assert np.abs(v).max() > 1.0 and 0.05 < g.coverage.mean() < 0.95   # motion, and both hit and background
    assert np.array_equal(vector_pass(g.position, g.coverage, cams[1], None, cams[2], 9.0)[..., :2], 0 * v[..., :2])
