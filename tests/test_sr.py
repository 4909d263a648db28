"""The SR runtime's numpy side: classical upscaling, the recurrent warp, the network encodings."""
import numpy as np
import pytest

from isosr_addon import sr
from isosr_addon.errors import IsoSRError
from isosr_addon.passes import DEPTH_BACKGROUND, denormalize_depth, depth_range, normalize_depth

from conftest import SPHERE_C, SPHERE_R, camera_towards


def test_bilinear_reproduces_a_linear_ramp_and_bicubic_a_constant_away_from_the_edges():
    h, w, f = 6, 7, 4
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    lr = np.stack([2 * xx - 3 * yy + 1])
    # HR pixel (r, c) has its centre at LR coordinate (r + 0.5) / f - 0.5
    Y, X = np.mgrid[0:h * f, 0:w * f] + 0.5
    expect = 2 * (X / f - 0.5) - 3 * (Y / f - 0.5) + 1
    inner = (slice(2 * f, (h - 2) * f), slice(2 * f, (w - 2) * f))
    up = sr.upscale(lr, f, "bilinear")[0]
    assert up.shape == (h * f, w * f)
    np.testing.assert_allclose(up[inner], expect[inner], atol=1e-4)
    # a = -0.75 (PyTorch's bicubic) reproduces constants exactly, linear ramps only to within its overshoot
    np.testing.assert_allclose(sr.upscale(np.full((1, h, w), 3.5, np.float32), f, "bicubic"), 3.5, rtol=1e-6)
    assert np.abs(sr.upscale(lr, f, "bicubic")[0][inner] - expect[inner]).max() < 0.25


def test_nearest_repeats_each_pixel_in_a_factor_block():
    lr = np.arange(12, dtype=np.float32).reshape(1, 3, 4)
    up = sr.upscale(lr, 4, "nearest")[0]
    np.testing.assert_array_equal(up, np.kron(lr[0], np.ones((4, 4))))


def test_unknown_method_is_a_clear_error():
    with pytest.raises(IsoSRError, match="bilinear"):
        sr.upscale(np.zeros((1, 2, 2)), 4, "lanczos")


def test_classical_passes_are_finalized():
    rng = np.random.default_rng(0)
    lr = rng.normal(size=(5, 8, 8)).astype(np.float32) * 2
    hr = sr.upscale_passes(lr, rng.random((8, 8)), 4, "bicubic")
    assert hr.shape == (6, 32, 32)
    assert hr[0].min() >= -1 and hr[0].max() <= 1
    np.testing.assert_allclose(np.linalg.norm(hr[1:4], axis=0), 1.0, atol=1e-5)
    assert hr[4:].min() >= 0 and hr[4:].max() <= 1


def test_warp_previous_pan_moves_content_and_brings_in_background():
    # A pan by 2 HR pixels to the right: this frame's pixel x sees the previous frame's x + 2.
    rng = np.random.default_rng(1)
    prev = np.concatenate([rng.uniform(-1, 1, (1, 16, 16)), rng.normal(size=(3, 16, 16)),
                           rng.random((2, 16, 16))]).astype(np.float32)
    flow = np.zeros((2, 16, 16), np.float32)
    flow[0] = 2.0
    w = sr.warp_previous(prev, flow)
    np.testing.assert_allclose(w[:, :, :14], prev[:, :, 2:], atol=1e-6)
    assert np.all(w[0, :, 15] == -1.0)          # from outside the frame: background mask
    assert np.all(w[1:, :, 15] == 0.0)


