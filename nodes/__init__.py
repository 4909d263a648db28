"""Compositor node groups built from Python (the Blender-extension issue fills this in)."""
