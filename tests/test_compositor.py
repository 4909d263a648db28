"""The "IsoSR Shading" compositor node group re-shades saved passes exactly like the Python shading function."""
import numpy as np

from conftest import SPHERE_C, camera_towards
from isosr_addon.exr import read_exr
from isosr_addon.gbuffer import render_frame, write_frame
from isosr_addon.shading import shade


def test_node_group_matches_python_shading(tmp_path, sphere):
    import bpy

    from nodes.shading_group import GROUP_NAME, build_shading_group  # bpy-only module, no add-on import

    bpy.ops.wm.read_homefile(use_empty=True)
    # a sphere on the background; AO is ramped across the frame so the AO term varies
    cams = [camera_towards(SPHERE_C, (1, 0.4, 0.3), 12.0, width=40, height=30)] * 2
    g = render_frame(sphere, cams, 1, 0.0, ao_samples=16, ssaa=2)
    g.ao = (g.ao * np.linspace(0.3, 1.0, g.ao.shape[1])[None, :]).astype(np.float32)   # varied AO
    path = write_frame(g, str(tmp_path), 1)[0]
    params = dict(color=(0.9, 0.6, 0.3), ambient=0.15, diffuse=0.7, specular=0.4, shininess=8.0, ao_strength=0.7,
                  light_dir=(0.3, 0.4, 0.85), background=(0.05, 0.1, 0.2))
    expect = shade(g.view_normal, g.coverage, g.ao, **params)

    scene = bpy.context.scene
    tree = bpy.data.node_groups.new("comp", "CompositorNodeTree")
    tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    scene.compositing_node_group = tree
    img = tree.nodes.new("CompositorNodeImage")
    img.image = bpy.data.images.load(path)
    group = tree.nodes.new("CompositorNodeGroup")
    group.node_tree = build_shading_group(bpy)
    assert bpy.data.node_groups[GROUP_NAME] is group.node_tree
    tree.links.new(img.outputs["ViewNormal"], group.inputs["View Normal"])
    tree.links.new(img.outputs["Ambient Occlusion"], group.inputs["AO"])
    tree.links.new(img.outputs["Alpha"], group.inputs["Alpha"])
    tree.links.new(img.outputs["Depth"], group.inputs["Depth"])
    group.inputs["Color"].default_value = (*params["color"], 1.0)
    for name, key in (("Ambient", "ambient"), ("Diffuse", "diffuse"), ("Specular", "specular"),
                      ("Shininess", "shininess"), ("AO Strength", "ao_strength")):
        group.inputs[name].default_value = params[key]
    group.inputs["Light Direction"].default_value = params["light_dir"]
    group.inputs["Background"].default_value = (*params["background"], 1.0)
    tree.links.new(group.outputs["Image"], tree.nodes.new("NodeGroupOutput").inputs[0])
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 40, 30, 100
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.filepath = str(tmp_path / "shaded.exr")
    bpy.ops.render.render(write_still=True)
    out, _ = read_exr(str(tmp_path / "shaded.exr"))
    got = np.stack([out[c] for c in "RGB"], -1)
    # every term shows in this frame: highlights, AO and the background
    no_spec = shade(g.view_normal, g.coverage, g.ao, **dict(params, specular=0.0))
    assert np.abs(expect - no_spec).max() > 0.1 and 0.1 < g.hit.mean() < 0.9
    assert np.abs(got - expect[..., :3]).max() <= 1e-3
    # rebuilding keeps one group of that name
    build_shading_group(bpy)
    assert sum(t.name.startswith(GROUP_NAME) for t in bpy.data.node_groups) == 1
