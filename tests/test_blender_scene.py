"""The Blender scene is the input: saved .blend files rendered with render(animation=True) through the IsoSR
engine, checked against the core on the same scene and against analytic spheres."""
import math
import os
from dataclasses import replace

import numpy as np
import pytest

from conftest import SPHERE_C, SPHERE_R, camera_towards, write_level_set_sphere
from test_addon import addon  # noqa: F401  (fixture)

bpy = pytest.importorskip("bpy")
C = np.array(SPHERE_C)
W, H = 64, 48


def new_scene(tmp_path, cam, model="AO_BILATERAL"):
    """An empty scene with camera `cam` (core Camera), IsoSR as engine, every pass on, EXR frames to tmp/frames."""
    from mathutils import Matrix

    scene = bpy.context.scene
    co = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(co)
    scene.camera = co
    co.matrix_world = Matrix(cam.matrix_world.tolist())
    co.data.lens, co.data.sensor_fit = cam.lens, "AUTO"
    co.data.clip_start, co.data.clip_end = cam.clip_start, cam.clip_end
    scene.frame_start = scene.frame_end = 1
    r = scene.render
    r.engine = "ISOSR"
    r.resolution_x, r.resolution_y, r.resolution_percentage = cam.width, cam.height, 100
    r.film_transparent = True
    r.image_settings.media_type = "MULTI_LAYER_IMAGE"
    r.image_settings.color_depth = "32"
    r.filepath = str(tmp_path / "frames" / "f_")
    vl = scene.view_layers[0]
    vl.use_pass_z = vl.use_pass_normal = vl.use_pass_ambient_occlusion = True
    vl.use_pass_diffuse_color = vl.use_pass_object_index = True
    scene.isosr.model = model
    return scene


def add_volume(scene, name, path, matrix=None, surfaces=(), pass_index=0):
    from mathutils import Matrix

    vd = bpy.data.volumes.new(name)
    vd.filepath = path
    obj = bpy.data.objects.new(name, vd)
    scene.collection.objects.link(obj)
    if matrix is not None:
        obj.matrix_world = Matrix(np.asarray(matrix).tolist())
    obj.pass_index = pass_index
    for iso, color in surfaces:
        s = vd.isosr.surfaces.add()
        s.iso, s.color = iso, color
    return obj


def render_saved(tmp_path, scene):
    """Save the .blend, open it and render it as an animation (what `blender -b scene.blend -a` does)."""
    from isosr_addon.exr import read_exr

    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    bpy.ops.render.render(animation=True)
    return read_exr(str(tmp_path / "frames" / "f_0001.exr"))[0]


def core_frame(scene_core, cam, edge_ssaa=None, **kw):
    from isosr_addon.pipeline import SRRenderer, SRSettings
    from isosr_addon.shading import Shading

    edge = SRSettings().edge_ssaa if edge_ssaa is None else edge_ssaa
    return SRRenderer(scene_core, None, [cam], SRSettings(sr="ao", edge_ssaa=edge, shading=Shading(**kw))).render(0)


def placed(volume, matrix):
    return replace(volume, index_to_world=np.asarray(matrix) @ volume.index_to_world, _bricks=volume.bricks())


