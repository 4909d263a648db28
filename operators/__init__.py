"""Blender glue: settings, render engine, operators, panels, handlers. `register()`/`unregister()` of the whole
extension go through here (the package root's __init__ calls them)."""
from . import engine, handlers, ops, panels, properties, warmup

MODULES = (properties, engine, ops, panels)
CLASSES = properties.CLASSES + engine.CLASSES + ops.CLASSES + panels.CLASSES


def register():
    import bpy

    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register()
    engine.register()
    handlers.register()
    warmup.register()


def unregister():
    import bpy

    warmup.unregister()
    handlers.unregister()
    engine.unregister()
    properties.unregister()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
