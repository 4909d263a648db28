"""The Blender add-on through the bpy module: registration, the IsoSR render engine on a saved .blend rendered as
an animation (what `blender -b scene.blend -a` does), the operators, and clear error reports."""
import os

import numpy as np
import pytest

from conftest import ROOT, import_addon

bpy = pytest.importorskip("bpy")
DEMO = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
ISO = 135.44


@pytest.fixture
def addon():
    mod = import_addon()
    bpy.ops.wm.read_homefile(use_empty=True)
    mod.register()
    yield mod
    mod.unregister()


def build_scene(tmp_path, model="BILINEAR", frames=3):
    from mathutils import Matrix

    from isosr_addon.camera import orbit_path
    from isosr_addon.volume import load_volume

    scene = bpy.context.scene
    vd = bpy.data.volumes.new("nut")
    vd.filepath = DEMO
    vol = bpy.data.objects.new("nut", vd)
    scene.collection.objects.link(vol)
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    v = load_volume(DEMO)
    c, r = v.bounding_sphere()
    path = orbit_path(c, r, frames, 64, 48, azimuth_start=0, azimuth_end=8 * (frames - 1), fov_deg=40)
    cam.data.lens = path[0].lens
    cam.data.sensor_fit = "AUTO"
    cam.data.clip_start, cam.data.clip_end = path[0].clip_start, path[0].clip_end
    for i, pc in enumerate(path):
        cam.matrix_world = Matrix(pc.matrix_world.tolist())
        cam.keyframe_insert("location", frame=i + 1)
        cam.keyframe_insert("rotation_euler", frame=i + 1)
    scene.frame_start, scene.frame_end = 1, frames
    r_ = scene.render
    r_.engine = "ISOSR"
    r_.resolution_x, r_.resolution_y, r_.resolution_percentage = 64, 48, 100
    r_.film_transparent = True
    r_.image_settings.media_type = "MULTI_LAYER_IMAGE"
    r_.image_settings.color_depth = "32"
    r_.filepath = str(tmp_path / "frames" / "f_")
    vl = scene.view_layers[0]
    vl.use_pass_z = vl.use_pass_normal = vl.use_pass_ambient_occlusion = True
    s = scene.isosr
    s.volume_object, s.model = vol, model
    vol.data.isosr.iso = ISO
    s.output_dir = str(tmp_path / "ops") + os.sep
    blend = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    return blend, path


def test_register_unregister_register_leaves_nothing_behind():
    mod = import_addon()
    bpy.ops.wm.read_homefile(use_empty=True)
    for _ in range(2):
        mod.register()
        assert hasattr(bpy.types, "ISOSR_PT_render") and hasattr(bpy.types.Scene, "isosr")
        assert "ISOSR" in bpy.types.RENDER_PT_format.COMPAT_ENGINES
        mod.unregister()
        assert not hasattr(bpy.types, "ISOSR_PT_render") and not hasattr(bpy.types, "ISOSR_OT_render_frame")
        assert not hasattr(bpy.types.Scene, "isosr") and not hasattr(bpy.types.Volume, "isosr")
        assert "ISOSR" not in bpy.types.RENDER_PT_format.COMPAT_ENGINES
        names = {getattr(f, "__name__", "") for f in bpy.app.handlers.render_init + bpy.app.handlers.load_post}
        assert not names & {"on_render_init", "on_load_post"}
        draw_funcs = getattr(bpy.types.NODE_MT_add.draw, "_draw_funcs", [])
        assert not any(getattr(f, "__module__", "").startswith("isosr") for f in draw_funcs)


@pytest.mark.parametrize("model,source", [("BILINEAR", "RAYCAST"), ("BILINEAR", "CYCLES"), ("AO_BILATERAL", "RAYCAST"),
                                          ("FAST", "RAYCAST"), ("BILINEAR_ACCUMULATED", "RAYCAST")])
