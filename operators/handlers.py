"""Persistent handlers: a new render job re-reads the camera path; loading a file drops cached volumes."""
import bpy
from bpy.app.handlers import persistent

from . import bridge, engine


@persistent
def on_render_init(scene, *_):
    engine.mark_path_dirty()


@persistent
def on_load_post(*_):
    bridge.clear_caches()
    engine.mark_path_dirty()


HANDLERS = ((bpy.app.handlers.render_init, on_render_init), (bpy.app.handlers.load_post, on_load_post))


def register():
    for lst, fn in HANDLERS:
        if fn not in lst:
            lst.append(fn)


def unregister():
    for lst, fn in HANDLERS:
        while fn in lst:
            lst.remove(fn)
