"""IsoSR operators: Suggest isovalue, Render Frame / Render Animation to the output folder (modal with progress
and ESC in the UI, synchronous in background mode), and compositor set-up."""
import os
import traceback

import bpy

from ..isosr_addon.errors import IsoSRError
from . import bridge, warmup


def _report_errors(op, fn):
    """Run fn(); IsoSRError and anything unexpected become an operator report, never a traceback."""
    try:
        return fn()
    except IsoSRError as exc:
        op.report({"ERROR"}, f"IsoSR: {exc}")
    except Exception as exc:  # noqa: BLE001
        traceback.print_exc()
        op.report({"ERROR"}, f"IsoSR: {type(exc).__name__}: {exc} (details in the console)")
    return {"CANCELLED"}


def _volume_object(context):
    """The Volume object an isosurface operator acts on: the active object if it is one, else IsoSR's Only."""
    obj = context.object
    if obj is not None and obj.type == "VOLUME":
        return obj
    if context.scene.isosr.volume_object is not None:
        return context.scene.isosr.volume_object
    raise IsoSRError("select a Volume object first")


class ISOSR_OT_surface_add(bpy.types.Operator):
    """Add an isosurface to the volume (the first one at the suggested isovalue, others copy the active one)"""
    bl_idname = "isosr.surface_add"
    bl_label = "Add Isosurface"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        def run():
            vs = _volume_object(context).data.isosr
            first = not len(vs.surfaces)
            new = vs.surfaces.add()
            if not first:
                old = vs.surfaces[min(vs.active_surface, len(vs.surfaces) - 2)]
                new.iso, new.color, new.use_material = old.iso, old.color, old.use_material
            vs.active_surface = len(vs.surfaces) - 1
            return bpy.ops.isosr.suggest_iso() if first else {"FINISHED"}
        return _report_errors(self, run)


class ISOSR_OT_surface_remove(bpy.types.Operator):
    """Remove the active isosurface"""
    bl_idname = "isosr.surface_remove"
    bl_label = "Remove Isosurface"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        def run():
            vs = _volume_object(context).data.isosr
            if len(vs.surfaces):
                vs.surfaces.remove(min(vs.active_surface, len(vs.surfaces) - 1))
                vs.active_surface = max(0, min(vs.active_surface, len(vs.surfaces) - 1))
            return {"FINISHED"}
        return _report_errors(self, run)


class ISOSR_OT_suggest_iso(bpy.types.Operator):
    """Set the active isosurface's isovalue from the grid's histogram (Otsu threshold of the non-background voxels;
    0 for a level set)"""
    bl_idname = "isosr.suggest_iso"
    bl_label = "Suggest Isovalue"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        def run():
            from ..isosr_addon.volume import suggest_isovalue

            obj = _volume_object(context)
            vs = obj.data.isosr
            path, grid = bridge.volume_file(obj)
            vol = bridge.load_volume_cached(path, grid, vs.inside)
            iso = suggest_isovalue(vol)
            if not len(vs.surfaces):
                vs.surfaces.add()
            vs.active_surface = min(vs.active_surface, len(vs.surfaces) - 1)
            vs.surfaces[vs.active_surface].iso = iso
            if not vs.grid:
                vs.grid = vol.grid_name
            self.report({"INFO"}, f"IsoSR: isovalue {iso:.6g} (grid {vol.grid_name!r})")
            return {"FINISHED"}
        return _report_errors(self, run)