def test_engine_renders_a_saved_blend_as_an_animation_with_passes(addon, tmp_path, model, source):
    from isosr_addon.exr import read_exr
    from isosr_addon.pipeline import Shading, SRRenderer, SRSettings
    from isosr_addon.volume import load_volume

    blend, path = build_scene(tmp_path, model)
    bpy.ops.wm.open_mainfile(filepath=blend)
    bpy.context.scene.isosr.source = source
    scenes = set(bpy.data.scenes.keys())
    bpy.ops.render.render(animation=True)
    assert set(bpy.data.scenes.keys()) == scenes        # the Cycles route's scene is gone after the job
    files = sorted(os.listdir(tmp_path / "frames"))
    assert files == ["f_0001.exr", "f_0002.exr", "f_0003.exr"]
    ch, _ = read_exr(str(tmp_path / "frames" / "f_0003.exr"))
    passes = {k.split(".")[1] for k in ch}
    assert {"Combined", "Depth", "Normal", "AO", "ViewNormal", "Coverage", "Mask"} <= passes
    # the engine's frame 3 equals the core pipeline's on the same cameras (rows top first in both)
    mode = {"BILINEAR": dict(upscale="bilinear"), "FAST": {}, "AO_BILATERAL": dict(sr="ao"),
            "BILINEAR_ACCUMULATED": dict(upscale="bilinear", classical_ao="accumulated",
                                         classical_geometry="accumulated")}[model]
    settings = SRSettings(shading=Shading(background=None), source=source.lower(), **mode)
    ref = SRRenderer(load_volume(DEMO), ISO, path, settings)
    frames = [ref.render(i) for i in range(3)]
    cov = ch["ViewLayer.Coverage.X"]
    assert cov.shape == (48, 64) and 0.02 < cov.mean() < 0.9
    np.testing.assert_allclose(cov, frames[2].gbuffer.coverage, atol=1e-4)
    hit = frames[2].gbuffer.coverage > 0
    np.testing.assert_allclose(ch["ViewLayer.Depth.Z"][hit], frames[2].gbuffer.depth[hit], rtol=1e-4)
    np.testing.assert_allclose(ch["ViewLayer.Combined.A"], frames[2].combined[..., 3], atol=1e-4)
    np.testing.assert_allclose(ch["ViewLayer.Combined.R"], frames[2].combined[..., 0], atol=1e-3)


@pytest.mark.parametrize("model", ["FAST", "AO_BILATERAL"])
def test_blender_animation_renders_the_next_frame_ahead_and_writes_the_same_files(addon, tmp_path, monkeypatch,
                                                                                 model):
    """`-a` in background renders frame N+1 while Blender writes N: frames 2 and 3 come from the thread, and
    every pass of every file equals a render with it off."""
    from isosr_addon.exr import read_exr

    bridge_mod, engine_mod = addon.operators.bridge, addon.operators.engine

    blend, _ = build_scene(tmp_path, model)
    taken = []
    take = bridge_mod.RenderJob.take_ahead
    monkeypatch.setattr(bridge_mod.RenderJob, "take_ahead",
                        lambda self, frame: taken.append((frame, take(self, frame))) or taken[-1][1])
    files = {}
    for ahead in (True, False):
        monkeypatch.setattr(engine_mod, "RENDER_AHEAD", ahead)
        bridge_mod._JOB.clear()
        bpy.ops.wm.open_mainfile(filepath=blend)
        bpy.ops.render.render(animation=True)
        files[ahead] = [read_exr(str(tmp_path / "frames" / f"f_000{k}.exr"))[0] for k in (1, 2, 3)]
    assert [(f, out is not None) for f, out in taken] == [(1, False), (2, True), (3, True), (1, False), (2, False),
                                                          (3, False)]
    for a, b in zip(files[True], files[False]):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_a_frame_rendered_ahead_for_another_scene_is_rolled_back(addon):
    """A frame rendered ahead whose scene or settings changed before its turn (refresh_job: a sequence's next
    file, animated lights) is dropped with its recurrent state: the frame rendered again equals a sequential
    render with the new settings, and the job stops rendering ahead; another frame is dropped the same way."""
    from dataclasses import replace

    from isosr_addon.camera import orbit_path
    from isosr_addon.pipeline import Shading, SRRenderer, SRSettings
    from isosr_addon.scene import as_scene
    from isosr_addon.volume import load_volume

    vol = load_volume(DEMO)
    c, r = vol.bounding_sphere()
    cams = orbit_path(c, r, 4, 64, 48, azimuth_end=9.0)
    base = SRSettings(model="fast")
    lit = replace(base, shading=Shading(color=(0.9, 0.3, 0.2)))
    seq = SRRenderer(vol, ISO, cams, base)
    want = [seq.render(0), seq.render(1)]
    seq.settings = lit
    want += [seq.render(2), seq.render(3)]
    RenderJob = addon.operators.bridge.RenderJob
    same = lambda a, b: np.testing.assert_array_equal(a.combined, b.combined)
    job = RenderJob(None, as_scene(vol, ISO), cams, 1, base)
    same(job.render(1), want[0])
    job.render_ahead(2)
    same(job.take_ahead(2), want[1])
    job.render_ahead(3)
    job.wait_ahead()
    job.renderer.settings = lit   # what refresh_job does when the lights move
    assert job.take_ahead(3) is None and job.ahead_missed
    same(job.render(3), want[2])
    job.render_ahead(4)
    assert job.take_ahead(4) is None
    same(job.render(4), want[3])

    gap = SRRenderer(vol, ISO, cams, base)
    gap.render(0)
    job = RenderJob(None, as_scene(vol, ISO), cams, 1, base)
    job.render(1)
    job.render_ahead(2)
    assert job.take_ahead(3) is None and not job.ahead_missed   # frame 3 asked for instead: frame 2 undone
    same(job.render(3), gap.render(2))
