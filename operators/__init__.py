"""Blender operators, properties, panels, render engine and handlers (the Blender-extension issue fills this in).

Kept empty of registrations for now: the core engine in `isosr_addon` is usable without Blender's UI."""
CLASSES = ()
