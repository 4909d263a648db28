"""Scenes (scene.py): several volumes and isosurfaces, cut-aways with capped faces, colour by a second grid and
scene lights, checked against analytic spheres."""
import math
from dataclasses import replace

import numpy as np
import pytest

from conftest import SPHERE_C, SPHERE_R, SPHERE_VOXEL, camera_towards
from isosr_addon.ao import ao_at_points
from isosr_addon.errors import IsoSRError
from isosr_addon.raycast import render_gbuffer
from isosr_addon.scene import Clip, Scene, Surface, color_lut
from isosr_addon.shading import Light, Shading
from isosr_addon.volume import import_openvdb, load_volume, volume_from_array

TOL = 0.5 * SPHERE_VOXEL
C = np.array(SPHERE_C)


def moved(volume, shift, scale=1.0):
    """The volume placed `scale` times larger about its centre, then shifted by `shift` (world)."""
    m = np.eye(4)
    m[:3, :3] *= scale
    m[:3, 3] = C - scale * C + np.asarray(shift, float)
    return replace(volume, index_to_world=m @ volume.index_to_world, _bricks=volume.bricks())


def sphere_depth(cam, centre, radius):
    """(H, W) analytic view depth of the first intersection with a sphere, inf where the ray misses."""
    d = cam.pixel_directions().astype(np.float64)     # view-axis component 1: the parameter is the depth
    o = cam.position - np.asarray(centre, float)
    a = (d * d).sum(-1)
    b = 2 * (d @ o)
    c = o @ o - radius ** 2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where(disc > 0, t, np.inf)


def test_two_volumes_with_their_transforms_overlap_by_depth(sphere):
    # B: the same sphere 1.5x larger, 2 units to the side and behind A as the camera sees them: partly covered
    b = moved(sphere, (0.0, 2.0, -2.0), 1.5)
    cam = camera_towards(C, (1, 0, 0.2), 14.0, width=96, height=64, fov_deg=50)
    g = render_gbuffer(Scene([Surface(sphere, 0.0, index=1), Surface(b, 0.0, index=2)]), cam)
    da = sphere_depth(cam, C, SPHERE_R)
    db = sphere_depth(cam, C + [0.0, 2.0, -2.0], 1.5 * SPHERE_R)
    want = np.minimum(da, db)
    full = g.coverage == 1
    # away from silhouettes (where the pixel's sub-sample decides): depth is the nearer sphere's, exactly
    with np.errstate(invalid="ignore"):   # inf - inf where both miss
        clear = full & np.isfinite(want) & ~(np.abs(da - db) <= 0.2)
    clear &= (sphere_depth(cam, C, SPHERE_R - 0.1) < np.inf) | (sphere_depth(cam, C, SPHERE_R + 0.1) == np.inf)
    assert clear.sum() > 1500
    assert np.abs(g.depth[clear] - want[clear]).max() < 1.5 * 1.5 * TOL
    nearer_a = clear & (da < db)
    nearer_b = clear & (db < da)
    assert nearer_a.sum() > 300 and nearer_b.sum() > 300   # both in view, each in front somewhere
    assert (g.surface[nearer_a] == 0).all() and (g.surface[nearer_b] == 1).all()
    assert (g.object_index[nearer_a] == 1).all() and (g.object_index[nearer_b] == 2).all()
    assert (g.object_index[g.coverage == 0] == 0).all()
    # the order of the surfaces in the scene does not matter (up to where the march stopped its bisection)
    g2 = render_gbuffer(Scene([Surface(b, 0.0, index=2), Surface(sphere, 0.0, index=1)]), cam)
    np.testing.assert_allclose(g2.depth, g.depth, atol=1e-4)
    np.testing.assert_array_equal(g2.object_index, g.object_index)