def test_render_animation_operator_writes_frames_and_reports_errors(addon, tmp_path):
    blend, _ = build_scene(tmp_path, "BILINEAR", frames=2)
    bpy.ops.wm.open_mainfile(filepath=blend)
    assert bpy.ops.isosr.render_animation() == {"FINISHED"}
    assert sorted(os.listdir(tmp_path / "ops")) == ["0001.exr", "0001.png", "0002.exr", "0002.png"]
    # Output > Overwrite off keeps whole frames (a frame without its PNG is not whole); on, replaces them
    first = os.path.getmtime(tmp_path / "ops" / "0001.exr")
    os.remove(tmp_path / "ops" / "0002.png")
    bpy.context.scene.render.use_overwrite = False
    assert bpy.ops.isosr.render_animation() == {"FINISHED"}
    assert os.path.getmtime(tmp_path / "ops" / "0001.exr") == first and (tmp_path / "ops" / "0002.png").exists()
    bpy.context.scene.render.use_overwrite = True
    bpy.context.scene.render.image_settings.exr_codec = "PIZ"   # Output > Codec is followed
    assert bpy.ops.isosr.render_animation() == {"FINISHED"}
    assert os.path.getmtime(tmp_path / "ops" / "0001.exr") > first
    import OpenEXR
    with OpenEXR.File(str(tmp_path / "ops" / "0001.exr")) as f:
        assert f.header()["compression"] == OpenEXR.PIZ_COMPRESSION
    bpy.ops.isosr.suggest_iso()
    assert bpy.data.objects["nut"].data.isosr.iso == pytest.approx(ISO, rel=0.05)
    bpy.context.scene.camera = None
    with pytest.raises(RuntimeError, match="no camera"):
        bpy.ops.isosr.render_frame()
    bpy.context.scene.camera = bpy.data.objects["cam"]
    bpy.data.objects["nut"].data.isosr.grid = "temperature"
    with pytest.raises(RuntimeError, match="temperature"):
        bpy.ops.isosr.render_frame()
    bpy.data.objects["nut"].data.isosr.grid = ""
    bpy.context.scene.isosr.volume_object.data.filepath = str(tmp_path / "missing.vdb")
    with pytest.raises(RuntimeError, match="missing"):
        bpy.ops.isosr.render_frame()
    # an unsaved file: a //-relative output folder has nothing to be relative to
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.context.scene.isosr.output_dir.startswith("//") and not bpy.data.filepath
    with pytest.raises(RuntimeError, match="not saved yet"):
        bpy.ops.isosr.render_animation()


def _render_chunks(blend, folder, chunks, **settings):
    """`blender -b blend -s S -e E -a` for each (S, E): the file opened afresh, its range narrowed like -s/-e."""
    for start, end in chunks:
        bpy.ops.wm.open_mainfile(filepath=blend)
        scene = bpy.context.scene
        for k, v in settings.items():
            setattr(scene.isosr, k, v)
        scene.frame_start, scene.frame_end = start, end
        scene.render.filepath = os.path.join(folder, "f_")
        bpy.ops.render.render(animation=True)
    return folder


def _exr_difference(a, b, frames, channel=None):
    """Largest |a - b| over every channel (or one channel's mean) of frames f_NNNN.exr in folders a and b."""
    from isosr_addon.exr import read_exr

    worst = 0.0
    for n in frames:
        x, _ = read_exr(os.path.join(a, f"f_{n:04d}.exr"))
        y, _ = read_exr(os.path.join(b, f"f_{n:04d}.exr"))
        assert x.keys() == y.keys()
        if channel:
            worst = max(worst, float(np.abs(x[channel] - y[channel]).mean()))
        else:
            worst = max(worst, max(float(np.abs(x[k] - y[k]).max()) for k in x))
    return worst


