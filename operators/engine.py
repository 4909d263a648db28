"""The "IsoSR" render engine: F12, Render Animation and `blender -b scene.blend -a` render through the pipeline.

What is rendered is the scene: every Volume object visible to render (or IsoSR's Only object), each volume's
isosurfaces, the objects marked as cut-aways, the scene's lights and World (bridge.py). Combined is the shaded
frame (premultiplied over a transparent film, or over the World's colour); Depth, Normal (world), AO, DiffCol,
IndexOB, ViewNormal, Coverage and Mask are registered passes, so Render Layers, File Output and multilayer EXR
output see them like Cycles' (Depth, Normal, AO, Diffuse Color and Object Index follow the view layer's toggles). The recurrent state
lives in the cached job (bridge.py): frames rendered in order continue it, others warm up first. The camera path
is the whole animation as the file was saved (bridge.path_range), so a farm chunk (`blender -b -s S -e E -a`)
warms up from S - warm-up and normalizes depth like a render of every frame.
"""
import os
import traceback

import bpy
import numpy as np

from ..isosr_addon.errors import IsoSRError
from ..isosr_addon.passes import mask_from_coverage
from . import bridge, warmup

# (name, channels, channel ids, type) as RenderEngine.register_pass takes them
EXTRA_PASSES = (("ViewNormal", 3, "XYZ", "VECTOR"), ("Coverage", 1, "X", "VALUE"), ("Mask", 1, "X", "VALUE"))
_PATH = {"dirty": True, "cameras": None, "range": None}
# bridge.RenderJob.render_ahead during `-a` in background; ISOSR_RENDER_AHEAD=0 turns it off (the bench's baseline)
RENDER_AHEAD = os.environ.get("ISOSR_RENDER_AHEAD", "1") != "0"


def mark_path_dirty():
    _PATH["dirty"] = True


class IsoSREngine(bpy.types.RenderEngine):
    bl_idname = "ISOSR"
    bl_label = "IsoSR"
    bl_use_postprocess = True
    bl_use_preview = False

    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        if renderlayer.use_pass_z:
            self.register_pass(scene, renderlayer, "Depth", 1, "Z", "VALUE")
        if renderlayer.use_pass_normal:
            self.register_pass(scene, renderlayer, "Normal", 3, "XYZ", "VECTOR")
        if renderlayer.use_pass_ambient_occlusion:
            self.register_pass(scene, renderlayer, "AO", 3, "RGB", "COLOR")
        if renderlayer.use_pass_diffuse_color:
            self.register_pass(scene, renderlayer, "DiffCol", 3, "RGB", "COLOR")
        if renderlayer.use_pass_object_index:
            self.register_pass(scene, renderlayer, "IndexOB", 1, "X", "VALUE")
        for p in EXTRA_PASSES:
            self.register_pass(scene, renderlayer, *p)

    # --- Rendered viewport shading (isosr_addon/preview.py makes the image; drawing needs the UI's GPU) ----------
    def view_update(self, context, depsgraph):
        """The scene changed: the next draw rebuilds the preview when its surfaces or settings differ."""
        self.tag_redraw()

    def view_draw(self, context, depsgraph):
        scene = depsgraph.scene
        try:
            preview = bridge.viewport_preview(scene, depsgraph)
            image = preview.image(bridge.viewport_camera(context))
        except IsoSRError as exc:
            self.status(str(exc))
            return
        except Exception as exc:  # noqa: BLE001 - the viewport must keep drawing, not raise every redraw
            traceback.print_exc()
            self.status(f"viewport failed ({type(exc).__name__}: {exc}); details in the console")
            return
        draw_image(self, scene, image)
        self.status("refined" if preview.refined else "refining (jittered AO accumulating)")
        if not preview.refined:   # at rest: one more jittered AO sub-frame per redraw until converged
            self.tag_redraw()

    def _path_cameras(self, scene, depsgraph):
        """Cameras of every frame of the animation (bridge.path_range; evaluated with frame_set, as for motion
        blur) and the first one's frame number."""
        start, end = bridge.path_range(scene)
        rng = (start, end, scene.frame_step)
        if not _PATH["dirty"] and _PATH["range"] == rng and _PATH["cameras"] is not None:
            return _PATH["cameras"], start
        # RenderEngine.frame_set re-evaluates `depsgraph`; the original objects keep their state
        cams = bridge.path_cameras(scene, range(start, end + 1), self.frame_set,
                                   lambda: scene.camera.evaluated_get(depsgraph))
        _PATH.update(dirty=False, cameras=cams, range=rng)
        return cams, start

    def status(self, info: str) -> None:
        """The status bar's IsoSR line (one place, so a script can follow what a render said)."""
        self.update_stats("IsoSR", info)

    def render(self, depsgraph):
        scene = depsgraph.scene
        try:
            self._render(scene, depsgraph)
        except IsoSRError as exc:
            self.report({"ERROR"}, f"IsoSR: {exc}")
        except Exception as exc:  # noqa: BLE001 - a render must end with a report, not a traceback
            traceback.print_exc()   # for bug reports, in the console only
            self.report({"ERROR"}, f"IsoSR: render failed ({type(exc).__name__}: {exc}); details in the console")

    def _render(self, scene, depsgraph):
        if scene.camera is None:
            raise IsoSRError("the scene has no camera: add one and make it the scene camera")
        frame = scene.frame_current
        start, end = bridge.path_range(scene)
        in_path = start <= frame <= end
        if in_path:
            cameras, first = self._path_cameras(scene, depsgraph)
            job = bridge.job_for(scene, cameras, depsgraph, first)
            index_frame = frame
        else:   # a still outside the range: a path of one camera
            cameras = [bridge.camera_from_object(scene.camera, scene)]
            job = bridge.job_for(scene, cameras, depsgraph, frame)
            index_frame = frame
        for note in job.notes:   # once per job: e.g. a volume rendered at its suggested isovalue
            self.report({"INFO"}, f"IsoSR: {note}")
        job.notes.clear()
        if self.test_break():
            return
        # the kernels are compiling in the background: this render needs them (a scene of several surfaces or
        # volumes needs the second phase's version too)
        several = job.renderer.scene.is_multi
        if warmup.running() or (several and warmup.busy()):
            self.status(warmup.COMPILING)
            if not warmup.wait(self.test_break, everything=several):
                return
        if not bridge.kernels_compiled():
            self.status("compiling the ray-caster (once after installing, a few minutes)")
        else:
            self.status(f"frame {frame}")
        out = job.take_ahead(index_frame) if in_path else None
        if out is None:
            out = job.render(index_frame)
        self.update_progress(0.9)
        g = out.gbuffer
        H, W = g.coverage.shape
        res = self.begin_result(0, 0, W, H)
        layer = res.layers[0]
        for name, a in blender_passes(out, job, wanted_passes(scene)).items():
            p = layer.passes.find_by_name(name, "")
            if p is not None:
                p.rect.foreach_set(a)
        nxt = frame + scene.frame_step
        # `-a` in background: the next frame computes while Blender writes this one (not the Cycles route, which
        # drives bpy itself; not past the range or the path)
        if RENDER_AHEAD and in_path and self.is_animation and bpy.app.background and nxt <= min(scene.frame_end, end) \
                and job.renderer.settings.source != "cycles":
            job.render_ahead(nxt)
        self.end_result(res)
        self.update_progress(1.0)