def test_two_volume_objects_with_their_transforms_overlap_by_depth(addon, tmp_path):  # noqa: F811
    from isosr_addon.scene import Scene, Surface
    from isosr_addon.volume import load_volume

    path = write_level_set_sphere(str(tmp_path / "sphere.vdb"))
    m = np.eye(4)
    m[:3, :3] *= 1.5
    m[:3, 3] = C - 1.5 * C + [0.0, 2.0, -2.0]   # 1.5x larger, beside and behind the first as the camera sees it
    cam = camera_towards(C, (1, 0, 0.2), 14.0, width=W, height=H, fov_deg=50)
    scene = new_scene(tmp_path, cam)
    # one sample a pixel: Blender's float32 matrices move a surface by ~1e-6, which can flip the discrete edge
    # test at a pixel on its threshold (edge supersampling is tested in the core, test_sphere.py)
    scene.isosr.edge_ssaa = 0
    add_volume(scene, "a", path, pass_index=1, surfaces=[(0.0, (0.9, 0.2, 0.2))])
    add_volume(scene, "b", path, m, pass_index=2, surfaces=[(0.0, (0.2, 0.2, 0.9))])
    ch = render_saved(tmp_path, scene)
    m = np.array(bpy.data.objects["b"].matrix_world, np.float64)   # as Blender stores it (float32)
    v = load_volume(path)
    want = core_frame(Scene([Surface(v, 0.0, (0.9, 0.2, 0.2), 1), Surface(placed(v, m), 0.0, (0.2, 0.2, 0.9), 2)]),
                      cam, edge_ssaa=0).gbuffer
    hit = want.coverage > 0
    np.testing.assert_allclose(ch["ViewLayer.Coverage.X"], want.coverage, atol=1e-5)
    np.testing.assert_allclose(ch["ViewLayer.Depth.Z"][hit], want.depth[hit], atol=1e-3)   # Blender: float32 matrices
    index = ch["ViewLayer.IndexOB.X"]
    assert (index[hit] > 0).all() and {1.0, 2.0} <= set(np.unique(index[hit]))
    np.testing.assert_array_equal(index, want.object_index)
    # where A's sphere is nearer (analytic), A's index and colour; the depth is A's
    d = cam.pixel_directions().astype(np.float64)
    o = cam.position - C
    b = d @ o
    disc = b * b - (d * d).sum(-1) * (o @ o - SPHERE_R ** 2)
    front_a = (want.coverage == 1) & (disc > 0.5) & (index == 1)
    assert front_a.sum() > 100
    ta = (-b - np.sqrt(np.maximum(disc, 0))) / (d * d).sum(-1)
    np.testing.assert_allclose(ch["ViewLayer.Depth.Z"][front_a], ta[front_a], atol=0.05)
    np.testing.assert_allclose(ch["ViewLayer.DiffCol.R"][front_a], 0.9, atol=1e-5)


def test_ct_volume_with_bone_and_skin_in_two_colours_and_a_box_cut_away(addon, tmp_path):  # noqa: F811
    from test_scene import radial_density

    from isosr_addon.volume import save_vdb

    v = radial_density()
    path = str(tmp_path / "ct.vdb")
    save_vdb(path, v.values[1:-1, 1:-1, 1:-1], v.index_to_world, background=-1.0)
    cam = camera_towards(C, (1, 0, 0), 10.0, width=W, height=H, fov_deg=50)
    scene = new_scene(tmp_path, cam)
    skin, bone = (0.9, 0.6, 0.5), (1.0, 1.0, 0.9)
    add_volume(scene, "ct", path, surfaces=[(0.0, skin), (1.0, bone)])
    # a cube Empty cutting away everything beyond x = c + 0.5 (the camera inside it)
    cut = bpy.data.objects.new("cut", None)
    scene.collection.objects.link(cut)
    cut.empty_display_type, cut.empty_display_size = "CUBE", 1.0
    cut.location = tuple(C + [0.5 + 5.0, 0, 0])
    cut.scale = (5.0, 6.0, 6.0)
    cut.isosr_cutaway = True
    ch = render_saved(tmp_path, scene)
    # the cut face: at depth 10 - 0.5, facing the camera; bone (radius 2) inside a ring of skin (radius 3)
    p = cam.position + 9.5 * cam.pixel_directions().astype(np.float64)
    rho = np.linalg.norm((p - C)[..., 1:], axis=-1)
    full = ch["ViewLayer.Coverage.X"] == 1
    bone_px = full & (rho < math.sqrt(4 - 0.25) - 0.15)
    skin_px = full & (rho > math.sqrt(4 - 0.25) + 0.15) & (rho < math.sqrt(9 - 0.25) - 0.15)
    assert bone_px.sum() > 200 and skin_px.sum() > 100
    np.testing.assert_allclose(ch["ViewLayer.Depth.Z"][bone_px | skin_px], 9.5, atol=1e-3)
    np.testing.assert_allclose(ch["ViewLayer.Normal.X"][bone_px | skin_px], 1.0, atol=1e-4)
    for px, color in ((bone_px, bone), (skin_px, skin)):
        got = np.stack([ch[f"ViewLayer.DiffCol.{c}"][px] for c in "RGB"], -1)
        np.testing.assert_allclose(got, np.broadcast_to(color, got.shape), atol=1e-5)
    # Mark the Empty as no cut-away: the closed skin only
    bpy.data.objects["cut"].isosr_cutaway = False
    ch2 = render_saved(tmp_path, bpy.context.scene)
    assert (ch2["ViewLayer.DiffCol.B"][ch2["ViewLayer.Coverage.X"] == 1] == pytest.approx(skin[2], abs=1e-5))