@pytest.mark.parametrize("model,restart", [("FAST", 6), ("AO_BILATERAL", 6), ("BILINEAR", 0)])
def test_farm_chunks_with_s_and_e_equal_one_run(addon, tmp_path, model, restart):
    """Two `blender -b -s/-e` chunks (1-6, 7-12) equal one run of 1-12 within 1e-3 on every pass: the saved frame
    range keeps the whole path (warm-up, depth range); the recurrent modes restart every 6 frames in both."""
    blend, _ = build_scene(tmp_path, model, frames=12)
    bpy.ops.wm.open_mainfile(filepath=blend)
    bpy.context.scene.isosr.restart_every = restart
    bpy.ops.wm.save_mainfile()
    assert (bpy.context.scene.isosr.path_start, bpy.context.scene.isosr.path_end) == (1, 12)   # on_save_pre
    whole = _render_chunks(blend, str(tmp_path / "whole"), [(1, 12)])
    chunks = _render_chunks(blend, str(tmp_path / "chunks"), [(1, 6), (7, 12)])
    assert sorted(os.listdir(chunks)) == [f"f_{n:04d}.exr" for n in range(1, 13)]
    assert _exr_difference(whole, chunks, range(1, 13)) <= 1e-3
    if model == "BILINEAR":
        # a requeued chunk with Output > Overwrite off renders only the frame that is missing (Blender's rule)
        kept = {n: os.path.getmtime(os.path.join(chunks, f"f_{n:04d}.exr")) for n in range(7, 13) if n != 9}
        os.remove(os.path.join(chunks, "f_0009.exr"))
        bpy.ops.wm.open_mainfile(filepath=blend)
        bpy.context.scene.render.use_overwrite = False
        bpy.ops.wm.save_mainfile()
        _render_chunks(blend, chunks, [(7, 12)])
        assert all(os.path.getmtime(os.path.join(chunks, f"f_{n:04d}.exr")) == m for n, m in kept.items())
        assert _exr_difference(whole, chunks, [9]) <= 1e-3
    if model == "FAST":
        # without restarts the second chunk warms up from frame 3 (4 frames): closer to the whole run than a
        # chunk that starts cold (warm-up 0), though not exact
        warm = _render_chunks(blend, str(tmp_path / "warm"), [(7, 12)], restart_every=0)
        cold = _render_chunks(blend, str(tmp_path / "cold"), [(7, 12)], restart_every=0, warmup=0)
        plain = _render_chunks(blend, str(tmp_path / "plain"), [(1, 12)], restart_every=0)
        c = "ViewLayer.Combined.R"
        assert _exr_difference(plain, warm, [7], c) < _exr_difference(plain, cold, [7], c)


def test_vdb_sequences_render_each_frames_file_and_keep_the_job(addon, tmp_path):
    """A Blender VDB sequence (nut_0001.vdb ... moving 3 voxels a frame): each frame shows its own file."""
    from isosr_addon.exr import read_exr
    from isosr_addon.pipeline import SRRenderer, SRSettings
    from isosr_addon.volume import load_volume, save_vdb

    src = load_volume(DEMO)
    core = src.values[1:-1, 1:-1, 1:-1]
    seq = []
    for f in (1, 2, 3):
        m = src.index_to_world.copy()
        m[:3, 3] += (src.index_origin + np.array([3.0 * (f - 1), 0, 0]))
        p = str(tmp_path / f"nut_{f:04d}.vdb")
        save_vdb(p, core, m)
        seq.append(p)
    blend, path = build_scene(tmp_path, "BILINEAR")
    bpy.ops.wm.open_mainfile(filepath=blend)
    vd = bpy.data.objects["nut"].data
    vd.filepath = seq[0]
    vd.is_sequence = True
    vd.frame_start, vd.frame_duration = 1, 3
    bpy.ops.render.render(animation=True)
    for f in (1, 3):
        ch, _ = read_exr(str(tmp_path / "frames" / f"f_{f:04d}.exr"))
        ref = SRRenderer(load_volume(seq[f - 1]), ISO, path, SRSettings(upscale="bilinear")).render(f - 1)
        np.testing.assert_allclose(ch["ViewLayer.Coverage.X"], ref.gbuffer.coverage, atol=1e-4)
    first = SRRenderer(load_volume(seq[0]), ISO, path, SRSettings(upscale="bilinear")).render(2)
    assert np.abs(first.gbuffer.coverage - ch["ViewLayer.Coverage.X"]).mean() > 0.005   # the file did change


