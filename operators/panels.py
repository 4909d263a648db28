"""Panels: Properties > Render (when the engine is IsoSR) and Properties > Volume data."""
import bpy

from . import bridge, warmup


class ISOSR_UL_surfaces(bpy.types.UIList):
    """One row per isosurface: shown, isovalue, colour."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.prop(item, "show", text="", icon="HIDE_OFF" if item.show else "HIDE_ON", emboss=False)
        row.prop(item, "iso", text="", emboss=False)
        if item.use_material:
            row.label(text="", icon="MATERIAL")
        else:
            row.prop(item, "color", text="")


def draw_volume(layout, vs):
    """A volume's grid, isosurfaces (list with add / remove / suggest) and colour field."""
    col = layout.column()
    col.prop(vs, "grid")
    col.prop(vs, "inside")
    row = col.row()
    row.template_list("ISOSR_UL_surfaces", "", vs, "surfaces", vs, "active_surface", rows=3)
    side = row.column(align=True)
    side.operator("isosr.surface_add", text="", icon="ADD")
    side.operator("isosr.surface_remove", text="", icon="REMOVE")
    side.operator("isosr.suggest_iso", text="", icon="AUTO")
    if not len(vs.surfaces):
        col.label(text="None set: renders the suggested isovalue", icon="INFO")
    elif vs.active_surface < len(vs.surfaces):
        act = vs.surfaces[vs.active_surface]
        col.prop(act, "iso")
        col.prop(act, "use_material")
        sub = col.column()
        sub.active = not act.use_material and not vs.color_grid
        sub.prop(act, "color")
    col.separator()
    col.prop(vs, "color_grid")
    sub = col.column()
    sub.active = bool(vs.color_grid)
    sub.prop(vs, "color_map")
    sub.prop(vs, "color_auto_range")
    rng = sub.row(align=True)
    rng.active = not vs.color_auto_range
    rng.prop(vs, "color_min")
    rng.prop(vs, "color_max")


def draw_settings(layout, s, render_buttons=True):
    col = layout.column()
    col.prop(s, "volume_object")
    if s.volume_object is not None:
        draw_volume(col, s.volume_object.data.isosr)
    col.prop(s, "use_scene_lights")
    col.separator()
    full_res = bridge.full_res_geometry(s.model)
    sub = col.column()
    sub.active = not full_res
    sub.prop(s, "source")
    col.prop(s, "factor")
    col.prop(s, "model")
    if full_res or bridge.accumulated_classical(s.model):
        sub = col.column()
        sub.active = s.ao
        sub.prop(s, "ao_rays")
        sub.prop(s, "accumulate")
        col.prop(s, "edge_ssaa")
    elif bridge.runs_geometry_network(s.model):
        sub = col.column()
        sub.active = s.ao
        sub.prop(s, "ray_cast_ao")
        row = sub.row()
        row.active = s.ao and s.ray_cast_ao
        row.prop(s, "ao_rays")
        col.prop(s, "accumulate_geometry")
        row = col.row()
        row.active = s.accumulate_geometry
        row.prop(s, "edge_ssaa")
        sub = col.column()
        sub.active = bridge.accumulates(s)
        sub.prop(s, "accumulate")
    col.prop(s, "ao")
    sub = col.column()
    sub.active = s.ao
    sub.prop(s, "ao_strength")
    col.prop(s, "temporal")
    sub = col.column()
    sub.active = s.temporal
    sub.prop(s, "warmup")
    sub.prop(s, "restart_every")
    col.separator()
    col.prop(s, "output_dir")
    if render_buttons:
        row = col.row(align=True)
        row.operator("isosr.render_frame", icon="RENDER_STILL")
        row.operator("isosr.render_animation", icon="RENDER_ANIMATION")


def draw_shading(layout, s):
    col = layout.column()
    for p in ("color", "light", "ambient", "diffuse", "specular", "shininess", "background"):
        col.prop(s, p)


class _RenderTab:
    """Properties > Render, shown while the render engine is IsoSR."""
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    COMPAT_ENGINES = {"ISOSR"}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES


class ISOSR_PT_render(_RenderTab, bpy.types.Panel):
    bl_label = "IsoSR"

    def draw(self, context):
        line = warmup.status_line()
        if line:
            self.layout.label(text=line, icon="TIME" if warmup.running() else "ERROR")
        self.layout.use_property_split = True
        draw_settings(self.layout, context.scene.isosr)


class ISOSR_PT_render_shading(_RenderTab, bpy.types.Panel):
    bl_label = "Shading"
    bl_parent_id = "ISOSR_PT_render"

    def draw(self, context):
        self.layout.use_property_split = True
        draw_shading(self.layout, context.scene.isosr)


class ISOSR_PT_volume(bpy.types.Panel):
    """On the Volume data tab: this volume's isosurfaces; every visible volume renders unless Only is set."""
    bl_label = "IsoSR Isosurfaces"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "VOLUME"

    def draw(self, context):
        s = context.scene.isosr
        self.layout.use_property_split = True
        draw_volume(self.layout, context.object.data.isosr)
        if s.volume_object is not None and s.volume_object != context.object:
            self.layout.label(text=f"IsoSR renders only {s.volume_object.name} (Render > IsoSR > Only)", icon="INFO")


class ISOSR_PT_object(bpy.types.Panel):
    """On the Object tab of Empties and meshes: whether the object cuts IsoSR's isosurfaces."""
    bl_label = "IsoSR Cut-away"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type in ("EMPTY", "MESH")

    def draw_header(self, context):
        self.layout.prop(context.object, "isosr_cutaway", text="")

    def draw(self, context):
        obj = context.object
        box = obj.type == "EMPTY" and obj.empty_display_type == "CUBE"
        self.layout.active = obj.isosr_cutaway
        self.layout.label(text="Cuts away its cube" if box else "Cuts away the side its local +Z points to",
                          icon="MOD_BOOLEAN")


CLASSES = (ISOSR_UL_surfaces, ISOSR_PT_render, ISOSR_PT_render_shading, ISOSR_PT_volume, ISOSR_PT_object)