def test_two_grid_vdb_coloured_by_its_second_grid(addon, tmp_path):  # noqa: F811
    from test_scene import write_two_grids

    from isosr_addon.scene import Scene, Surface
    from isosr_addon.volume import load_volume

    path = write_two_grids(str(tmp_path / "fire.vdb"))
    cam = camera_towards(C, (0.2, -1, 0.3), 10.0, width=W, height=H)
    scene = new_scene(tmp_path, cam)
    obj = add_volume(scene, "fire", path)   # no isosurface set: a level set renders its 0 level
    vs = obj.data.isosr
    vs.grid, vs.color_grid, vs.color_map = "density", "temperature", "magma"
    vs.color_auto_range, vs.color_min, vs.color_max = False, -3.5, 3.5
    ch = render_saved(tmp_path, scene)
    core = core_frame(Scene([Surface(load_volume(path, "density"), 0.0, color_field=load_volume(path, "temperature"),
                                     color_map="magma", color_range=(-3.5, 3.5))]), cam).gbuffer
    got = np.stack([ch[f"ViewLayer.DiffCol.{c}"] for c in "RGB"], -1)
    np.testing.assert_allclose(got, core.diffuse_color, atol=1e-5)
    full = core.coverage == 1
    # magma runs dark to light: brightness grows with x across the sphere
    bright = got[full].sum(-1)
    xs = core.position[full][:, 0]
    assert np.corrcoef(bright, xs)[0, 1] > 0.9


def test_sun_at_90_degrees_darkens_the_side_facing_away_and_f12_renders_the_suggested_isosurface(
        addon, tmp_path):  # noqa: F811
    from isosr_addon.volume import load_volume, suggest_isovalue

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "demo_data", "vtk_nut.vdb")
    vol = load_volume(path)
    c, r = vol.bounding_sphere()
    cam = camera_towards(c, (0, -1, 0.1), 2.5 * r, width=W, height=H)
    scene = new_scene(tmp_path, cam)
    add_volume(scene, "nut", path)          # nothing set: neither Only nor an isosurface
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    scene.collection.objects.link(sun)
    sun.data.energy = 1.0
    sun.rotation_euler = (0.0, math.radians(-90), 0.0)   # local -Z turned to world +X: light travels along +x
    s = scene.isosr
    s.ambient, s.diffuse, s.ao_strength, s.color = 0.1, 0.9, 0.0, (1.0, 1.0, 1.0)
    ch = render_saved(tmp_path, scene)
    from isosr_addon.raycast import render_gbuffer

    from isosr_addon.pipeline import SRSettings

    # what F12 renders with nothing set
    g = render_gbuffer(vol, cam, suggest_isovalue(vol), edge_ssaa=SRSettings().edge_ssaa)
    np.testing.assert_allclose(ch["ViewLayer.Coverage.X"], g.coverage, atol=1e-5)
    full = g.coverage == 1
    n = np.stack([ch[f"ViewLayer.Normal.{a}"] for a in "XYZ"], -1)
    facing = ((cam.position - g.position) * n).sum(-1) >= 0
    nx = np.where(facing, n[..., 0], -n[..., 0])   # shading is two-sided: the side the camera sees
    lit, away = full & (nx < -0.3), full & (nx > 0.3)   # the light travels along +x: it lights faces towards -x
    assert lit.sum() > 30 and away.sum() > 30
    rgb = ch["ViewLayer.Combined.R"]
    np.testing.assert_allclose(rgb[away], 0.1, atol=1e-5)
    np.testing.assert_allclose(rgb[lit], 0.1 + 0.9 * -nx[lit], atol=1e-4)
    # the scene-lights switch off: the camera-space headlight again
    bpy.context.scene.isosr.use_scene_lights = False
    ch2 = render_saved(tmp_path, bpy.context.scene)
    assert (ch2["ViewLayer.Combined.R"][away] > 0.2).mean() > 0.5