def test_compositor_setup_reshades_the_engines_passes(addon, tmp_path):
    """Render Layers (IsoSR engine) -> IsoSR Shading -> output equals shading.shade on the same passes."""
    from isosr_addon.exr import read_exr
    from isosr_addon.shading import shade

    blend, _ = build_scene(tmp_path, "BILINEAR", frames=1)
    bpy.ops.wm.open_mainfile(filepath=blend)
    scene = bpy.context.scene
    addon.nodes.setup_compositor(scene, passes_dir=str(tmp_path / "passes") + os.sep)
    r = scene.render
    r.image_settings.media_type = "IMAGE"
    r.image_settings.file_format = "OPEN_EXR"
    r.filepath = str(tmp_path / "shaded.exr")
    bpy.ops.render.render(write_still=True)
    out, _ = read_exr(str(tmp_path / "shaded.exr"))
    passes = sorted(os.listdir(tmp_path / "passes"))
    assert passes, "the File Output node wrote nothing"
    ch, _ = read_exr(str(tmp_path / "passes" / passes[0]))
    assert passes[0].startswith("isosr_passes_")
    vn = np.stack([ch[f"ViewNormal.{c}"] for c in "XYZ"], -1)
    ao, cov = ch["AO.V"], ch["Alpha.V"]
    assert 0.02 < cov.mean() < 0.9   # (the nut is convex: AO 1; test_compositor.py varies AO)
    got = np.stack([out[c] for c in "RGB"], -1)
    s = scene.isosr
    expect = shade(vn, cov, ao, color=tuple(s.color), background=tuple(s.background))
    np.testing.assert_allclose(np.stack([ch[f"Shaded.{c}"] for c in "RGB"], -1), expect[..., :3], atol=1e-3)
    np.testing.assert_allclose(got, expect[..., :3], atol=2e-3)   # the composite output file is half float


class _Layout:
    """Stands in for bpy's UILayout (not constructible headless): checks that every drawn property exists."""

    use_property_split = False

    def __init__(self, seen):
        self.seen = seen

    def column(self, **_):
        return self

    row = column

    def separator(self, **_):
        pass

    def label(self, **_):
        pass

    def prop(self, data, name, **_):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.seen.append(name)

    def operator(self, idname, **_):
        mod, op = idname.split(".")
        assert hasattr(getattr(bpy.ops, mod), op), idname
        self.seen.append(idname)

    def template_list(self, list_id, _, data, prop, active_data, active_prop, **__):
        assert hasattr(bpy.types, list_id), list_id
        for owner, name in ((data, prop), (active_data, active_prop)):
            self.prop(owner, name)


def test_a_new_scene_renders_full_res_geometry_with_upscaled_ao_by_default(addon):
    from isosr_addon.pipeline import SRSettings

    # the default Upscaler is the mode on this CPU's time-vs-colour front (README), as the CLI's default --sr
    s = bpy.context.scene.isosr
    assert s.model == "AO_BILATERAL"
    settings = addon.operators.bridge.scene_sr_settings(bpy.context.scene)
    assert (settings.sr, settings.ao_upscale) == ("ao", "bilateral")
    core = SRSettings()   # the panel's defaults are the core's
    assert (settings.ao_rays, settings.accumulate, settings.warmup, settings.edge_ssaa) == (
        core.ao_rays, core.accumulate, core.warmup, core.edge_ssaa)
    # G-buffer Cycles is for the geometry upscalers' low-res passes: the full-res modes ray-cast regardless
    s.source = "CYCLES"
    assert addon.operators.bridge.scene_sr_settings(bpy.context.scene).source == "raycast"
    s.model = "FAST"
    settings = addon.operators.bridge.scene_sr_settings(bpy.context.scene)
    assert (settings.sr, settings.source) == ("geometry", "cycles")
    assert settings.network_ao == core.network_ao == "accumulated"   # measured AO for the geometry networks
    s.ray_cast_ao, s.ao_rays = False, 8
    settings = addon.operators.bridge.scene_sr_settings(bpy.context.scene)
    assert (settings.network_ao, settings.ao_rays) == ("inferred", 8)
    s.ray_cast_ao, s.ao_rays = True, 16
    assert settings.network_geometry == core.network_geometry == "accumulated"   # Accumulate Geometry on
    s.accumulate_geometry, s.accumulate = False, 16
    assert addon.operators.bridge.scene_sr_settings(bpy.context.scene).network_geometry == "network"
    assert addon.operators.bridge.scene_sr_settings(bpy.context.scene).accumulate == 16   # (Ray-cast AO on)
    s.model = "BILINEAR"   # no jittered sub-frames for a classical upscaler
    assert addon.operators.bridge.scene_sr_settings(bpy.context.scene).accumulate == 1
    s.model = "BILINEAR_ACCUMULATED"   # unless it is given the networks' accumulated geometry and AO
    settings = addon.operators.bridge.scene_sr_settings(bpy.context.scene)
    assert (settings.accumulate, settings.classical_geometry, settings.classical_ao) == (16, "accumulated",
                                                                                         "accumulated")
    s.model, s.accumulate_geometry, s.accumulate = "FAST", True, 1


