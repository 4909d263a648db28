"""The SR render pipeline: warping, shading, warm-up, tiling, odd sizes, long sequences, the render CLI."""
import json
import os

import numpy as np
import pytest

from isosr_addon import pipeline, sr
from isosr_addon.camera import Camera, look_at, orbit_path
from isosr_addon.cli import main
from isosr_addon.exr import read_exr
from isosr_addon.flow import screen_flow
from isosr_addon.gbuffer import centre_depth
from isosr_addon.passes import depth_range, network_channels
from isosr_addon.pipeline import Shading, SRRenderer, SRSettings, REGION_MARGIN, lr_camera, network_region
from isosr_addon.raycast import render_gbuffer
from isosr_addon.resolve import ResolveSettings
from isosr_addon.volume import load_volume

from conftest import ROOT, block_volume

DEMO = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
ISO = 135.44


@pytest.fixture(scope="module")
def nut():
    return load_volume(DEMO)


def orbit(vol, frames, w, h, **kw):
    c, r = vol.bounding_sphere()
    return orbit_path(c, r, frames, w, h, **kw)


def test_shading_matches_a_hand_computation():
    n = np.array([[[0, 0, 1], [0.6, 0, 0.8]], [[0, 0, -1], [0, 0, 1]]], np.float32)
    cov = np.array([[1, 1], [1, 0]], np.float32)
    ao = np.array([[0.5, 1.0], [1.0, 0.3]], np.float32)
    s = Shading(color=(1.0, 0.5, 0.25), ambient=0.2, diffuse=0.7, specular=0.5, shininess=4, ao_strength=0.8,
                background=(0.1, 0.2, 0.3))
    out = s(n, cov, ao)
    # pixel (0,0): n = l = v: ambient + diffuse, specular r.v = 1; AO factor 0.8 * 0.5 + 0.2 = 0.6
    np.testing.assert_allclose(out[0, 0, :3], ((0.2 + 0.7) * np.array([1, .5, .25]) + 0.5) * 0.6, rtol=1e-6)
    # pixel (0,1): n.l = 0.8, r = 2 (n.l) n - l -> r.v = 2 * 0.8 * 0.8 - 1 = 0.28
    np.testing.assert_allclose(out[0, 1, :3], (0.2 + 0.7 * 0.8) * np.array([1, .5, .25]) + 0.5 * 0.28 ** 4,
                               rtol=1e-5)
    # back face seen from the camera: two-sided, same as the front
    np.testing.assert_allclose(out[1, 0], out[0, 0] / np.array([0.6, 0.6, 0.6, 1]) * np.array([1, 1, 1, 1]),
                               rtol=1e-6)
    # mask -1 (coverage 0): exactly the background
    np.testing.assert_array_equal(out[1, 1], np.float32([0.1, 0.2, 0.3, 1.0]))
    transparent = Shading()(n, cov, ao)
    assert transparent[1, 1].tolist() == [0, 0, 0, 0]