def test_rendered_viewport_camera_and_image(addon, tmp_path):  # noqa: F811
    """The viewport's camera from a view's matrices equals the scene camera's when the view looks through it
    (Blender's own projection matrix, shifted), and the preview image is the core's (drawing itself needs the
    UI's GPU, which background mode has not)."""
    from types import SimpleNamespace

    from isosr_addon.preview import ViewportPreview

    bridge = addon.operators.bridge
    path = write_level_set_sphere(str(tmp_path / "sphere.vdb"))
    cam = camera_towards(C, (1, 0.3, 0.4), 12.0, width=W, height=H)
    scene = new_scene(tmp_path, cam)
    add_volume(scene, "a", path, surfaces=[(0.0, (0.7, 0.7, 0.2))])
    co = scene.camera
    co.data.shift_x, co.data.shift_y = 0.08, -0.05
    dg = bpy.context.evaluated_depsgraph_get()
    rv3d = SimpleNamespace(is_perspective=True, window_matrix=co.calc_matrix_camera(dg, x=W, y=H),
                           view_matrix=co.matrix_world.inverted())
    ctx = SimpleNamespace(region_data=rv3d, region=SimpleNamespace(width=W, height=H),
                          space_data=SimpleNamespace(clip_start=co.data.clip_start, clip_end=co.data.clip_end))
    view, through = bridge.viewport_camera(ctx), bridge.camera_from_object(co, scene)
    pts = C + np.random.default_rng(0).uniform(-3, 3, (50, 3))
    for a, b in zip(view.project(pts), through.project(pts)):
        np.testing.assert_allclose(a, b, atol=1e-3)
    preview = bridge.viewport_preview(scene, dg)
    assert bridge.viewport_preview(scene, dg) is preview   # nothing changed: the same preview, its state kept
    img = preview.image(view)
    core = ViewportPreview(preview.scene, preview.moving).image(view)
    np.testing.assert_array_equal(img, core)
    assert img.shape == (H, W, 4) and 0.05 < img[..., 3].mean() < 0.9
    rv3d.is_perspective = False
    with pytest.raises(Exception, match="perspective"):
        bridge.viewport_camera(ctx)


def test_isosurface_list_operators(addon, tmp_path):  # noqa: F811
    from isosr_addon.volume import load_volume, suggest_isovalue

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "demo_data", "vtk_nut.vdb")
    scene = new_scene(tmp_path, camera_towards(C, (1, 0, 0), 10.0, width=W, height=H))
    obj = add_volume(scene, "nut", path)
    bpy.context.view_layer.objects.active = obj
    vs = obj.data.isosr
    assert bpy.ops.isosr.surface_add() == {"FINISHED"}
    assert len(vs.surfaces) == 1 and vs.surfaces[0].iso == pytest.approx(suggest_isovalue(load_volume(path)),
                                                                          rel=1e-5)
    vs.surfaces[0].color = (0.1, 0.2, 0.3)
    bpy.ops.isosr.surface_add()   # a copy of the active one, made active
    assert len(vs.surfaces) == 2 and vs.active_surface == 1
    assert tuple(vs.surfaces[1].color) == pytest.approx((0.1, 0.2, 0.3))
    vs.surfaces[1].iso = 200.0
    vs.active_surface = 0
    bpy.ops.isosr.surface_remove()
    assert len(vs.surfaces) == 1 and vs.surfaces[0].iso == 200.0 and vs.iso == 200.0
    # nothing to render: a clear report, not a traceback
    vs.surfaces[0].show = False
    scene.isosr.output_dir = str(tmp_path / "ops") + os.sep
    with pytest.raises(RuntimeError, match="every isosurface is hidden"):
        bpy.ops.isosr.render_frame()
    obj.hide_render = True
    with pytest.raises(RuntimeError, match="no Volume object visible to render"):
        bpy.ops.isosr.render_frame()