def test_a_file_saved_before_the_defaults_changed_renders_as_it_did(addon, tmp_path, capsys):
    """An IsoSR scene saved before the settings were versioned (settings_version 0: Upscaler default Fast network,
    8 AO rays) keeps those where it left them at their defaults; what it set stays, and a file saved now (stamped)
    or a scene of another engine takes the current defaults."""
    bridge = addon.operators.bridge
    blend, _ = build_scene(tmp_path, "BILINEAR", frames=1)
    s = bpy.context.scene.isosr
    assert s.settings_version == bridge.SETTINGS_VERSION         # stamped by the save

    def reopen_as_old(version=0, **set_props):
        s = bpy.context.scene.isosr
        for name in ("model", "ao_rays", "edge_ssaa", "ray_cast_ao", "accumulate_geometry"):
            s.property_unset(name)
        for name, value in set_props.items():
            setattr(s, name, value)
        s.property_unset("settings_version")
        if version:
            s.settings_version = version
        lst = bpy.app.handlers.save_pre   # an old IsoSR saved without the stamp
        stamp = addon.operators.handlers.on_save_pre
        lst.remove(stamp)
        try:
            bpy.ops.wm.save_as_mainfile(filepath=blend)
        finally:
            lst.append(stamp)
        bpy.ops.wm.open_mainfile(filepath=blend)
        return bpy.context.scene.isosr

    old = reopen_as_old()
    assert (old.model, old.ao_rays, old.edge_ssaa, old.ray_cast_ao, old.settings_version) == (
        "FAST", 8, 0, False, bridge.SETTINGS_VERSION)
    assert "keeps its defaults of then: model = 'FAST', ao_rays = 8, edge_ssaa = 0, ray_cast_ao = False" in \
        capsys.readouterr().out
    assert (bridge.scene_sr_settings(bpy.context.scene).sr,
            bridge.scene_sr_settings(bpy.context.scene).network_ao) == ("geometry", "inferred")
    old = reopen_as_old(version=1)                               # saved before edge supersampling was on
    assert (old.model, old.ao_rays, old.edge_ssaa, old.ray_cast_ao) == (bridge.DEFAULT_UPSCALER, 16, 0, False)
    old = reopen_as_old(version=2, model="FAST")                 # before the networks' AO was ray-cast
    assert (old.model, old.edge_ssaa, old.ray_cast_ao) == ("FAST", 2, False)
    old = reopen_as_old(version=3, model="FAST")                 # before the networks' geometry took the hits
    assert (old.model, old.ray_cast_ao, old.accumulate_geometry) == ("FAST", True, False)
    old = reopen_as_old(model="AO_BILATERAL")                    # set by the user: kept, its rays pinned
    assert (old.model, old.ao_rays) == ("AO_BILATERAL", 8)
    bpy.context.scene.render.engine = "CYCLES"                  # not an IsoSR scene: the current defaults
    old = reopen_as_old()
    assert (old.model, old.ao_rays) == (bridge.DEFAULT_UPSCALER, 16)
    bpy.context.scene.render.engine = "ISOSR"
    for name in ("model", "ao_rays", "edge_ssaa", "ray_cast_ao", "accumulate_geometry"):   # saved now: the defaults
        bpy.context.scene.isosr.property_unset(name)
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    now = bpy.context.scene.isosr
    assert (now.model, now.ao_rays, now.edge_ssaa, now.ray_cast_ao, now.accumulate_geometry) == (
        bridge.DEFAULT_UPSCALER, 16, 2, True, True)
    capsys.readouterr()
    now["model"] = 2   # a file that chose the Quality network, no longer shipped: it reads as Fast, said so
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    bpy.ops.wm.open_mainfile(filepath=blend)
    assert bpy.context.scene.isosr.model == "FAST"
    assert "model = 'FAST' (the Quality network is no longer shipped)" in capsys.readouterr().out