def wanted_passes(scene) -> set:
    """The passes the first view layer's toggles ask for, besides those always written."""
    vl = scene.view_layers[0] if len(scene.view_layers) else None
    toggles = (("Depth", "use_pass_z"), ("Normal", "use_pass_normal"), ("AO", "use_pass_ambient_occlusion"),
               ("DiffCol", "use_pass_diffuse_color"), ("IndexOB", "use_pass_object_index"))
    return {"Combined", "ViewNormal", "Coverage", "Mask"} | {n for n, t in toggles if vl is None or getattr(vl, t)}


def blender_passes(out, job, wanted: set) -> dict:
    """Frame `out`'s passes in `wanted` as RenderPass.rect takes them: flat float32, rows bottom first."""
    g = out.gbuffer
    hit = g.coverage > 0
    arrays = {"Combined": lambda: out.combined, "Depth": lambda: g.depth, "Normal": lambda: g.normal,
              "AO": lambda: None if g.ao is None else np.repeat(g.ao[..., None], 3, -1),
              # a scene without colours: its one colour where covered, its surface's index
              "DiffCol": lambda: g.diffuse_color if g.diffuse_color is not None else
              hit[..., None] * np.asarray(job.renderer.settings.shading.color, np.float32),
              "IndexOB": lambda: g.object_index if g.object_index is not None else
              hit * np.float32(job.renderer.scene.surfaces[0].index),
              "ViewNormal": lambda: g.view_normal, "Coverage": lambda: g.coverage,
              "Mask": lambda: mask_from_coverage(g.coverage)}
    flat = {}
    for name, make in arrays.items():
        a = make() if name in wanted else None
        if a is not None:
            flat[name] = np.ascontiguousarray(np.flipud(np.asarray(a, np.float32))).reshape(-1)
    return flat


def draw_image(engine, scene, rgba: np.ndarray) -> None:
    """Draw a premultiplied linear RGBA image over the viewport region through Blender's display transform
    (the custom-engine template's way; needs a GPU context, so it cannot run in background mode)."""
    import array

    import gpu
    from gpu_extras.presets import draw_texture_2d

    h, w = rgba.shape[:2]
    pixels = array.array("f")
    pixels.frombytes(np.ascontiguousarray(np.flipud(rgba), np.float32).tobytes())   # GL rows: bottom first
    texture = gpu.types.GPUTexture((w, h), format="RGBA16F", data=gpu.types.Buffer("FLOAT", w * h * 4, pixels))
    gpu.state.blend_set("ALPHA_PREMULT")
    engine.bind_display_space_shader(scene)
    draw_texture_2d(texture, (0, 0), w, h)
    engine.unbind_display_space_shader()
    gpu.state.blend_set("NONE")


def engine_panels():
    """Built-in panels that also make sense for IsoSR (output, format, frame range, passes)."""
    names = ("RENDER_PT_format", "RENDER_PT_frame_range", "RENDER_PT_output", "RENDER_PT_color_management",
             "VIEWLAYER_PT_layer_passes", "VIEWLAYER_PT_layer_passes_data", "RENDER_PT_post_processing",
             "DATA_PT_camera", "DATA_PT_lens", "DATA_PT_camera_display")
    return [getattr(bpy.types, n) for n in names if hasattr(bpy.types, n)]


CLASSES = (IsoSREngine,)


def register():
    for p in engine_panels():
        p.COMPAT_ENGINES.add("ISOSR")


def unregister():
    for p in engine_panels():
        p.COMPAT_ENGINES.discard("ISOSR")