class _RenderToFolder:
    """Shared by Render Frame and Render Animation: frames through the pipeline into the output folder."""

    bl_options = {"REGISTER"}
    _timer = None

    def frames(self, scene):
        raise NotImplementedError

    def _prepare(self, context):
        from ..isosr_addon.batch import is_done

        scene = context.scene
        self._frame0 = scene.frame_current
        if scene.isosr.output_dir.startswith("//") and not bpy.data.filepath:
            raise IsoSRError(f"the output folder {scene.isosr.output_dir!r} is relative to the .blend file, which is "
                             f"not saved yet: save the file first or pick an absolute folder in Render > IsoSR")
        self.out = bpy.path.abspath(scene.isosr.output_dir)
        asked = list(self.frames(scene))
        # Output > Overwrite off (Blender's own rule for animations): frames already whole in the folder are kept
        self.todo = asked if scene.render.use_overwrite else [f for f in asked if not is_done(self.out, f)]
        self.kept = len(asked) - len(self.todo)
        # Output > Color Depth: Float (Full) writes every pass 32-bit, else the colour-like ones are half
        self.precision = "full" if scene.render.image_settings.color_depth == "32" else "half"
        self.codec = bridge.exr_codec(scene.render.image_settings)
        start, end = bridge.path_range(scene)
        path_frames = list(range(start, end + 1))
        if not all(f in path_frames for f in self.todo):
            path_frames = self.todo or asked
        self.job = bridge.new_job(scene, bridge.path_cameras(scene, path_frames, scene.frame_set), path_frames[0])
        for note in self.job.notes:
            self.report({"INFO"}, f"IsoSR: {note}")
        os.makedirs(self.out, exist_ok=True)
        self.done = 0

    def _render_one(self):
        from ..isosr_addon.batch import write_whole_frame

        f = self.todo[self.done]
        scene = bpy.context.scene
        if scene.frame_current != f:   # this frame's VDB files, cut-aways and lights
            scene.frame_set(f)
            bridge.refresh_job(self.job, scene, bpy.context.evaluated_depsgraph_get())
        write_whole_frame(self.job.render(f), self.out, f, precision=self.precision, codec=self.codec)
        self.done += 1

    def _close(self, context):
        """After the last frame or a cancel: temporary files gone, the frame the user was on restored."""
        self.job.renderer.close()
        bridge.remove_temporary_files()
        if context.scene.frame_current != self._frame0:
            context.scene.frame_set(self._frame0)

    def execute(self, context):
        def run():
            self._prepare(context)
            wm = context.window_manager
            wm.progress_begin(0, len(self.todo))
            try:
                while self.done < len(self.todo):
                    self._render_one()
                    wm.progress_update(self.done)
            finally:
                wm.progress_end()
                self._close(context)
            kept = f"; {self.kept} already there kept (Output > Overwrite is off)" if self.kept else ""
            self.report({"INFO"}, f"IsoSR: {self.done} frame(s) written to {self.out}{kept}")
            return {"FINISHED"}
        return _report_errors(self, run)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)

        def start():
            self._prepare(context)
            wm = context.window_manager
            wm.progress_begin(0, len(self.todo))
            self._timer = wm.event_timer_add(0.01, window=context.window)
            wm.modal_handler_add(self)
            first = f", {warmup.COMPILING} first" if warmup.running() else "" if bridge.kernels_compiled() else \
                ", compiling the ray-caster first (once after installing, a few minutes)"
            context.workspace.status_text_set(f"IsoSR: rendering{first} (Esc cancels; finished frames are kept)")
            return {"RUNNING_MODAL"}
        return _report_errors(self, start)

    def _finish(self, context, cancelled):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        self._close(context)
        wm.progress_end()
        context.workspace.status_text_set(None)
        verb = "cancelled after" if cancelled else "wrote"
        self.report({"WARNING" if cancelled else "INFO"}, f"IsoSR: {verb} {self.done} frame(s) in {self.out}")
        return {"CANCELLED" if cancelled else "FINISHED"}

    def modal(self, context, event):
        if event.type == "ESC":
            return self._finish(context, True)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if self.done >= len(self.todo):   # every frame was already there
            return self._finish(context, False)
        if warmup.running():   # rendering now would block the UI on numba's compiler lock
            return {"RUNNING_MODAL"}
        try:
            self._render_one()
        except Exception as exc:  # noqa: BLE001
            if not isinstance(exc, IsoSRError):
                traceback.print_exc()
            self.report({"ERROR"}, f"IsoSR: {exc}")
            return self._finish(context, True)
        context.window_manager.progress_update(self.done)
        return self._finish(context, False) if self.done == len(self.todo) else {"RUNNING_MODAL"}


class ISOSR_OT_render_frame(_RenderToFolder, bpy.types.Operator):
    """Render the current frame through IsoSR into the output folder (EXR passes + PNG)"""
    bl_idname = "isosr.render_frame"
    bl_label = "Render Frame"

    def frames(self, scene):
        return [scene.frame_current]


class ISOSR_OT_render_animation(_RenderToFolder, bpy.types.Operator):
    """Render the scene's frame range through IsoSR into the output folder (EXR passes + PNG)"""
    bl_idname = "isosr.render_animation"
    bl_label = "Render Animation"

    def frames(self, scene):
        return range(scene.frame_start, scene.frame_end + 1, scene.frame_step)


CLASSES = (ISOSR_OT_surface_add, ISOSR_OT_surface_remove, ISOSR_OT_suggest_iso, ISOSR_OT_render_frame,
           ISOSR_OT_render_animation)
