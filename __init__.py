"""IsoSR Blender extension entry point: register/unregister (minimal until the extension issue lands)."""


def register():
    from .operators import CLASSES
    import bpy

    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    from .operators import CLASSES
    import bpy

    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