def test_box_cut_away_shows_a_capped_face_with_the_cut_normal(sphere):
    cut = 2.5      # the box removes everything beyond x = c + 2.5 (towards the camera), the camera inside it
    box = Clip.box(C + [cut + 5.0, 0, 0], (5.0, 6.0, 6.0))
    cam = camera_towards(C, (1, 0, 0), 10.0, width=81, height=81, fov_deg=50)
    g = render_gbuffer(Scene([Surface(sphere, 0.0)], [box]), cam)
    # the cap: a disc of radius sqrt(R^2 - cut^2) on the plane x = c + cut, at depth 10 - cut, facing the camera
    d = cam.pixel_directions().astype(np.float64)
    p = cam.position + (10.0 - cut) * d
    rho = np.linalg.norm((p - C)[..., 1:], axis=-1)
    disc = math.sqrt(SPHERE_R ** 2 - cut ** 2)
    inner = (rho < disc - 0.1) & (g.coverage == 1)
    assert inner.sum() > 1000
    np.testing.assert_allclose(g.depth[inner], 10.0 - cut, atol=1e-4)
    np.testing.assert_allclose(g.normal[inner], np.broadcast_to([1.0, 0, 0], g.normal[inner].shape), atol=1e-5)
    np.testing.assert_allclose(g.view_normal[inner][:, 2], 1.0, atol=1e-5)
    # outside the disc the ray passes the cut and meets the sphere behind it, on the sphere's own surface
    ring = (rho > disc + 0.1) & (g.coverage == 1)
    assert ring.sum() > 200
    assert (g.position[ring][:, 0] <= C[0] + cut + 1e-3).all()
    assert np.abs(np.linalg.norm(g.position[ring] - C, axis=-1) - SPHERE_R).max() < TOL
    # (a ray that entered the sphere in front of the cut would be inside it at the cut: in the disc) so there the
    # cut changes nothing: the uncut sphere's first hit
    np.testing.assert_allclose(g.depth[ring], sphere_depth(cam, C, SPHERE_R)[ring], atol=3 * TOL)
    # seen at 45 degrees: every hit is on the sphere behind the cut or on the cut face
    side = camera_towards(C, (1, 1, 0.3), 10.0, width=81, height=81, fov_deg=50)
    gs = render_gbuffer(Scene([Surface(sphere, 0.0)], [box]), side)
    shell = gs.coverage == 1
    assert shell.sum() > 1000 and (gs.position[shell][:, 0] <= C[0] + cut + 1e-3).all()
    on_sphere = np.abs(np.linalg.norm(gs.position[shell] - C, axis=-1) - SPHERE_R) < TOL
    on_cap = np.abs(gs.position[shell][:, 0] - (C[0] + cut)) < 1e-3
    assert (on_sphere | on_cap).all() and on_cap.sum() > 100
    # a plane through the same cut, its normal towards the camera, removes the same part: the same passes
    gp = render_gbuffer(Scene([Surface(sphere, 0.0)], [Clip.plane(C + [cut, 0, 0], (1, 0, 0))]), cam)
    np.testing.assert_allclose(gp.depth[g.coverage == 1], g.depth[g.coverage == 1], atol=1e-4)
    np.testing.assert_array_equal(gp.coverage, g.coverage)


def radial_density(voxel=0.1):
    """A CT-like fog volume around C: density R - r (inside: value >= iso), so iso k is the sphere of radius R - k."""
    n = int(2 * (SPHERE_R + 0.5) / voxel)
    x = (np.arange(n) - (n - 1) / 2) * voxel
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    m = np.eye(4)
    m[:3, :3] *= voxel
    m[:3, 3] = C - (n - 1) / 2 * voxel
    return volume_from_array((SPHERE_R - r).astype(np.float32), m, background=-1.0)


def test_cut_through_nested_isosurfaces_shows_the_inner_one():
    # a CT-like pair of one volume: "skin" at density 0 (radius R) and "bone" at density 1 (radius R - 1)
    vol = radial_density()
    skin = Surface(vol, 0.0, color=(0.9, 0.6, 0.5), index=1)
    bone = Surface(vol, 1.0, color=(1.0, 1.0, 0.9), index=2)
    cam = camera_towards(C, (0, 0, 1), 10.0, width=81, height=81, fov_deg=50)
    closed = render_gbuffer(Scene([skin, bone]), cam)
    assert (closed.object_index[closed.coverage == 1] == 1).all()   # bone hidden inside the skin
    cut = render_gbuffer(Scene([skin, bone], [Clip.plane(C, (0, 0, 1))]), cam)
    p = cam.position + 10.0 * cam.pixel_directions().astype(np.float64)
    rho = np.linalg.norm((p - C)[..., :2], axis=-1)
    full = cut.coverage == 1
    bone_px = full & (rho < SPHERE_R - 1 - 0.1)
    skin_px = full & (rho > SPHERE_R - 1 + 0.1) & (rho < SPHERE_R - 0.1)
    assert bone_px.sum() > 500 and skin_px.sum() > 300
    assert (cut.object_index[bone_px] == 2).all() and (cut.object_index[skin_px] == 1).all()
    np.testing.assert_allclose(cut.depth[bone_px | skin_px], 10.0, atol=1e-4)   # both on the cut plane
    np.testing.assert_allclose(cut.diffuse_color[bone_px], np.broadcast_to(bone.color, (bone_px.sum(), 3)),
                               atol=1e-6)