def test_panels_draw_existing_properties_and_operators(addon, tmp_path):
    build_scene(tmp_path, "BILINEAR", frames=1)
    panels = addon.operators.panels
    seen = []
    panels.draw_settings(_Layout(seen), bpy.context.scene.isosr)
    panels.draw_shading(_Layout(seen), bpy.context.scene.isosr)
    assert {"iso", "grid", "model", "isosr.render_animation", "isosr.suggest_iso", "background", "surfaces",
            "color_grid", "use_scene_lights", "isosr.surface_add"} <= set(seen)
    seen.clear()
    for model, shown in (("FAST", True), ("BILINEAR", False), ("BILINEAR_ACCUMULATED", False)):
        bpy.context.scene.isosr.model = model   # Ray-cast AO only where a network infers AO
        panels.draw_settings(_Layout(seen), bpy.context.scene.isosr)
        assert ("ray_cast_ao" in seen) == shown
        # the jittered sub-frames' settings where the mode takes them
        assert ("accumulate" in seen) == ("edge_ssaa" in seen) == (model != "BILINEAR")
        seen.clear()
    obj = bpy.data.objects.new("cut", None)
    bpy.context.scene.collection.objects.link(obj)
    panels.ISOSR_PT_object.draw_header(type("P", (), {"layout": _Layout(seen)})(), type("C", (), {"object": obj})())
    assert seen == ["isosr_cutaway"]


def test_a_volume_without_a_file_is_rendered_from_its_evaluated_grids(addon, tmp_path):
    """A Mesh to Volume object (no VDB on disk) goes to the ray-caster through a temporary VDB: a 2 m cube seen
    from 6 m along +X has its front face at depth 5."""
    from mathutils import Matrix

    from isosr_addon.camera import look_at
    from isosr_addon.exr import read_exr

    scene = bpy.context.scene
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    cube = bpy.context.active_object
    cube.hide_render = True
    vol = bpy.data.objects.new("gen", bpy.data.volumes.new("gen"))
    scene.collection.objects.link(vol)
    m = vol.modifiers.new("m2v", "MESH_TO_VOLUME")
    m.object, m.resolution_mode, m.voxel_size = cube, "VOXEL_SIZE", 0.05
    vol.data.isosr.iso = 0.02   # Mesh to Volume's fog rises from 0 at the mesh inwards: a low iso is the mesh
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.matrix_world = Matrix(look_at((6.0, 0.0, 0.0), (0.0, 0.0, 0.0)).tolist())
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 48, 32, 100
    s = scene.isosr
    s.volume_object, s.model = vol, "BILINEAR"
    s.output_dir = str(tmp_path) + os.sep
    assert bpy.ops.isosr.render_frame() == {"FINISHED"}
    ch, _ = read_exr(str(tmp_path / f"{scene.frame_current:04d}.exr"))
    depth = ch["ViewLayer.Depth.Z"]
    assert abs(float(depth[14:18, 22:26].mean()) - 5.0) < 0.05   # one voxel
    import tempfile

    def temporary_vdbs():   # this process's (the other test matrix runs beside it, with its own)
        return [f for f in os.listdir(tempfile.gettempdir()) if f == f"isosr_gen_{os.getpid()}.vdb"]

    assert not temporary_vdbs()   # the VDB written for the render is gone
    # an animation keeps one job (and the recurrent state) although the VDB is written again every frame
    from isosr_addon.pipeline import SRRenderer

    jobs = []

    def seen(*_):
        jobs.append(id(addon.operators.bridge._JOB.get("job")))

    scene.frame_start, scene.frame_end = 1, 3
    r.engine, r.filepath = "ISOSR", str(tmp_path / "anim" / "f_")
    bpy.app.handlers.render_post.append(seen)
    try:
        bpy.ops.render.render(animation=True)
    finally:
        bpy.app.handlers.render_post.remove(seen)
    assert len(jobs) == 3 and len(set(jobs)) == 1 and not temporary_vdbs()
    assert isinstance(addon.operators.bridge._JOB["job"].renderer, SRRenderer)


