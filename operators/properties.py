"""IsoSR's settings: the scene's (`scene.isosr`), each volume's (`volume.isosr`: grid, isosurfaces, colour field)
and each object's cut-away flag (`object.isosr_cutaway`). Output size, frame range, camera, lights and world
are the scene's own."""
import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                       IntProperty, PointerProperty, StringProperty)

from ..isosr_addon.scene import COLOR_MAPS
from ..isosr_addon.shading import DEFAULT_BACKGROUND, Shading
from .bridge import DEFAULT_UPSCALER

_S = Shading()   # the shading defaults, defined once in the core


def _is_volume(self, obj):
    return obj.type == "VOLUME"


class IsoSRSurface(bpy.types.PropertyGroup):
    """One isosurface of a volume's grid (`volume.isosr.surfaces`)."""
    iso: FloatProperty(name="Isovalue", default=0.5, precision=4,
                       description="Isovalue in the grid's own units (Suggest picks one from the histogram)")
    color: FloatVectorProperty(name="Color", subtype="COLOR", size=3, min=0, max=1, default=_S.color)
    use_material: BoolProperty(name="Material Color", default=False,
                               description="Take the colour from the object's material (Base Color) instead")
    show: BoolProperty(name="Show", default=True, description="Render this isosurface")


def _first_iso(self):
    return self.surfaces[0].iso if len(self.surfaces) else 0.0


def _set_first_iso(self, value):
    if not len(self.surfaces):
        self.surfaces.add()
    self.surfaces[0].iso = value


class IsoSRVolumeSettings(bpy.types.PropertyGroup):
    """What belongs to the volume itself (`volume.isosr` on the Volume data): which grid, its isosurfaces and
    what colours them."""
    grid: StringProperty(name="Grid", default="", description="Grid name (empty: the first float grid)")
    surfaces: CollectionProperty(type=IsoSRSurface, name="Isosurfaces")
    active_surface: IntProperty(name="Active Isosurface", default=0, min=0)
    iso: FloatProperty(name="Isovalue", precision=4, get=_first_iso, set=_set_first_iso,
                       description="The first isosurface's isovalue (setting it adds one when there is none)")
    inside: EnumProperty(name="Inside", default="AUTO", items=[
        ("AUTO", "Auto", "Fog volumes: value >= iso; level sets: value <= iso"),
        ("ABOVE", "Above", "Inside is value >= iso"),
        ("BELOW", "Below", "Inside is value <= iso")])
    color_grid: StringProperty(name="Color Grid", default="",
                               description="Colour the surfaces by this grid of the same file (empty: their colours)")
    color_map: EnumProperty(name="Color Map", default="viridis",
                            items=[(m, m.title(), f"The {m} colour map") for m in COLOR_MAPS])
    color_auto_range: BoolProperty(name="Auto Range", default=True,
                                   description="Map the colour grid's whole value range onto the colour map")
    color_min: FloatProperty(name="Min", default=0.0, description="Value at the colour map's start")
    color_max: FloatProperty(name="Max", default=1.0, description="Value at the colour map's end")


