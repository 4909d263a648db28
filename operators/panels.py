"""Panels: Properties > Render (when the engine is IsoSR) and Properties > Volume data."""
import bpy


def draw_volume(layout, vs):
    col = layout.column()
    col.prop(vs, "grid")
    row = col.row(align=True)
    row.prop(vs, "iso")
    row.operator("isosr.suggest_iso", text="", icon="AUTO")
    col.prop(vs, "inside")


def draw_settings(layout, s, render_buttons=True):
    col = layout.column()
    col.prop(s, "volume_object")
    if s.volume_object is not None:
        draw_volume(col, s.volume_object.data.isosr)
    col.separator()
    col.prop(s, "source")
    col.prop(s, "factor")
    col.prop(s, "model")
    if s.model.startswith("AO_"):
        sub = col.column()
        sub.active = s.ao
        sub.prop(s, "ao_rays")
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
        self.layout.use_property_split = True
        draw_settings(self.layout, context.scene.isosr)


class ISOSR_PT_render_shading(_RenderTab, bpy.types.Panel):
    bl_label = "Shading"
    bl_parent_id = "ISOSR_PT_render"

    def draw(self, context):
        self.layout.use_property_split = True
        draw_shading(self.layout, context.scene.isosr)


class ISOSR_PT_volume(bpy.types.Panel):
    """On the Volume data tab: this volume's isosurface settings, and IsoSR's when it is the one rendered."""
    bl_label = "IsoSR Isosurface"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "VOLUME"

    def draw(self, context):
        s = context.scene.isosr
        self.layout.use_property_split = True
        if s.volume_object != context.object:
            # this volume's own isosurface settings, and how to make it the one IsoSR renders
            draw_volume(self.layout, context.object.data.isosr)
            self.layout.label(text=f"IsoSR renders {s.volume_object.name if s.volume_object else 'no volume'}: "
                                   "pick this one in Render > IsoSR", icon="INFO")
            return
        draw_settings(self.layout, s)


CLASSES = (ISOSR_PT_render, ISOSR_PT_render_shading, ISOSR_PT_volume)
