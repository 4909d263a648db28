"""IsoSR Blender extension entry point: one register/unregister for the operators, engine and node groups."""


def register():
    from . import nodes, operators

    operators.register()
    nodes.register()


def unregister():
    from . import nodes, operators

    nodes.unregister()
    operators.unregister()