class IsoSRSettings(bpy.types.PropertyGroup):
    """How the scene renders (`scene.isosr`); grid and isovalue are the chosen volume's (`volume.isosr`)."""
    volume_object: PointerProperty(name="Only", type=bpy.types.Object, poll=_is_volume,
                                   description="Render only this Volume object (empty: every Volume object "
                                               "visible to render)")
    use_scene_lights: BoolProperty(name="Scene Lights", default=True,
                                   description="Shade with the scene's lights (Sun, Point, Spot, Area as point); "
                                               "off, or without lights: one light in camera space")
    source: EnumProperty(name="G-buffer", default="RAYCAST", items=[
        ("RAYCAST", "IsoSR ray-caster", "Ray-cast the grid directly (fast, exact isosurface)"),
        ("CYCLES", "Cycles", "Render a Volume to Mesh isosurface with Cycles at low resolution")])
    factor: EnumProperty(name="Factor", default="4", items=[("4", "4x", "Render at 1/4 size and upscale 4x")])
    # numbered as files store them: 2 was the Quality network, no longer shipped (bridge.DROPPED_UPSCALERS)
    model: EnumProperty(name="Upscaler", default=DEFAULT_UPSCALER, items=[
        ("FAST", "Fast", "Fast network (CPU friendly)", 0),
        ("FAST_INT8", "Fast (8-bit)", "The fast network quantized to 8-bit integers: faster inference on CPUs, "
                                     "colour within a tenth of a dB of Fast (models/README.md)", 1),
        ("BILINEAR", "Bilinear", "No network: bilinear upscaling, AO ray-cast at low resolution", 3),
        ("BILINEAR_ACCUMULATED", "Bilinear, Accumulated",
         "No network: bilinear upscaling given what the networks get, the jittered ray-cast's exact hits kept over "
         "frames where they land, edges cast again, AO accumulated and filtered (measured level with the "
         "networks, in less time)", 5),
        ("AO_BILATERAL", "Full-res Geometry, AO Upscaled",
         "Geometry ray-cast at full size (exact); only AO sampled at 1/4 size, jittered, accumulated over "
         "frames and upscaled by a joint bilateral filter", 4)])
    ao_rays: IntProperty(name="AO Rays", default=16, min=1, max=256,
                         description="Full-res geometry and accumulated modes: AO rays per sample (one sample "
                                     "per 4x4 pixels); network upscalers with Ray-cast AO: per low-res pixel")
    ray_cast_ao: BoolProperty(name="Ray-cast AO", default=True,
                              description="Network upscalers: AO ray-cast (AO Rays per low-res pixel, at a "
                                          "jittered full-res pixel each frame), accumulated over frames and "
                                          "filtered on the network's geometry (measured); off: inferred by the "
                                          "network from the geometry (faster, far less accurate)")
    accumulate_geometry: BoolProperty(name="Accumulate Geometry", default=True,
                                      description="Network upscalers: the exact hits of the jittered ray-cast "
                                                  "(one full-res pixel per 4x4 block a frame), kept over frames, "
                                                  "replace the network's normals, depth and coverage where they "
                                                  "land; off: the network's geometry as it is (faster)")
    edge_ssaa: IntProperty(name="Edge Supersampling", default=2, min=0, max=4,
                           description="Full-res geometry and accumulated modes, and network upscalers with "
                                       "Accumulate Geometry (after it): k x k full-res samples at silhouettes, "
                                       "depth steps and creases, where one sample per pixel aliases (0: off)")
    accumulate: IntProperty(name="Accumulate", default=1, min=1, max=64,
                            description="Full-res geometry and accumulated modes, and network upscalers with "
                                        "Ray-cast AO or Accumulate Geometry: jittered sub-frames per frame (16 "
                                        "sample every pixel of a still; with both, such a frame renders as "
                                        "Full-res Geometry, AO Upscaled, as the upscaler's output would weigh "
                                        "nothing)")
    ao: BoolProperty(name="Ambient Occlusion", default=True)
    ao_strength: FloatProperty(name="AO Strength", default=_S.ao_strength, min=0.0, max=1.0)
    temporal: BoolProperty(name="Temporal", default=True,
                           description="Feed the previous frame back (warped) for stable, detailed animation")
    warmup: IntProperty(name="Warm-up Frames", default=4, min=0, max=64,
                        description="Frames re-rendered before a render that starts mid-sequence (a farm chunk "
                                    "rendered with -s/-e, a frame rendered alone)")
    restart_every: IntProperty(name="Restart Every", default=0, min=0, max=100000,
                               description="Restart the temporal recurrence every N frames of the animation (0: "
                                           "never). Farm chunks that start on a restart then equal a render of "
                                           "the whole animation exactly, at the cost of a cold frame every N")
    # The animation's frame range as the file was last saved (handlers.on_save_pre): `blender -b -s S -e E -a`
    # changes the scene's range, and the recurrence's warm-up and depth range must still see the whole path.
    path_start: IntProperty(name="Path Start", default=1, options={"HIDDEN"})
    path_end: IntProperty(name="Path End", default=0, options={"HIDDEN"})
    # the version of the defaults the file was saved under (bridge.SETTINGS_VERSION; 0: before it was stamped)
    settings_version: IntProperty(name="Settings Version", default=0, options={"HIDDEN"})
    color: FloatVectorProperty(name="Color", subtype="COLOR", size=3, min=0, max=1, default=_S.color)
    light: FloatVectorProperty(name="Light", subtype="DIRECTION", size=3, default=_S.light_dir,
                               description="Light direction in camera space (0, 0, 1: a headlight)")
    ambient: FloatProperty(name="Ambient", default=_S.ambient, min=0.0, max=1.0)
    diffuse: FloatProperty(name="Diffuse", default=_S.diffuse, min=0.0, max=1.0)
    specular: FloatProperty(name="Specular", default=_S.specular, min=0.0, max=1.0)
    shininess: FloatProperty(name="Shininess", default=_S.shininess, min=1.0, max=512.0)
    background: FloatVectorProperty(name="Background", subtype="COLOR", size=3, min=0, max=1,
                                    default=DEFAULT_BACKGROUND,
                                    description="Used when Film > Transparent is off and the scene has no World "
                                                "(else the World's colour)")
    output_dir: StringProperty(name="Output", subtype="DIR_PATH", default="//isosr/",
                               description="Folder for the Render Animation button's frames (EXR + PNG)")


CLASSES = (IsoSRSurface, IsoSRVolumeSettings, IsoSRSettings)


def register():
    bpy.types.Volume.isosr = PointerProperty(type=IsoSRVolumeSettings)
    bpy.types.Scene.isosr = PointerProperty(type=IsoSRSettings)
    bpy.types.Object.isosr_cutaway = BoolProperty(
        name="IsoSR Cut-away", default=False,
        description="Cut this object's region out of IsoSR's isosurfaces: an Empty with Cube display cuts its "
                    "box, any other object the half-space its local +Z points to")


def unregister():
    del bpy.types.Object.isosr_cutaway
    del bpy.types.Scene.isosr
    del bpy.types.Volume.isosr
