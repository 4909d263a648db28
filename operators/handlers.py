"""Persistent handlers: a new render job re-reads the camera path; loading a file drops cached volumes and keeps
the defaults an older file was made with; saving records the animation's frame range and the defaults' version."""
import bpy
from bpy.app.handlers import persistent

from . import bridge, engine


def _ours(scene) -> bool:
    """The Cycles route's own nested renders fire these handlers too: they must not react to them."""
    from ..isosr_addon.cycles_ref import SCENE

    return scene is not None and scene.name.startswith(SCENE)


@persistent
def on_render_init(scene, *_):
    if not _ours(scene):
        engine.mark_path_dirty()


@persistent
def on_render_end(scene, *_):
    """After a render job (complete or cancelled): drop the Cycles route's temporary scene, keep the state."""
    if not _ours(scene):
        bridge.close_temporary()


@persistent
def on_load_post(*_):
    bridge.clear_caches()
    engine.mark_path_dirty()
    for scene in bpy.data.scenes:
        if hasattr(scene, "isosr") and not _ours(scene):
            kept = bridge.keep_old_defaults(scene)
            if kept:
                print(f"IsoSR: scene {scene.name!r} was saved by an older IsoSR and keeps its defaults of then: "
                      f"{', '.join(kept)}")


@persistent
def on_save_pre(*_):
    """Remember each scene's frame range in the file, so chunked farm renders (-s/-e) see the whole animation,
    and the version of the defaults it was made with."""
    for scene in bpy.data.scenes:
        if hasattr(scene, "isosr") and not _ours(scene):
            scene.isosr.path_start, scene.isosr.path_end = scene.frame_start, scene.frame_end
            scene.isosr.settings_version = bridge.SETTINGS_VERSION


HANDLERS = ((bpy.app.handlers.render_init, on_render_init), (bpy.app.handlers.render_complete, on_render_end),
            (bpy.app.handlers.render_cancel, on_render_end), (bpy.app.handlers.load_post, on_load_post),
            (bpy.app.handlers.save_pre, on_save_pre))


def register():
    for lst, fn in HANDLERS:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in HANDLERS:
        while fn in lst:
            lst.remove(fn)