def test_depth_normalization_round_trip_and_background():
    cams = [camera_towards(SPHERE_C, (1, 0.2, 0.1), d) for d in (10.0, 12.0)]
    near, far = depth_range(np.array(SPHERE_C), SPHERE_R, cams)
    assert near == pytest.approx(10.0 - SPHERE_R) and far == pytest.approx(12.0 + SPHERE_R)
    depth = np.array([[near, 0.5 * (near + far)], [far, DEPTH_BACKGROUND]], np.float32)
    d01 = normalize_depth(depth, near, far)
    np.testing.assert_allclose(d01, [[0, 0.5], [1, 1]], atol=1e-6)
    back = denormalize_depth(d01, near, far, coverage=np.array([[1, 1], [1, 0]]))
    np.testing.assert_allclose(back[:, :1].ravel(), [near, far], rtol=1e-6)
    assert back[1, 1] == DEPTH_BACKGROUND


def test_camera_inside_the_bounding_sphere_keeps_a_positive_near():
    cam = camera_towards(SPHERE_C, (0, 0, 1), 0.5 * SPHERE_R, clip_start=1e-3)
    near, far = depth_range(np.array(SPHERE_C), SPHERE_R, [cam])
    assert near == pytest.approx(1e-3) and far > near


def test_missing_model_names_the_shipped_ones():
    with pytest.raises(IsoSRError, match="model not found"):
        sr.model_path("no_such_model")


def test_crop_camera_sees_exactly_its_window(sphere):
    from isosr_addon.raycast import render_gbuffer
    cam = camera_towards(SPHERE_C, (1, 0.3, 0.4), 9.0, width=40, height=30, shift_x=0.03, shift_y=-0.02)
    full = render_gbuffer(sphere, cam, 0.0)
    win = render_gbuffer(sphere, cam.crop(9, 5, 16, 12), 0.0)
    np.testing.assert_array_equal(win.coverage, full.coverage[5:17, 9:25])
    np.testing.assert_allclose(win.depth, full.depth[5:17, 9:25], rtol=1e-6)
    hr = cam.crop(9, 5, 16, 12, scale=4)
    assert (hr.width, hr.height) == (64, 48) and hr.focal_px == pytest.approx(4 * cam.focal_px)
    # the mean direction of each 4x4 HR block is its LR pixel's direction
    d_hr = hr.pixel_directions().reshape(12, 4, 16, 4, 3).mean((1, 3))
    d_lr = cam.pixel_directions()[5:17, 9:25]
    unit = lambda d: d / np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(unit(d_hr), unit(d_lr), atol=1e-6)


def test_fused_warp_kernel_equals_warp_of_the_upsampled_flow():
    rng = np.random.default_rng(4)
    hr = np.concatenate([rng.uniform(-1, 1, (1, 36, 44)), rng.normal(size=(5, 36, 44))]).astype(np.float32)
    flow = (rng.normal(size=(2, 9, 11)) * 3).astype(np.float32)
    flow[:, 0, 0] = (40.0, -30.0)   # far outside: background comes in
    a = sr.warp_previous_lr(hr, flow, 4)
    b = sr.warp_previous(hr, sr.upsample_flow(flow, 4))
    np.testing.assert_allclose(a, b, atol=2e-5)
    assert (a[0] == -1).any()
    box = (slice(8, 28), slice(4, 40))   # a part of the frame: the same pixels
    np.testing.assert_array_equal(sr.warp_previous_lr(hr, flow, 4, box), a[:, box[0], box[1]])


@pytest.mark.parametrize("method", sr.UPSCALE_METHODS)
def test_resize_kernel_equals_the_dense_resampling_matrices(method):
    """upscale's kernel against the same taps as two dense matrices, out = R x C^T per channel (odd sizes)."""
    x = np.random.default_rng(3).normal(size=(3, 5, 7)).astype(np.float32)
    f = 4
    dense = []
    for n in (5, 7):
        idx, w = sr._taps(n * f, n, f, method)
        m = np.zeros((n * f, n))
        np.add.at(m, (np.repeat(np.arange(n * f), idx.shape[1]), idx.ravel()), w.ravel())
        dense.append(m)
    expect = np.einsum("Yh,chw,Xw->cYX", dense[0], x.astype(np.float64), dense[1])
    np.testing.assert_allclose(sr.upscale(x, f, method), expect, atol=1e-5)
