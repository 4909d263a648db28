"""The "IsoSR Shading" compositor node group re-shades saved passes exactly like the Python shading function."""
import numpy as np

from conftest import SPHERE_C, camera_towards, import_addon, render_composite
from isosr_addon.gbuffer import render_frame, write_frame
from isosr_addon.shading import shade


def test_node_group_matches_python_shading(tmp_path, sphere):
    import bpy

    import importlib

    import_addon()
    nodes = importlib.import_module("isosr.nodes")
    GROUP_NAME, build_shading_group = nodes.GROUP_NAME, nodes.build_shading_group

    bpy.ops.wm.read_homefile(use_empty=True)
    # a sphere on the background; AO is ramped across the frame so the AO term varies
    cams = [camera_towards(SPHERE_C, (1, 0.4, 0.3), 12.0, width=40, height=30)] * 2
    g = render_frame(sphere, cams, 1, 0.0, ao_samples=16, ssaa=2)
    g.ao = (g.ao * np.linspace(0.3, 1.0, g.ao.shape[1])[None, :]).astype(np.float32)   # varied AO
    path = write_frame(g, str(tmp_path), 1, precision="full")[0]   # the group's math, not half rounding
    params = dict(color=(0.9, 0.6, 0.3), ambient=0.15, diffuse=0.7, specular=0.4, shininess=8.0, ao_strength=0.7,
                  light_dir=(0.3, 0.4, 0.85), background=(0.05, 0.1, 0.2))
    expect = shade(g.view_normal, g.coverage, g.ao, **params)

    scene = bpy.context.scene
    # the set-up operator's EXR route: Image node on the CLI's EXR -> IsoSR Shading -> output
    tree = nodes.setup_compositor(scene, exr_path=path)
    group = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeGroup")
    assert bpy.data.node_groups[GROUP_NAME] is group.node_tree

    def set_params(group):
        group.inputs["Color"].default_value = (*params["color"], 1.0)
        for name, key in (("Ambient", "ambient"), ("Diffuse", "diffuse"), ("Specular", "specular"),
                          ("Shininess", "shininess"), ("AO Strength", "ao_strength")):
            group.inputs[name].default_value = params[key]
        group.inputs["Light Direction"].default_value = params["light_dir"]
        group.inputs["Background"].default_value = (*params["background"], 1.0)

    set_params(group)
    out = render_composite(bpy, scene, str(tmp_path / "shaded.exr"), 40, 30)
    got = np.stack([out[c] for c in "RGB"], -1)
    # every term shows in this frame: highlights, AO and the background
    no_spec = shade(g.view_normal, g.coverage, g.ao, **dict(params, specular=0.0))
    assert np.abs(expect - no_spec).max() > 0.1 and 0.1 < g.hit.mean() < 0.9
    assert np.abs(got - expect[..., :3]).max() <= 1e-3
    # the CLI's frames are an image sequence: at frame 2 the node shows 0002.exr (here its AO ramp reversed)
    g2 = render_frame(sphere, cams, 1, 0.0, ao_samples=16, ssaa=2)
    g2.ao = (g2.ao * np.linspace(1.0, 0.3, g2.ao.shape[1])[None, :]).astype(np.float32)
    write_frame(g2, str(tmp_path), 2, precision="full")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    tree = nodes.setup_compositor(scene, exr_path=path)
    image = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeImage").image
    assert image.source == "SEQUENCE"
    set_params(next(n for n in tree.nodes if n.bl_idname == "CompositorNodeGroup"))
    scene.frame_set(2)
    got = np.stack([render_composite(bpy, scene, str(tmp_path / "shaded2.exr"), 40, 30)[c] for c in "RGB"], -1)
    expect2 = shade(g2.view_normal, g2.coverage, g2.ao, **params)
    assert np.abs(expect2 - expect).max() > 0.05 and np.abs(got - expect2[..., :3]).max() <= 1e-3
    # rebuilding keeps one group of that name
    build_shading_group(bpy)
    assert sum(t.name.startswith(GROUP_NAME) for t in bpy.data.node_groups) == 1


def test_node_group_takes_the_surface_colour_pass(tmp_path, sphere):
    """A scene with surface colours: the set-up links DiffCol to the group's Color, so the composite equals
    the Python shading with that colour per pixel."""
    import importlib

    import bpy

    from isosr_addon.scene import Clip, Scene, Surface

    import_addon()
    nodes = importlib.import_module("isosr.nodes")
    bpy.ops.wm.read_homefile(use_empty=True)
    cams = [camera_towards(SPHERE_C, (1, 0.4, 0.3), 12.0, width=40, height=30)] * 2
    two = Scene([Surface(sphere, 0.0, (0.9, 0.2, 0.1)), Surface(sphere, -0.1, (0.1, 0.3, 0.9))],
                [Clip.plane(SPHERE_C, (1, 0.4, 0.3))])
    g = render_frame(two, cams, 1, None, ao_samples=16)
    assert len({tuple(np.round(c, 3)) for c in g.diffuse_color[g.coverage == 1]}) == 2   # both colours in view
    path = write_frame(g, str(tmp_path), 1, precision="full")[0]
    scene = bpy.context.scene
    tree = nodes.setup_compositor(scene, exr_path=path)
    group = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeGroup")
    assert group.inputs["Color"].is_linked
    group.inputs["Background"].default_value = (0.05, 0.1, 0.2, 1.0)
    got = np.stack([render_composite(bpy, scene, str(tmp_path / "shaded.exr"), 40, 30)[c] for c in "RGB"], -1)
    expect = shade(g.view_normal, g.coverage, g.ao, color=g.diffuse_color, background=(0.05, 0.1, 0.2))
    assert np.abs(got - expect[..., :3]).max() <= 1e-3