def test_world_colour_is_the_background_of_an_opaque_film(addon, tmp_path):  # noqa: F811
    path = write_level_set_sphere(str(tmp_path / "sphere.vdb"))
    scene = new_scene(tmp_path, camera_towards(C, (1, 0, 0), 12.0, width=W, height=H), model="BILINEAR")
    add_volume(scene, "a", path, surfaces=[(0.0, (0.5, 0.5, 0.5))])
    scene.render.film_transparent = False
    world = bpy.data.worlds.new("w")
    scene.world = world
    world.color = (0.9, 0.9, 0.9)   # the viewport colour: not what renders when the World has a Background node
    bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None) if world.node_tree else None
    if bg is None:
        world.color = (0.2, 0.4, 0.6)
    else:
        bg.inputs["Color"].default_value = (0.2, 0.4, 0.6, 1.0)
    ch = render_saved(tmp_path, scene)
    empty = ch["ViewLayer.Coverage.X"] == 0
    assert empty.sum() > 100
    for c, v in zip("RGB", (0.2, 0.4, 0.6)):
        np.testing.assert_allclose(ch[f"ViewLayer.Combined.{c}"][empty], v, atol=1e-6)


def test_an_animated_cut_away_keeps_the_job_and_cuts_each_frame_where_it_is(addon, tmp_path, monkeypatch):  # noqa: F811
    """A cut-away moved from frame to frame: one job for the whole animation (no rebuild and warm-up each frame),
    and each frame's cut face at that frame's depth, through F12's animation and the Render Animation operator
    alike (both read the objects as evaluated at the frame; the originals keep their state during a render)."""
    from isosr_addon.exr import read_exr
    from isosr_addon.volume import save_vdb
    from test_scene import radial_density

    v = radial_density()
    path = str(tmp_path / "ct.vdb")
    save_vdb(path, v.values[1:-1, 1:-1, 1:-1], v.index_to_world, background=-1.0)
    cam = camera_towards(C, (1, 0, 0), 10.0, width=W, height=H, fov_deg=50)
    scene = new_scene(tmp_path, cam, model="BILINEAR")
    add_volume(scene, "ct", path, surfaces=[(0.0, (0.9, 0.6, 0.5))])
    cut = bpy.data.objects.new("cut", None)
    scene.collection.objects.link(cut)
    cut.empty_display_type, cut.empty_display_size = "CUBE", 1.0
    cut.scale = (5.0, 6.0, 6.0)
    cut.isosr_cutaway = True
    offsets = {1: 0.5, 2: 0.25, 3: 0.0}   # the cut plane at x = c + offset
    for f, off in offsets.items():
        cut.location = tuple(C + [off + 5.0, 0, 0])
        cut.keyframe_insert("location", frame=f)
    scene.frame_start, scene.frame_end = 1, 3
    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    bridge = addon.operators.bridge
    built = []
    new_job = bridge.new_job
    monkeypatch.setattr(bridge, "new_job", lambda *a, **k: (built.append(1), new_job(*a, **k))[1])
    bpy.ops.render.render(animation=True)
    assert len(built) == 1
    # and the Render Animation operator (the core's writer), which steps the frames itself
    bpy.context.scene.isosr.output_dir = str(tmp_path / "ops") + os.sep
    bpy.context.scene.frame_set(2)
    bpy.ops.isosr.render_animation()
    assert bpy.context.scene.frame_current == 2                  # the user's frame is back
    for f, off in offsets.items():
        for exr in (tmp_path / "frames" / f"f_{f:04d}.exr", tmp_path / "ops" / f"{f:04d}.exr"):
            ch = read_exr(str(exr))[0]
            centre = ch["ViewLayer.Depth.Z"][H // 2 - 2:H // 2 + 2, W // 2 - 2:W // 2 + 2]
            np.testing.assert_allclose(centre, 10.0 - off, atol=2e-3, err_msg=str(exr))


def test_a_moved_volume_object_shares_its_files_cell_bits(addon, tmp_path):  # noqa: F811
    """A scene rebuilt for a moving object places the cached grid again: the placement is new, the skip tables
    (which depend on the values only) are the file's, not recomputed every frame."""
    bridge = addon.operators.bridge
    path = write_level_set_sphere(str(tmp_path / "s.vdb"))
    base = bridge.load_volume_cached(path, None, "AUTO")
    m = np.eye(4)
    m[:3, 3] = (0.5, 0.0, 0.0)
    bits = base.uniform_cells(0.0)
    for shift in (0.5, 0.75):
        m[0, 3] = shift
        moved = bridge.load_volume_cached(path, None, "AUTO", m)
        assert moved is not base and np.allclose(moved.index_to_world[:3, 3], base.index_to_world[:3, 3] + m[:3, 3])
        assert moved.uniform_cells(0.0) is bits and moved.bricks() is base.bricks()
