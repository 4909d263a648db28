"""IsoSR core engine: OpenVDB isosurfaces to G-buffer passes (ray-caster, AO, flow, EXR), without Blender's UI.

Modules: volume (VDB loading), camera (Blender cameras, orbits, camera files), march/raycast (numba kernels),
ao (the AO definition), flow (screen-space flow and warping), passes (encodings), exr, shading, cli.
"""
__version__ = "0.1.0"
