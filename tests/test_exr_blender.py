"""EXRs written by the CLI open in Blender as passes, with the values and orientation we wrote."""
import numpy as np

from conftest import SPHERE_C, camera_towards, compositor_tree, render_composite
from isosr_addon.gbuffer import render_frame, write_frame


def test_blender_reads_the_passes(tmp_path, sphere):
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True)
    cams = [camera_towards(SPHERE_C, (1, 0.2, 0.3), 10.0, width=24, height=16)] * 2
    g = render_frame(sphere, cams, 1, 0.0, ao_samples=8)
    path = write_frame(g, str(tmp_path), 2)[0]
    scene = bpy.context.scene
    tree = compositor_tree(bpy, scene)
    node = tree.nodes.new("CompositorNodeImage")
    node.image = bpy.data.images.load(path)
    names = {o.name for o in node.outputs}
    assert {"Combined", "Alpha", "Depth", "Normal", "ViewNormal", "Ambient Occlusion", "Mask",
            "Vector"} <= names
    # The compositor passes Depth through unchanged: same values, same row order.
    tree.links.new(node.outputs["Depth"], tree.nodes.new("NodeGroupOutput").inputs[0])
    out = render_composite(bpy, scene, str(tmp_path / "composited.exr"), 24, 16)
    assert g.hit.sum() > 20
    assert np.array_equal(out["R"], g.depth)