def test_colour_by_a_second_grid_of_the_same_file(tmp_path):
    path = write_two_grids(str(tmp_path / "two_grids.vdb"))
    vol = load_volume(path, "density")
    field = load_volume(path, "temperature")
    cam = camera_towards(C, (0.2, -1, 0.3), 10.0, width=64, height=64)
    lo, hi = -3.5, 3.5
    g = render_gbuffer(Scene([Surface(vol, 0.0, color_field=field, color_map="grey", color_range=(lo, hi))]), cam)
    full = g.coverage == 1
    want = np.clip((g.position[full][:, 0] - lo) / (hi - lo), 0, 1)   # the grey map is linear in linear RGB
    assert full.sum() > 1000 and np.ptp(want) > 0.5
    for ch in range(3):
        assert np.abs(g.diffuse_color[full][:, ch] - want).max() < 1.0 / 255 + 1e-3
    # the shading takes the surface colour: Combined = the plain render's shading with that colour per pixel
    plain = render_gbuffer(vol, cam, 0.0)
    s = Shading(background=None)
    np.testing.assert_allclose(s.frame(g, cam)[..., :3],
                               s.frame(plain, cam)[..., :3] / 0.8 * g.diffuse_color, atol=1e-5)
    lut = color_lut("viridis", 256)   # named maps run dark to light
    assert lut[0].sum() < lut[-1].sum() and lut.min() >= 0 and lut.max() <= 1


def test_sun_at_90_degrees_darkens_the_side_facing_away(sphere):
    cam = camera_towards(C, (0, -1, 0), 10.0, width=64, height=64)
    g = render_gbuffer(sphere, cam, 0.0)
    sun = Light("sun", direction=(-1.0, 0.0, 0.0), strength=1.0)   # travels along -x: lights the +x side
    s = Shading(lights=(sun,), ambient=0.1, diffuse=0.9, color=(1.0, 1.0, 1.0))
    rgb = s.frame(g, cam)[..., 0]
    full = g.coverage == 1
    towards = full & (g.normal[..., 0] > 0.3)
    away = full & (g.normal[..., 0] < -0.3)
    assert towards.sum() > 200 and away.sum() > 200
    np.testing.assert_allclose(rgb[away], 0.1, atol=1e-6)   # ambient only
    np.testing.assert_allclose(rgb[towards], 0.1 + 0.9 * g.normal[towards][:, 0], atol=1e-5)
    # a point light: inverse-square; a spot outside its cone gives nothing
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    _, e = Light("point", strength=4 * math.pi, position=(0, 0, 0)).incident(pts)
    np.testing.assert_allclose(e, [1.0, 0.25])
    _, e = Light("spot", strength=1.0, direction=(0, 0, -1), spot_size=math.radians(30)).incident(pts)
    assert (e == 0).all()
    with pytest.raises(IsoSRError, match="light kind"):
        Light("laser")


def test_ao_sees_every_surface_and_respects_cuts(sphere):
    # a point on A facing B: B's presence occludes it
    b = moved(sphere, (0.0, 2 * SPHERE_R + 0.6, 0.0))
    p = C + [0, SPHERE_R, 0]
    kw = dict(samples=256, radius=4.0)
    alone = ao_at_points(Scene([Surface(sphere, 0.0)]), None, [p], [[0, 1, 0]], **kw)[0]
    beside = ao_at_points(Scene([Surface(sphere, 0.0), Surface(b, 0.0)]), None, [p], [[0, 1, 0]], **kw)[0]
    assert alone > 0.99 and beside < 0.8
    # ... unless B is cut away
    gone = ao_at_points(Scene([Surface(sphere, 0.0), Surface(b, 0.0)], [Clip.plane(C + [0, SPHERE_R + 0.3, 0],
                                                                                     (0, 1, 0))]),
                        None, [p], [[0, 1, 0]], **kw)[0]
    assert gone > 0.99
    # a cap in the open sees nothing of the removed part
    cap = C + [0, 0, 0]
    cut = Scene([Surface(sphere, 0.0)], [Clip.plane(C, (0, 0, 1))])
    assert ao_at_points(cut, None, [cap], [[0, 0, 1]], **kw)[0] > 0.99


