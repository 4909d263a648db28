"""Compositor node groups built from Python, their Add-menu entry and the compositor set-up operator."""
import bpy

from .shading_group import GROUP_NAME, build_shading_group


def _compositor_tree(context):
    space = context.space_data
    return getattr(space, "edit_tree", None) if getattr(space, "tree_type", "") == "CompositorNodeTree" else None


class ISOSR_OT_add_shading_node(bpy.types.Operator):
    """Add the IsoSR Shading node group (screen-space Phong x AO from View Normal, AO, Alpha)"""
    bl_idname = "isosr.add_shading_node"
    bl_label = "IsoSR Shading"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _compositor_tree(context) is not None

    def execute(self, context):
        tree = _compositor_tree(context)
        node = tree.nodes.new("CompositorNodeGroup")
        node.node_tree = build_shading_group(bpy)
        node.location = context.space_data.cursor_location
        return {"FINISHED"}


# Blender 5.3 keeps a scene's compositor in a stack of Scene Effects (Scene.compositor_effects, each with a
# node_group) and deprecates Scene.compositing_node_group for 6.0; 5.0 has only the latter. The one place that
# branches on the version: everything else gets and sets the compositor through these two functions.
SCENE_EFFECTS = bpy.app.version >= (5, 3, 0)


def scene_compositor(scene):
    """The scene's compositor node tree (5.3+: the active Scene Effect's), or None."""
    if SCENE_EFFECTS:
        effect = scene.compositor_effects.active
        return effect.node_group if effect is not None else None
    return scene.compositing_node_group


def set_scene_compositor(scene, tree):
    """Make `tree` the scene's compositor (5.3+: the active Scene Effect's node group, a new effect if none)."""
    if SCENE_EFFECTS:
        effect = scene.compositor_effects.active or scene.compositor_effects.new(tree.name)
        effect.node_group = tree
    else:
        scene.compositing_node_group = tree


def _numbered_frames(exr_path: str) -> list[int]:
    """Frame numbers of the NNNN.exr files beside exr_path (the CLI's naming), or [] when it is not one of them."""
    import os
    import re

    folder, name = os.path.split(exr_path)
    if not re.fullmatch(r"\d{4}\.exr", name):
        return []
    return sorted(int(f[:4]) for f in os.listdir(folder or ".") if re.fullmatch(r"\d{4}\.exr", f))


def setup_compositor(scene, exr_path: str | None = None, passes_dir: str | None = None):
    """Wire Render Layers (or an Image node on an EXR sequence written by the CLI) -> IsoSR Shading -> output,
    (DiffCol, where the passes have it, -> the group's Color), plus a File Output node with the passes when
    passes_dir is given. Returns the compositor tree. The group shades with its camera-space light: a render
    with scene lights matches it only in that light's direction."""
    tree = scene_compositor(scene)
    if tree is None:
        tree = bpy.data.node_groups.new("IsoSR Compositing", "CompositorNodeTree")
        set_scene_compositor(scene, tree)
    if not any(s.in_out == "OUTPUT" for s in tree.interface.items_tree):
        tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    if exr_path:
        src = tree.nodes.new("CompositorNodeImage")
        img = bpy.data.images.load(exr_path, check_existing=True)
        src.image = img
        frames = _numbered_frames(exr_path)
        if len(frames) > 1:   # the CLI's NNNN.exr files as an image sequence: scene frame N shows NNNN.exr
            img.source = "SEQUENCE"
            src.frame_start, src.frame_offset, src.frame_duration = 1, 0, frames[-1]
        normal, ao = src.outputs["ViewNormal"], src.outputs["Ambient Occlusion"]
    else:
        src = tree.nodes.new("CompositorNodeRLayers")
        src.scene = scene
        normal = src.outputs.get("ViewNormal") or src.outputs["Normal"]
        ao = src.outputs.get("AO") or src.outputs["Ambient Occlusion"]
    shading = tree.nodes.new("CompositorNodeGroup")
    shading.node_tree = build_shading_group(bpy)
    shading.location = (300, 0)
    tree.links.new(normal, shading.inputs["View Normal"])
    tree.links.new(ao, shading.inputs["AO"])
    tree.links.new(src.outputs["Alpha"], shading.inputs["Alpha"])
    tree.links.new(src.outputs["Depth"], shading.inputs["Depth"])
    color = src.outputs.get("DiffCol")   # a scene with surface colours: the group shades each pixel's colour
    if color is not None and (color.enabled if hasattr(color, "enabled") else True):
        tree.links.new(color, shading.inputs["Color"])
    out = next((n for n in tree.nodes if n.bl_idname == "NodeGroupOutput"), None) or tree.nodes.new("NodeGroupOutput")
    out.location = (600, 0)
    tree.links.new(shading.outputs["Image"], out.inputs[0])
    if passes_dir:
        fo = tree.nodes.new("CompositorNodeOutputFile")
        fo.location = (600, -250)
        fo.directory = passes_dir
        fo.file_name = "isosr_passes_"
        fo.format.media_type = "MULTI_LAYER_IMAGE"
        for name, typ, sock in (("Shaded", "RGBA", shading.outputs["Image"]), ("Depth", "FLOAT", src.outputs["Depth"]),
                                ("ViewNormal", "VECTOR", normal), ("AO", "FLOAT", ao),
                                ("Alpha", "FLOAT", src.outputs["Alpha"])):
            fo.file_output_items.new(typ, name)
            tree.links.new(sock, fo.inputs[name])
    return tree


class ISOSR_OT_setup_compositor(bpy.types.Operator):
    """Wire Render Layers -> IsoSR Shading -> compositor output, and a File Output node for the passes"""
    bl_idname = "isosr.setup_compositor"
    bl_label = "Set Up IsoSR Compositing"
    bl_options = {"REGISTER", "UNDO"}

    exr_path: bpy.props.StringProperty(name="EXR", subtype="FILE_PATH", default="",
                                       description="Re-shade an EXR (sequence) written by the CLI instead of "
                                                   "the render's passes")
    passes_dir: bpy.props.StringProperty(name="Passes Folder", subtype="DIR_PATH", default="")

    def execute(self, context):
        try:
            setup_compositor(context.scene, bpy.path.abspath(self.exr_path) or None,
                             bpy.path.abspath(self.passes_dir) or None)
        except (RuntimeError, KeyError) as exc:
            self.report({"ERROR"}, f"IsoSR: cannot set up the compositor: {exc}")
            return {"CANCELLED"}
        return {"FINISHED"}


def _menu(self, context):
    if _compositor_tree(context) is not None:
        self.layout.separator()
        self.layout.operator(ISOSR_OT_add_shading_node.bl_idname, icon="NODE_MATERIAL")


CLASSES = (ISOSR_OT_add_shading_node, ISOSR_OT_setup_compositor)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.NODE_MT_add.append(_menu)


def unregister():
    bpy.types.NODE_MT_add.remove(_menu)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


__all__ = ["GROUP_NAME", "build_shading_group", "scene_compositor", "set_scene_compositor", "setup_compositor",
           "register", "unregister"]