def test_shading_kernel_equals_the_formula_in_numpy():
    """shade() runs as a numba kernel; here its docstring's formula in plain numpy, on random normals (back
    faces, grazing), fractional coverage, per-pixel or one colour, AO or none, transparent or opaque film."""
    from isosr_addon.shading import shade

    rng = np.random.default_rng(3)
    n = rng.normal(size=(40, 30, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    cov = np.clip(rng.uniform(-0.3, 1.3, (40, 30)), 0, 1).astype(np.float32)
    ao = rng.uniform(0, 1, (40, 30)).astype(np.float32)
    l = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    for color in ((0.9, 0.5, 0.2), rng.uniform(0, 1, (40, 30, 3)).astype(np.float32)):
        for spec, a, bg in ((0.0, ao, None), (0.6, ao, (0.1, 0.2, 0.3)), (0.6, None, None)):
            got = shade(n, cov, a, color=color, ambient=0.15, diffuse=0.8, specular=spec, shininess=12,
                        ao_strength=0.7, light_dir=(0.3, -0.2, 1.0), background=bg)
            facing = np.where(n[..., 2:] < 0, -n, n)
            fdl = facing @ l
            rz = np.clip(2 * fdl * facing[..., 2] - l[2], 0, 1)
            rgb = (0.15 + 0.8 * np.abs(n @ l))[..., None] * np.asarray(color) + (spec * (fdl > 0) * rz ** 12)[..., None]
            if a is not None:
                rgb = rgb * (0.7 * a + 0.3)[..., None]
            rgb = rgb * cov[..., None]
            if bg is None:
                want = np.concatenate([rgb, cov[..., None]], -1)
            else:
                want = np.concatenate([rgb + np.asarray(bg) * (1 - cov[..., None]), np.ones_like(cov)[..., None]], -1)
            assert got.shape == (40, 30, 4) and got.dtype == np.float32
            np.testing.assert_allclose(got, want, atol=2e-6)


def test_lr_camera_pads_odd_sizes_to_whole_blocks():
    cam = Camera(look_at((5, -3, 2), (0, 0, 0)), width=203, height=117)
    lr = lr_camera(cam, 4)
    assert (lr.width, lr.height) == (51, 30)
    # HR pixel (0, 0)'s direction lies inside LR pixel (0, 0): same top-left corner, 4x coarser
    hr_dirs, lr_dirs = cam.pixel_directions(), lr.pixel_directions()
    block = hr_dirs[:4, :4].reshape(-1, 3).mean(0)
    unit = lambda d: d / np.linalg.norm(d)
    np.testing.assert_allclose(unit(block), unit(lr_dirs[0, 0]), atol=1e-9)


def test_warp_of_the_previous_ground_truth_matches_the_current_on_a_pan():
    """Identity-like check of the warping: on a sideways pan, the previous frame's HR ground truth warped by the
    upsampled LR flow equals the current HR ground truth on the pixels visible in both."""
    vol = block_volume((48, 48, 48), [((6, 6, 6), (42, 42, 14)), ((14, 10, 14), (24, 36, 34)),
                                      ((28, 22, 14), (38, 30, 26))])
    c, r = vol.bounding_sphere()
    pos0 = c + np.array([2.2 * r, -0.8 * r, 1.4 * r])
    side = np.cross(c - pos0, (0, 0, 1))
    side /= np.linalg.norm(side)
    hr_cams = []
    for dx in (0.0, 0.04 * r):
        m = look_at(pos0, c)
        m[:3, 3] += dx * side        # translate only: a pure pan
        hr_cams.append(Camera(m, width=160, height=120, clip_start=1e-3 * r, clip_end=100 * r).with_fov(0.7))
    lr_cams = [lr_camera(cam, 4) for cam in hr_cams]
    near, far = depth_range(c, r, hr_cams)
    gt = [network_channels(render_gbuffer(vol, cam, 0.5, ssaa=2), near, far) for cam in hr_cams]
    lr1 = render_gbuffer(vol, lr_cams[1], 0.5)
    flow = screen_flow(lr1.position, lr1.coverage, lr_cams[1], lr_cams[0], centre_depth(vol, lr_cams[1]))
    fl = sr.upsample_flow(np.moveaxis(flow, -1, 0), 4)
    assert np.abs(fl).max() > 3   # the pan moves the image by several HR pixels
    warped = sr.warp_previous(gt[0], fl)
    # visible in both: covered now and in the warped previous, away from silhouettes and the frame edge
    both = (gt[1][0] > 0.99) & (warped[0] > 0.99)
    both[:8], both[-8:], both[:, :8], both[:, -8:] = False, False, False, False
    both &= np.isclose(gt[1][4], warped[4], atol=2e-3)   # same surface (not a disocclusion)
    assert both.mean() > 0.2
    normal_err = np.abs(warped[1:4] - gt[1][1:4]).sum(0)[both]
    assert np.median(normal_err) < 1e-3 and np.mean(normal_err < 0.05) > 0.9   # bilinear blur at box edges
    unwarped = np.abs(gt[0][1:4] - gt[1][1:4]).sum(0)[both]
    assert np.mean(unwarped > 0.05) > 5 * max(np.mean(normal_err > 0.05), 0.001)


def test_odd_sizes_give_exact_output_sizes(nut):
    cams = orbit(nut, 2, 203, 117)
    f = SRRenderer(nut, ISO, cams).render(1)
    assert f.combined.shape == (117, 203, 4) and f.gbuffer.depth.shape == (117, 203)
    assert np.isfinite(f.combined).all() and np.isfinite(f.gbuffer.depth).all()


@pytest.mark.parametrize("model", ["fast", "fast_int8"])
def test_tiled_equals_untiled(nut, model):   # both are shipped: a missing one fails here
    cams = orbit(nut, 3, 300, 220)
    whole = SRRenderer(nut, ISO, cams, SRSettings(model=model))
    tiled = SRRenderer(nut, ISO, cams, SRSettings(model=model, tile=24, tile_overlap=32))
    for i in range(3):   # through the recurrence too
        a, b = whole.render(i), tiled.render(i)
        assert np.abs(a.combined - b.combined).max() < 1e-4


def test_network_region_grows_the_covered_box_and_reaches_the_receptive_field_past_the_frame():
    cov = np.zeros((90, 160), np.float32)
    assert network_region(cov, 8) is None   # an empty frame runs no network
    cov[40:50, 70:75] = 1.0
    # margin 2 x 8 + REGION_MARGIN = 24: rows 40..49 -> [16, 74), 58 rounded up to 64 at the end; columns [46,
    # 99), 53 -> 56
    assert REGION_MARGIN == 8 and network_region(cov, 8) == ((16, 80), (46, 102))
    cov[:6] = 1.0   # at the top edge: 8 rows (the reach) past the frame, not 24
    assert network_region(cov, 8)[0] == (-8, 80)
    cov[:] = 1.0
    assert network_region(cov, 8) == ((-8, 98), (-8, 168))


def test_the_network_runs_only_around_the_surface_as_if_on_the_whole_frame(nut, monkeypatch):
    """Frame 1 equals the network run on the whole frame edge-replicated by its receptive field; through the
    recurrence it stays equal on the surface to a render whose region is the whole frame; an empty frame runs
    no network and is background."""
    cams = orbit(nut, 6, 640, 480, distance=4.0)
    own = SRSettings(network_geometry="network")   # the network's output as it is
    ren = SRRenderer(nut, ISO, cams, own)
    rf = ren.model.receptive_field
    assert rf == 2 + 2 * ren.model.card["architecture"]["blocks"]   # the fast net's convs, one pixel each
    lr = network_channels(ren.lr_passes(0), ren.near, ren.far)
    region = network_region(ren.lr_passes(0).coverage, rf)
    assert (region[0][1] - region[0][0]) * (region[1][1] - region[1][0]) < 0.8 * lr[0].size   # work saved
    pad = np.pad(lr, ((0, 0), (rf, rf), (rf, rf)), mode="edge")
    whole = ren.model.run(pad, np.zeros((6, pad.shape[1] * 4, pad.shape[2] * 4), np.float32))
    whole = whole[:, rf * 4:-rf * 4, rf * 4:-rf * 4]
    frame = ren.render(0)
    expect = ren.hr_gbuffer(whole, 0)
    np.testing.assert_allclose(frame.gbuffer.coverage, expect.coverage, atol=1e-5)
    hit = expect.coverage > 0
    np.testing.assert_allclose(frame.gbuffer.view_normal[hit], expect.view_normal[hit], atol=1e-5)
    monkeypatch.setattr(pipeline, "REGION_MARGIN", 10 ** 4)   # its region: the whole frame (+ the reach)
    big = SRRenderer(nut, ISO, cams, own)
    whole_frames = [big.render(i) for i in range(6)]
    monkeypatch.undo()
    for i in range(1, 6):
        a, b = ren.render(i), whole_frames[i]
        hit = (a.gbuffer.coverage > 0) | (b.gbuffer.coverage > 0)
        assert np.abs(a.combined - b.combined)[hit].max() < 1e-4
    c, r = nut.bounding_sphere()
    away = Camera(look_at(c + 10 * r, c + 20 * r), width=64, height=48)   # looking away from the volume
    empty = SRRenderer(nut, ISO, [away]).render(0)
    assert "inference" not in empty.timings and not empty.gbuffer.coverage.any()


def test_hr_passes_of_the_covered_box_equal_the_whole_frame_arithmetic(nut):
    cams = orbit(nut, 1, 203, 117, distance=3.0)
    ren = SRRenderer(nut, ISO, cams)
    hr = ren._step(0)[0]
    g = ren.hr_gbuffer(hr, 0)
    hr = hr[:, :117, :203]
    cov = np.clip(0.5 * hr[0] + 0.5, 0, 1)
    hit = cov > 0
    assert 0.05 < hit.mean() < 0.6
    vn = np.where(hit[..., None], np.moveaxis(hr[1:4], 0, -1), 0.0)
    depth = np.where(hit, ren.near + hr[4].astype(np.float64) * (ren.far - ren.near), 1e10)
    np.testing.assert_array_equal(g.coverage, cov)
    np.testing.assert_array_equal(g.view_normal, vn)
    np.testing.assert_allclose(g.normal, vn @ cams[0].rotation.T, atol=1e-6)
    np.testing.assert_allclose(g.depth, depth, rtol=1e-6)
    np.testing.assert_allclose(g.position, cams[0].points_at_depth(g.depth, hit), atol=1e-5 * nut.bounding_sphere()[1])
    np.testing.assert_array_equal(g.ao, np.where(hit, hr[5], 1.0))


def test_no_surface_appears_where_the_low_resolution_frame_has_none(nut):
    """The network's zero padding never reaches an output (it made faint surface dots in the frame's corners)."""
    cams = orbit(nut, 4, 320, 240, distance=4.0)
    ren = SRRenderer(nut, ISO, cams)
    for i in range(4):
        f = ren.render(i)
        lr = ren.lr_passes(i).coverage > 0
        near = np.zeros_like(lr)
        for dr in range(-2, 3):
            for dc in range(-2, 3):
                near |= np.roll(np.roll(lr, dr, 0), dc, 1)
        far = ~np.repeat(np.repeat(near, 4, 0), 4, 1)[:240, :320]
        assert far.any() and not (f.gbuffer.coverage[far] > 0).any()


def test_warmup_restart_matches_a_render_from_the_start(nut):
    cams = orbit(nut, 36, 160, 120, azimuth_end=120.0)
    full = SRRenderer(nut, ISO, cams, SRSettings(warmup=4))
    frames = [full.render(i) for i in range(20)]
    chunk = SRRenderer(nut, ISO, cams, SRSettings(warmup=4)).render(19)
    assert chunk.timings.get("warmup", 0) > 0 and chunk.gbuffer.meta["warmup_frames"] == 4
    diff = np.abs(chunk.combined - frames[19].combined)
    # (the resolved geometry's hidden-sample test reads the network's depth, which a short warm-up leaves a
    # little different: a few silhouette pixels take or drop a kept sample)
    assert np.quantile(diff, 0.999) < 0.05 and diff.max() < 0.2 and diff.mean() < 2e-3
    # without warm-up the restart is further away than with it
    cold = SRRenderer(nut, ISO, cams, SRSettings(warmup=0)).render(19)
    assert np.abs(cold.combined - frames[19].combined).mean() > diff.mean()


def test_a_300_frame_sequence_stays_finite_and_does_not_drift(nut):
    cams = orbit(nut, 300, 64, 48, azimuth_end=90.0)
    rec = SRRenderer(nut, ISO, cams, SRSettings(ao=True))
    fresh = SRRenderer(nut, ISO, cams, SRSettings(temporal=False))
    gaps = []
    for i in range(300):
        f = rec.render(i)
        assert np.isfinite(f.combined).all() and not f.cut
        if i % 50 == 49:
            g = fresh.render(i)
            gaps.append(float(np.abs(f.combined - g.combined).mean()))
    # the recurrent state adds detail, it does not run away: late frames are as close as early ones
    assert max(gaps) < 0.05 and gaps[-1] < 2 * gaps[0] + 0.01


def test_a_camera_cut_restarts_from_zeros(nut):
    c, r = nut.bounding_sphere()
    a = orbit_path(c, r, 2, 96, 64, azimuth_start=0, azimuth_end=2)
    b = orbit_path(c, r, 1, 96, 64, azimuth_start=180, elevation=-40)
    rend = SRRenderer(nut, ISO, a + b)
    frames = [rend.render(i) for i in range(3)]
    assert [f.cut for f in frames] == [False, False, True]
    # the cut frame is the network's output from an empty history, exactly; the frame before it was not
    cold = SRRenderer(nut, ISO, a + b, SRSettings(temporal=False))
    assert np.array_equal(frames[2].combined, cold.render(2).combined)
    assert not np.array_equal(frames[1].combined, cold.render(1).combined)


def test_render_cli_bilinear_end_to_end_and_only_what_is_asked(tmp_path, nut):
    out = str(tmp_path / "bil")
    args = ["render", DEMO, "--iso", str(ISO), "--size", "61x43", "--frames", "3", "--upscale", "bilinear",
            "--out", out]
    assert main(args) == 0
    names = sorted(os.listdir(out))
    assert names == ["0001.exr", "0001.png", "0002.exr", "0002.png", "0003.exr", "0003.png", "camera.json",
                     "timings.json"]
    ch, meta = read_exr(os.path.join(out, "0002.exr"))
    passes = {k.split(".")[1] for k in ch}
    assert passes == {"Combined", "Depth", "Normal", "ViewNormal", "Ambient Occlusion", "Mask", "Vector"}
    assert ch["ViewLayer.Depth.Z"].shape == (43, 61)
    t = json.load(open(os.path.join(out, "timings.json")))
    assert [f["frame"] for f in t["frames"]] == [1, 2, 3] and t["median_seconds"]["total"] > 0
    assert main(args) == 2                          # no silent overwrite
    # a still without AO: no AO pass, no Vector pass, no flow or warp stage
    still = str(tmp_path / "still")
    assert main(["render", DEMO, "--iso", str(ISO), "--size", "40x30", "--upscale", "nearest", "--no-ao",
                 "--passes", "Combined,Depth,Mask", "--out", still]) == 0
    ch, _ = read_exr(os.path.join(still, "0001.exr"))
    assert {k.split(".")[1] for k in ch} == {"Combined", "Depth", "Mask"}
    t = json.load(open(os.path.join(still, "timings.json")))["frames"][0]
    assert "flow" not in t and "warp" not in t


def test_render_cli_network_chunk_with_warmup(tmp_path):
    out = str(tmp_path / "chunk")
    assert main(["render", DEMO, "--iso", str(ISO), "--size", "80x60", "--frames", "10", "--start", "7",
                 "--warmup", "3", "--model", "fast", "--out", out]) == 0
    assert sorted(n for n in os.listdir(out) if n.endswith(".exr")) == [f"{i:04d}.exr" for i in (7, 8, 9, 10)]
    t = json.load(open(os.path.join(out, "timings.json")))["frames"]
    assert "warmup" in t[0] and "warmup" not in t[1]


def test_render_cli_errors_are_clear(tmp_path, capsys):
    assert main(["render", DEMO, "--iso", str(ISO), "--size", "40x30", "--model", "missing",
                 "--out", str(tmp_path / "m")]) == 2
    assert "model not found" in capsys.readouterr().err
    assert main(["render", DEMO, "--iso", str(ISO), "--size", "40x30", "--frames", "3", "--start", "9",
                 "--upscale", "bilinear", "--out", str(tmp_path / "s")]) == 2
    assert "--start" in capsys.readouterr().err
    assert main(["render", DEMO, "--iso", str(ISO), "--size", "40x30", "--passes", "Depth,Bogus",
                 "--upscale", "bilinear", "--out", str(tmp_path / "p")]) == 2
    assert "Bogus" in capsys.readouterr().err


def test_network_ao_rays_is_the_lr_ray_cast_ao_on_the_network_geometry_and_beats_the_inferred(nut):
    """network_ao "rays": the geometry is the network's own, the AO the LR ray-cast's (ao_rays rays, the frame's
    seed) upsampled bilinearly on the network's coverage (the pipeline's composition, checked stage by stage),
    and closer to the reference's AO than the network's inferred AO on the demo volume."""
    from isosr_addon import aosr
    from isosr_addon.bench import reference_gbuffer
    from isosr_addon.metrics import frame_metrics

    cams = orbit(nut, 3, 160, 120, distance=3.0)
    inferred = SRRenderer(nut, ISO, cams, SRSettings(model="fast", network_ao="inferred"))
    rays = SRRenderer(nut, ISO, cams, SRSettings(model="fast", network_ao="rays", ao_rays=8))
    near, far = depth_range(*nut.bounding_sphere(), cams)
    for i in range(3):
        a, b = inferred.render(i).gbuffer, rays.render(i).gbuffer
        for name in ("coverage", "normal", "depth"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        lr = render_gbuffer(nut, rays.lr_cameras[i], ISO, ao_samples=8, seed=i)
        np.testing.assert_array_equal(b.ao, aosr.bilinear_ao(lr.ao, lr.coverage, b.coverage, 4))
        assert "ao_upscale" in rays.render(i).timings
    ref = network_channels(reference_gbuffer(nut, cams[2], ISO, 2), near, far, with_ao=True)
    score = lambda g: frame_metrics(network_channels(g, near, far, with_ao=True), ref, ssim=False)["ao_psnr"]
    assert score(b) > score(a) + 3.0


def test_jittered_lr_samples_are_exactly_the_hr_pixel_centres_they_claim(nut):
    """jittered_lr_camera: at every jitter phase, LR pixel (r, c) of the shifted LR camera sees exactly what HR
    pixel (4 r + dy, 4 c + dx) does (the same ray: hit point, normal, depth), on a frame whose size is not a
    multiple of the factor; the 16 phases are the 16 pixels of a block, each once."""
    cam = orbit(nut, 1, 70, 45, distance=2.5)[0]
    hr = render_gbuffer(nut, cam, ISO)
    cells = set()
    for phase in range(16):
        jc, dy, dx = pipeline.jittered_lr_camera(cam, 4, phase)
        cells.add((dy, dx))
        lr = render_gbuffer(nut, jc, ISO)
        assert (jc.width, jc.height) == (18, 12)
        rows, cols = np.mgrid[0:12, 0:18]
        R, C = rows * 4 + dy, cols * 4 + dx
        inside = (R < 45) & (C < 70)
        R, C, rows, cols = R[inside], C[inside], rows[inside], cols[inside]
        np.testing.assert_array_equal(lr.coverage[rows, cols], hr.coverage[R, C])
        hit = hr.coverage[R, C] > 0
        assert hit.sum() > 20
        for name, tol in (("position", 1e-4), ("normal", 1e-4), ("depth", 1e-4)):
            np.testing.assert_allclose(getattr(lr, name)[rows, cols][hit], getattr(hr, name)[R, C][hit], atol=tol)
    assert cells == {(y, x) for y in range(4) for x in range(4)}


def test_accumulated_network_ao_converges_on_a_still_camera_and_continues_exactly(nut):
    """network_ao "accumulated": on a still camera the jittered samples of 16 frames cover every HR pixel, so the
    AO error against the exact surface's many-ray AO falls well below frame 1's and below the
    bilinear upsampling of each frame's LR rays ("rays"); the geometry is the network's, untouched. A chunk that
    starts at a restart equals the sequential render, and a frame rolled back (recurrent_state) renders again
    identically."""
    # blocks standing on a floor: contact shadows and crevices (the nut's AO is 1 nearly everywhere)
    blocks = block_volume((48, 48, 32), [((0, 0, 0), (48, 48, 6)), ((8, 8, 6), (20, 20, 24)),
                                         ((26, 10, 6), (40, 18, 16)), ((12, 28, 6), (36, 34, 28))])
    cam = orbit(blocks, 1, 96, 72, distance=2.2)[0]
    cams = [cam] * 17
    acc = SRRenderer(blocks, 0.5, cams, SRSettings(model="fast", network_ao="accumulated", ao_rays=4,
                                                   network_geometry="network"))
    rays = SRRenderer(blocks, 0.5, cams, SRSettings(model="fast", network_ao="rays", ao_rays=4,
                                                    network_geometry="network"))
    frames = [acc.render(i, vector=False) for i in range(17)]
    last_rays = [rays.render(i, vector=False) for i in range(17)][-1].gbuffer
    g = frames[-1].gbuffer
    np.testing.assert_array_equal(g.coverage, last_rays.coverage)
    exact = render_gbuffer(blocks, cam, 0.5, ao_samples=256, seed=99)   # the samples' own surface, many rays
    hit = (g.coverage >= 1.0) & (exact.coverage >= 1.0)
    err = lambda f: float(np.sqrt(np.mean((f.ao[hit] - exact.ao[hit]) ** 2)))
    assert err(g) < 0.6 * err(frames[0].gbuffer), (err(g), err(frames[0].gbuffer))
    assert err(g) < 0.8 * err(last_rays), (err(g), err(last_rays))
    assert "jittered_samples" in frames[-1].timings and g.position is None   # not asked for: not kept

    path = orbit(nut, 10, 64, 48, azimuth_end=20.0)
    # (the default network_geometry "accumulated": both histories continue and roll back)
    settings = SRSettings(model="fast", network_ao="accumulated", ao_rays=2, restart_every=4, warmup=4)
    seq = SRRenderer(nut, ISO, path, settings)
    passes = lambda g: np.concatenate([g.ao[None], g.coverage[None], np.moveaxis(g.normal, -1, 0), g.depth[None]])
    seq_passes = [passes(seq.render(i, vector=False).gbuffer) for i in range(10)]
    chunk = SRRenderer(nut, ISO, path, settings)
    np.testing.assert_array_equal(passes(chunk.render(7, vector=False).gbuffer), seq_passes[7])   # warms up 4-6
    state = chunk.recurrent_state()
    ahead = passes(chunk.render(8, vector=False).gbuffer)
    chunk.restore_recurrent_state(state)
    np.testing.assert_array_equal(passes(chunk.render(8, vector=False).gbuffer), ahead)
    np.testing.assert_array_equal(ahead, seq_passes[8])


def test_accumulated_network_geometry_converges_on_a_still_camera_and_a_cut_resets_it():
    """network_geometry "accumulated" (the default): on a still camera the jittered ray-cast's exact hits of 16
    frames reach every HR pixel, so the normals and depth come far closer to the exact 1-sample HR ray-cast's than
    the network's own and than on frame 1, and no more pixels' coverage differs from it; the network's recurrence
    reads its own output (the same as without). After a camera cut nothing of the history is used: the frame
    equals a render of the new view that starts at it. The convergence is the resolve's alone (edge_ssaa 0):
    against the 1-sample frame the edge re-cast's 2x2 pixels would differ (tests/test_resolve.py covers those)."""
    blocks = block_volume((48, 48, 32), [((0, 0, 0), (48, 48, 6)), ((8, 8, 6), (20, 20, 24)),
                                         ((26, 10, 6), (40, 18, 16))])
    cam = orbit(blocks, 1, 96, 72, distance=2.2)[0]
    exact = render_gbuffer(blocks, cam, 0.5)
    acc = SRRenderer(blocks, 0.5, [cam] * 17, SRSettings(model="fast", ao=False, edge_ssaa=0))
    net = SRRenderer(blocks, 0.5, [cam] * 17, SRSettings(model="fast", ao=False, network_geometry="network"))
    frames = [acc.render(i, vector=False).gbuffer for i in range(17)]
    own = [net.render(i, vector=False).gbuffer for i in range(17)][-1]
    hit = exact.coverage >= 1.0
    err = lambda g: (float(np.sqrt(np.mean((g.normal[hit] - exact.normal[hit]) ** 2))),
                     float(np.sqrt(np.mean((g.depth[hit] - exact.depth[hit]) ** 2))),
                     int(np.count_nonzero((g.coverage > 0) != (exact.coverage > 0))))
    last, first, network = err(frames[-1]), err(frames[0]), err(own)
    assert last[0] < 0.65 * network[0] and last[0] < 0.65 * first[0], (last, first, network)
    assert last[1] < 1e-3 * network[1], (last, network)   # the network leaves covered pixels at the background
    assert last[2] <= network[2], (last, network)   # pixels are covered, never uncovered (misses do not reproject)
    np.testing.assert_array_equal(acc._state[1], net._state[1])   # the recurrence: the network's own output
    # a still's `accumulate` 16: the 16 jittered ray-casts in one frame, the network once
    stills = {tol: SRRenderer(blocks, 0.5, [cam], SRSettings(model="fast", ao=False, accumulate=16, edge_ssaa=0,
                                                            resolve=ResolveSettings(centre_tol=tol)))
              .render(0, vector=False).gbuffer for tol in (ResolveSettings.centre_tol, 0.0)}
    still = err(stills[ResolveSettings.centre_tol])
    assert still[0] < 0.65 * first[0] and still[1] < 1e-3 * first[1], (still, first)
    # every pixel has a sample on its centre (its own ray-cast), which outweighs its neighbours': the normals of
    # nearly all equal the exact frame's (measured 97%, against 90% with the centre rule off)
    off = {tol: float(np.mean(np.abs(g.normal[hit] - exact.normal[hit]).max(-1) > 1e-3)) for tol, g in stills.items()}
    assert off[ResolveSettings.centre_tol] < 0.05 and off[0.0] > 2 * off[ResolveSettings.centre_tol], off
    with pytest.raises(pipeline.IsoSRError, match="more than 1 needs a geometry network's accumulated.*"
                                                  "--upscale-accumulated"):
        SRRenderer(blocks, 0.5, [cam], SRSettings(upscale="bilinear", accumulate=16))
    assert SRRenderer(blocks, 0.5, [cam], SRSettings(upscale="bilinear", accumulate=16, classical_ao="accumulated",
                                                     classical_geometry="accumulated")).settings.accumulate == 16

    far = orbit(blocks, 1, 96, 72, distance=2.2, azimuth_start=120.0)[0]   # a 90-degree jump: a cut
    cut = SRRenderer(blocks, 0.5, [cam] * 17 + [far], SRSettings(model="fast", ao=False))   # (edges re-cast)
    for i in range(17):
        cut.render(i, vector=False)
    after = cut.render(17, vector=False)
    assert after.cut
    # (the same jitter phase: frame 17 of a path whose recurrence restarts there)
    fresh = SRRenderer(blocks, 0.5, [far] * 18, SRSettings(model="fast", ao=False, restart_every=17)).render(
        17, vector=False).gbuffer
    for name in ("coverage", "normal", "depth"):
        np.testing.assert_array_equal(getattr(after.gbuffer, name), getattr(fresh, name))


def test_a_full_jitter_cycle_of_accumulated_geometry_and_ao_renders_as_sr_ao():
    """With accumulate >= factor^2 every pixel of a still is its own ray-cast and has its own AO samples, so the
    upscaler's output weighs nothing: a geometry network's frame (and a classical upscaler's, given the same
    accumulation) is exactly `--sr ao`'s with the same sub-frames, rays and edge pass. With fewer sub-frames the
    network runs, and its frame differs."""
    blocks = block_volume((48, 48, 32), [((0, 0, 0), (48, 48, 6)), ((8, 8, 6), (20, 20, 24))])
    cam = orbit(blocks, 1, 96, 72, distance=2.2)[0]
    sr_ao = SRRenderer(blocks, 0.5, [cam], SRSettings(sr="ao", accumulate=16)).render(0, vector=False)
    for settings in (SRSettings(model="fast", accumulate=16),
                     SRSettings(upscale="bilinear", classical_ao="accumulated", classical_geometry="accumulated",
                                accumulate=16)):
        r = SRRenderer(blocks, 0.5, [cam], settings)
        assert r.full_jitter_cycle and r.method == "ao:bilateral"
        frame = r.render(0, vector=False)
        np.testing.assert_array_equal(frame.combined, sr_ao.combined)
        for name in ("coverage", "normal", "depth", "ao"):
            np.testing.assert_array_equal(getattr(frame.gbuffer, name), getattr(sr_ao.gbuffer, name))
    part = SRRenderer(blocks, 0.5, [cam], SRSettings(model="fast", accumulate=8))
    assert not part.full_jitter_cycle and part.method == part.model.path
    assert not np.array_equal(part.render(0, vector=False).gbuffer.ao, sr_ao.gbuffer.ao)
    assert not SRRenderer(blocks, 0.5, [cam], SRSettings(model="fast", accumulate=16, network_ao="rays")
                          ).full_jitter_cycle   # its AO is the LR rays', not accumulated


def test_network_ao_and_geometry_are_refused_where_no_network_runs(tmp_path, capsys, nut):
    for flag, value in (("--network-ao", "inferred"), ("--network-geometry", "network")):
        for extra in (["--upscale", "bilinear"], []):   # a classical upscaler; --sr ao (the default)
            assert main(["render", DEMO, "--iso", str(ISO), "--size", "40x30", flag, value, *extra,
                         "--out", str(tmp_path / "o")]) == 2
            err = capsys.readouterr().err
            assert flag in err and "for the geometry networks" in err and "Traceback" not in err
    with pytest.raises(pipeline.IsoSRError, match="unknown network AO"):
        SRRenderer(nut, ISO, orbit(nut, 1, 16, 16), SRSettings(network_ao="cast"))
    with pytest.raises(pipeline.IsoSRError, match="unknown network geometry"):
        SRRenderer(nut, ISO, orbit(nut, 1, 16, 16), SRSettings(network_geometry="exact"))


def test_frame_steps_continue_the_recurrence_without_re_rendering(nut):
    """Blender's frame_step 2 renders 1, 3, 5...: with max_gap 2 each frame follows the last one directly."""
    cams = orbit(nut, 7, 64, 48, azimuth_end=30.0)
    stepped = SRRenderer(nut, ISO, cams, SRSettings(max_gap=2))
    plain = SRRenderer(nut, ISO, cams, SRSettings(max_gap=1, warmup=4))
    a = [stepped.render(i) for i in (0, 2, 4, 6)]
    b = [plain.render(i) for i in (0, 2, 4, 6)]
    assert all("warmup" not in f.timings and "warp" in f.timings for f in a[1:])
    assert all(f.gbuffer.meta["warmup_frames"] > 0 for f in b[1:])


def test_temporal_off_renders_every_frame_from_an_empty_history(nut):
    cams = orbit(nut, 4, 96, 64, azimuth_end=36.0)
    on, off = SRRenderer(nut, ISO, cams), SRRenderer(nut, ISO, cams, SRSettings(temporal=False))
    a, b = [on.render(i) for i in range(4)], [off.render(i) for i in range(4)]
    assert "warp" in a[3].timings and not {"warp", "flow", "warmup"} & set(b[3].timings)
    assert np.array_equal(a[0].combined, b[0].combined)   # the first frame has no history either way
    assert np.abs(a[3].combined - b[3].combined).mean() > 1e-4
    alone = SRRenderer(nut, ISO, cams, SRSettings(temporal=False)).render(3)
    assert np.array_equal(b[3].combined, alone.combined)   # off: a frame does not depend on the ones before


def test_exr_half_precision_is_full_precision_rounded_and_keeps_depth_and_vector_exact(tmp_path):
    args = ["render", DEMO, "--iso", str(ISO), "--size", "64x48", "--frames", "2", "--upscale", "bilinear"]
    assert main([*args, "--exr-depth", "full", "--out", str(tmp_path / "full")]) == 0
    assert main([*args, "--out", str(tmp_path / "half")]) == 0   # the default
    full, meta_full = read_exr(str(tmp_path / "full" / "0002.exr"))
    half, meta_half = read_exr(str(tmp_path / "half" / "0002.exr"))
    assert (meta_full["exr_precision"], meta_half["exr_precision"]) == ("full", "half") and full.keys() == half.keys()
    rounded = 0
    for k, v in full.items():
        if k.split(".")[1] in ("Depth", "Vector"):
            assert np.array_equal(half[k], v), k   # world depth (background 1e10) and pixel offsets: 32-bit
        else:
            assert np.array_equal(half[k], v.astype(np.float16).astype(np.float32)), k
            rounded += int(not np.array_equal(half[k], v))
    assert rounded > 0   # half really is half
    assert os.path.getsize(tmp_path / "half" / "0002.exr") < os.path.getsize(tmp_path / "full" / "0002.exr")


def test_warm_up_runs_the_render_path_of_its_settings():
    """pipeline.warm_up (the add-on's background compile) renders through the same pipeline: it takes the
    settings' strategy, and settings a render would refuse fail there with the same one-line error."""
    from isosr_addon.errors import IsoSRError
    from isosr_addon.pipeline import SRSettings, warm_up

    assert warm_up() > 0 and warm_up(SRSettings(sr="ao", ao_rays=2)) > 0 and warm_up(surfaces=2) > 0
    with pytest.raises(IsoSRError, match="model not found"):
        warm_up(SRSettings(model="no_such_model"))


def test_preview_bytes_equal_the_float_preview_quantized():
    """The frames' PNG (gbuffer.preview_u8, one numba pass) is pngio's float path (preview_rgba, x 255 + 0.5)
    to one level at most, exactly on all but float32-rounding ties; out-of-range and partly covered pixels too."""
    from isosr_addon.gbuffer import preview_rgba, preview_u8

    rng = np.random.default_rng(2)
    img = np.zeros((97, 131, 4), np.float32)
    img[10:90, 20:120] = rng.uniform(-0.2, 1.3, (80, 100, 4))
    img[10:90, 20:120, 3] = rng.uniform(0, 1, (80, 100))
    img[5, :4] = [[0.0031308, 0.0031309, 1e-30, 1.0]] * 4
    want = (np.clip(preview_rgba(img).astype(np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)
    got = preview_u8(img)
    diff = np.abs(got.astype(int) - want)
    assert got.dtype == np.uint8 and diff.max() <= 1 and (diff > 0).mean() < 1e-3
    assert (got[0, 0] == want[0, 0]).all() and got[..., 3].min() == 255     # background, opaque


def test_half_planes_round_exactly_as_numpy():
    """The EXR writer's float16 planes (kernels.half_planes_kernel, integer rounding) are numpy's astype(float16)
    bit for bit: rounding ties both ways in every exponent, subnormals and their ties, overflow, inf, -0; NaN stays
    NaN."""
    from isosr_addon.kernels import half_planes_kernel

    exps = np.arange(256, dtype=np.uint32) << 23
    mants = np.array([0, 1, 0xFFF, 0x1000, 0x1001, 0x2000 | 0x1000, 0x3FFFFF, 0x400000, 0x7FE000 | 0x1000,
                      0x7FFFFF], np.uint32)
    bits = (exps[:, None] | mants[None, :]).ravel()
    bits = np.concatenate([bits, bits | 0x80000000, np.random.default_rng(0).integers(0, 2 ** 32, 20000,
                                                                                      dtype=np.uint32)])
    x = bits.view(np.float32)
    x = np.concatenate([x, np.float32([65504, 65519.996, 65520, 2 ** -24, 2 ** -25, 1.5 * 2 ** -24, -0.0])])
    out = np.empty((1, 1, x.size), np.uint16)
    half_planes_kernel(x.reshape(1, -1, 1), out)
    with np.errstate(all="ignore"):
        want = x.astype(np.float16)
    got = out.ravel().view(np.float16)
    nan = np.isnan(x)
    assert np.isnan(got[nan]).all()
    assert (got[~nan].view(np.uint16) == want[~nan].view(np.uint16)).all()


def test_shading_only_the_covered_pixels_equals_shading_the_whole_frame():
    """With scene lights, Shading.frame lights the covered pixels only (gathered, then finish() over the frame):
    bit-identical to its arithmetic on the whole frame, with a per-pixel colour or none, an opaque or a
    transparent film. (Without lights frame() is one shade() pass over the whole frame, checked against the
    formula by test_shading_kernel_equals_the_formula_in_numpy.)"""
    import dataclasses

    from isosr_addon.shading import Light, Shading, finish

    vol = load_volume(DEMO)
    cam = orbit_path(*vol.bounding_sphere(), 1, 96, 54)[0]
    g = render_gbuffer(vol, cam, ISO, ao_samples=4)
    assert 0.05 < (g.coverage > 0).mean() < 0.95
    g.diffuse_color = np.random.default_rng(0).uniform(0, 1, g.shape + (3,)).astype(np.float32)
    ls = (Light(kind="sun", direction=(1.0, 0.0, -1.0)), Light(kind="point", position=tuple(cam.position),
                                                                 strength=500.0))
    for sh in (Shading(lights=ls), Shading(lights=ls, background=None)):
        for color in (None, g.diffuse_color):
            gc = dataclasses.replace(g, diffuse_color=color)
            lit = sh._lit(gc.normal, gc.position, sh.color if color is None else color, cam)
            whole = finish(lit, gc.coverage, gc.ao, sh.ao_strength, sh.background)
            np.testing.assert_array_equal(sh.frame(gc, cam), whole)


def test_kernels_release_the_gil_only_on_a_threadsafe_threading_layer():
    """nogil lets a Python thread run beside a kernel (the Blender engine's frame rendering ahead, the CLI's
    writer); numba's workqueue layer aborts on concurrent launches, so there the kernels keep the GIL."""
    import subprocess
    import sys

    def nogil(layer):
        env = {**os.environ, "NUMBA_THREADING_LAYER": layer}
        out = subprocess.run([sys.executable, "-c", "from isosr_addon import kernels; print(kernels.NOGIL)"],
                             cwd=ROOT, env=env, capture_output=True, text=True, check=True)
        return out.stdout.strip()
    assert nogil("workqueue") == "False" and nogil("omp") == "True"