def test_warm_up_thread_runs_once_reports_failures_and_f12_waits_for_it(addon, tmp_path, monkeypatch):
    """The background warm-up (started at enable in the UI when numba's cache lacks the kernels): one thread at
    a time, its state in the panel's line, a failure reported in one line; an F12 while it runs waits for it and
    then renders, an F12 cancelled while waiting renders nothing. The real warm-up compiles the default render's
    kernels (warm_up runs the pipeline itself)."""
    import threading

    from isosr_addon import pipeline
    from isosr_addon.errors import IsoSRError

    warmup = addon.operators.warmup
    gates, order = {1: threading.Event(), 2: threading.Event()}, []

    def slow(settings, surfaces=1):   # each phase ends when its gate opens
        warmed.append((settings.sr, settings.ao_upscale))
        gates[surfaces].wait(30)
        order.append(f"warm-up of {surfaces} surface(s) done")

    warmed = []

    gate = gates[1]
    gates[2].set()
    monkeypatch.setattr(pipeline, "warm_up", slow)
    monkeypatch.setitem(warmup._STATE, "thread", None)
    assert warmup.start() and not warmup.start()          # one at a time
    assert warmup.running() and "compiling" in warmup.status_line().lower()
    assert not warmup.wait(lambda: True)                   # Esc while waiting: returns at once
    blend, _ = build_scene(tmp_path, "BILINEAR", frames=1)
    threading.Timer(0.5, gate.set).start()
    real_wait = warmup.wait
    monkeypatch.setattr(warmup, "wait", lambda *a, **k: (order.append("F12 waits"), real_wait(*a, **k))[1])
    bpy.ops.render.render(write_still=True)
    warmup._STATE["thread"].join(5)
    assert order == ["F12 waits", "warm-up of 1 surface(s) done", "warm-up of 2 surface(s) done"]
    assert warmed == [("ao", "bilateral")] * 2   # the kernels of a new scene's default Upscaler
    assert warmup.state() == "ready" and warmup.status_line() is None
    assert len(os.listdir(tmp_path / "frames")) == 1                 # and then it rendered

    # a scene of two isosurfaces renders the second compiled version: its F12 waits for the second phase too
    gate2, order[:] = threading.Event(), []
    gates[2] = gate2
    monkeypatch.setitem(warmup._STATE, "thread", None)
    warmup.start()
    assert real_wait() and warmup.busy() and not warmup.running()    # ready, the second phase running
    extra = bpy.data.objects["nut"].data.isosr.surfaces.add()
    extra.iso = ISO + 20.0
    # the second phase ends only once F12 waits for it
    monkeypatch.setattr(warmup, "wait", lambda *a, **k: (order.append("F12 waits"), gate2.set(),
                                                         real_wait(*a, **k))[2])
    bpy.ops.render.render(write_still=True)
    assert order == ["warm-up of 1 surface(s) done", "F12 waits", "warm-up of 2 surface(s) done"]

    def broken(settings, surfaces=1):
        raise IsoSRError("no space left on device")

    monkeypatch.setattr(pipeline, "warm_up", broken)
    monkeypatch.setitem(warmup._STATE, "thread", None)
    warmup.start()
    warmup.wait()
    assert warmup.state() == "failed" and warmup.status_line().startswith("Ray-caster warm-up failed: no space")
    monkeypatch.setitem(warmup._STATE, "thread", None)
    monkeypatch.setattr(pipeline, "warm_up", lambda settings, surfaces=1: 1.0)
    warmup.start()
    assert warmup.wait() and warmup.state() == "ready"


def test_kernels_compiled_reads_this_pythons_cache_index_and_its_age(addon, tmp_path, monkeypatch):
    """What decides the warm-up and the "compiling" status: an index of the cast kernel for this Python, not
    older than kernels.py, under NUMBA_CACHE_DIR when set (numba's own rule)."""
    import sys

    bridge = addon.operators.bridge
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert not bridge.kernels_compiled()
    sub = tmp_path / "some" / "path"
    sub.mkdir(parents=True)
    other = sub / ("kernels.cast_kernel-446.py%d%d.nbi" % (sys.version_info[0], sys.version_info[1] + 1))
    other.write_bytes(b"")
    assert not bridge.kernels_compiled()                   # another Python's cache
    mine = sub / ("kernels.cast_kernel-446.py%d%d.nbi" % sys.version_info[:2])
    mine.write_bytes(b"")
    assert bridge.kernels_compiled()
    os.utime(mine, (1.0, 1.0))                              # older than kernels.py: numba would recompile
    assert not bridge.kernels_compiled()