def test_scene_input_errors():
    with pytest.raises(IsoSRError, match="no isosurfaces"):
        Scene([])
    with pytest.raises(IsoSRError, match="box:CX"):
        Clip.parse("sphere:1,2,3")
    with pytest.raises(IsoSRError, match="half sizes"):
        Clip.parse("box:0,0,0,1,0,1")
    with pytest.raises(IsoSRError, match="non-zero normal"):
        Clip.parse("plane:0,0,0,0,0,0")
    with pytest.raises(IsoSRError, match="invertible"):
        Clip("box", np.zeros((4, 4)))
    with pytest.raises(IsoSRError, match="colour map"):
        color_lut("rainbow", 8)
    np.testing.assert_allclose(Clip.parse("plane:1,2,3,0,0,2").world_to_local @ [1, 2, 4, 1], [0, 0, 1, 1],
                               atol=1e-12)


def write_two_grids(path):
    """A level-set sphere ("density") and temperature = world x ("temperature") on its voxel grid."""
    vdb = import_openvdb()
    density = vdb.createLevelSetSphere(radius=SPHERE_R, center=SPHERE_C, voxelSize=0.1, halfWidth=3.0)
    density.name = "density"
    n = 80
    x = (np.arange(n) - n // 2) * 0.1
    temp = vdb.FloatGrid()
    temp.copyFromArray(np.broadcast_to(x[:, None, None], (n, n, n)).astype(np.float32).copy(),
                       ijk=(-n // 2, -n // 2, -n // 2))
    temp.transform, temp.name = density.transform, "temperature"
    vdb.write(path, grids=[density, temp])
    return path


def test_cli_renders_a_scene_with_surfaces_cuts_colour_grid_and_sun(tmp_path):
    from test_cli_errors import run_cli

    from isosr_addon.exr import read_exr

    path = write_two_grids(str(tmp_path / "fire.vdb"))
    out = tmp_path / "out"
    cx, cy, cz = SPHERE_C
    r = run_cli("render", path, "--grid", "density", "--iso", "0", "--surface=-0.1:1,0,0",
                "--clip", f"plane:{cx},{cy},{cz},0,0,1", "--color-grid", "temperature", "--color-map", "grey",
                "--color-range=-3.5,3.5", "--sun=0,0,-1:2", "--size", "48x32", "--elevation", "60",
                "--upscale", "bilinear", "--out", str(out))
    assert r.returncode == 0, r.stderr
    ch, meta = read_exr(str(out / "0001.exr"))
    assert {"ViewLayer.DiffCol.R", "ViewLayer.IndexOB.X"} <= set(ch)
    assert len(meta["surfaces"]) == 2 and meta["clips"][0]["kind"] == "plane"
    cov = ch["ViewLayer.Mask.V"] > 0.99
    col = ch["ViewLayer.DiffCol.R"][cov]
    assert cov.sum() > 50 and col.max() - col.min() > 0.2   # coloured by x, not one colour
    for bad, says in ((("--clip", "cone:1"), "box:CX"), (("--surface", "x:1,2"), "ISO:R,G,B"),
                      (("--sun=0,0,0",), "--sun"), (("--color-grid", "nope"), "nope")):
        r = run_cli("render", path, "--iso", "0", "--size", "16x16", "--upscale", "bilinear",
                    "--out", str(tmp_path / "bad"), *bad)
        assert r.returncode != 0 and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_viewport_preview_is_fast_while_moving_and_refines_at_rest(sphere):
    """The Rendered viewport's image function: a moving view gets the fast network's frame, with the network's
    own AO (the cheapest image); a resting one converges, over factor^2 redraws, to the full-size ray-cast with
    many AO rays."""
    from isosr_addon.pipeline import SRRenderer, SRSettings
    from isosr_addon.preview import ViewportPreview

    # two spheres nearly touching: AO darkens where they face each other
    scene = Scene([Surface(sphere, 0.0), Surface(moved(sphere, (0.0, 2 * SPHERE_R + 0.3, 0.0)), 0.0)])
    a = camera_towards(C, (1, 0.4, 0.6), 10.0, width=64, height=48)
    b = camera_towards(C, (1, 0.5, 0.6), 10.0, width=64, height=48)
    p = ViewportPreview(scene)
    first = p.image(a)
    # no rays while the view moves
    moving = SRSettings(model="fast", temporal=False, network_ao="inferred", network_geometry="network")
    fast = SRRenderer(scene, None, [a], moving).render(0).combined
    np.testing.assert_array_equal(first, fast)
    assert not p.refined
    # full size, converged AO, on the resting view's geometry (edge-supersampled)
    ref = Shading().frame(render_gbuffer(scene, a, ao_samples=256, edge_ssaa=SRSettings().edge_ssaa), a)
    errs = []
    for _ in range(p.phases):
        errs.append(np.abs(p.image(a) - ref).mean())
    assert ref[..., 0][ref[..., 3] == 1].min() < 0.5   # AO shows
    # the error falls 1.9x over the redraws here (2.7x with the narrower filter of 2583054): at 64x48 the AO
    # varies within the filter's 1.7 px, so a small resting view keeps some of its blur
    assert p.refined and errs[-1] < 0.6 * errs[0] and errs[-1] < 0.05 * np.abs(first - ref).mean()
    again = p.image(a)   # refined: no more work, the same image
    np.testing.assert_array_equal(again, p.image(a))
    after = p.image(b)   # the view moves: fast again, refinement restarts
    assert not p.refined and after.shape == first.shape and np.abs(after - first).max() > 0


def test_cut_aways_at_the_extremes_stay_finite(sphere):
    cam = camera_towards(C, (1, 0, 0), 10.0, width=32, height=32)
    everything = Clip.box(C, (50.0, 50.0, 50.0))           # the camera and the whole volume inside the box
    g = render_gbuffer(Scene([Surface(sphere, 0.0)], [everything]), cam, ao_samples=8)
    assert (g.coverage == 0).all() and np.isfinite(g.depth).all() and np.isfinite(g.ao).all()
    # a plane through the camera, parallel to the view axis: rays run along it (grazing) or cross it at the eye
    along = Clip.plane(cam.position, (0, 0, 1))
    g = render_gbuffer(Scene([Surface(sphere, 0.0)], [along]), cam, ao_samples=8)
    for a in (g.depth, g.normal, g.ao, g.position):
        assert np.isfinite(a).all()
    hit = g.coverage > 0
    assert hit.any() and (g.position[hit][:, 2] <= cam.position[2] + 1e-4).all()   # only the lower half left
    # a camera inside the solid, with a cut: finite, and what it sees is where the solid ends or is cut
    inside = camera_towards(C, (1, 0, 0), 0.5, width=32, height=32)
    g = render_gbuffer(Scene([Surface(sphere, 0.0)], [Clip.plane(C, (1, 0, 0))]), inside, ao_samples=8)
    assert np.isfinite(g.depth).all() and np.isfinite(g.normal).all() and g.hit.all()
    # a constant colour field (value range zero) maps to the colour map's middle, not NaN
    flat = replace(sphere, values=np.full_like(sphere.values, 2.0), _bricks=None)
    g = render_gbuffer(Scene([Surface(sphere, 0.0, color_field=flat)]), cam)
    assert np.isfinite(g.diffuse_color).all() and np.allclose(g.diffuse_color[g.coverage == 1],
                                                               color_lut("viridis", 256)[128], atol=1e-6)


def test_super_resolved_colour_and_index_follow_the_hr_mask():
    """sr.upscale_surface_attributes: colour and index inside the HR mask only, and no background mixed into
    the colour at a silhouette (bilinear of the raw LR colour would darken it)."""
    from isosr_addon.sr import upscale, upscale_surface_attributes

    h, w, f = 8, 8, 4
    lr_cov = np.zeros((h, w), np.float32)
    lr_cov[:, :4] = 1.0                                  # object on the left half
    lr_col = np.zeros((h, w, 3), np.float32)
    lr_col[:, :4] = (0.9, 0.5, 0.1)
    lr_idx = np.where(lr_cov > 0, 3.0, 0.0).astype(np.float32)
    hr_cov = np.zeros((h * f, w * f), np.float32)
    hr_cov[:, :17] = 1.0                                 # the HR mask reaches one pixel past the LR edge
    col, idx = upscale_surface_attributes(lr_col, lr_idx, lr_cov, hr_cov, f)
    np.testing.assert_allclose(col[hr_cov > 0], np.broadcast_to((0.9, 0.5, 0.1), ((hr_cov > 0).sum(), 3)), atol=1e-6)
    assert (col[hr_cov == 0] == 0).all() and (idx[hr_cov > 0] == 3).all() and (idx[hr_cov == 0] == 0).all()
    naive = np.moveaxis(upscale(np.moveaxis(lr_col, -1, 0), f, "bilinear"), 0, -1)
    assert naive[:, 16, 0].max() < 0.85                  # what the fill avoids
