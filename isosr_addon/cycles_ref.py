"""Cycles rendering of the same isosurface (Volume to Mesh at the isovalue) with its AO, Normal and Depth passes,
for the bench and the Cycles G-buffer route. Needs bpy; everything happens in a scene of its own.

Conventions matched to the ray-caster: the VDB is loaded untransformed (world = the grid's index-to-world), the
camera is our Camera (matrix_world, lens, sensor, shift, clip), AO distance = our AO radius, a transparent film
gives coverage in Combined's alpha. Cycles' AO pass is 1 = open like ours; its Normal is world space.
"""
from __future__ import annotations

import os
import tempfile
import time

import numpy as np

from .camera import Camera
from .errors import IsoSRError
from .exr import read_exr
from .passes import DEPTH_BACKGROUND, GBuffer

SCENE = "IsoSR Cycles reference"


def build_scene(vdb_path: str, grid: str, iso: float, ao_radius: float, ao: bool = True, matrix=None):
    """A new scene with the VDB, a Volume-to-Mesh helper at `iso`, a camera and Cycles' Normal/Depth (and AO)
    passes; the user's scenes are left untouched."""
    import bpy

    scene = bpy.data.scenes.new(SCENE)
    vd = bpy.data.volumes.new("isosr_volume")
    vd.filepath = os.path.abspath(vdb_path)
    vd.grids.load()
    if grid not in [g.name for g in vd.grids]:
        raise IsoSRError(f"Blender does not see grid {grid!r} in {vdb_path}")
    vol_obj = bpy.data.objects.new("isosr_volume", vd)
    scene.collection.objects.link(vol_obj)
    if matrix is not None:
        from mathutils import Matrix

        vol_obj.matrix_world = Matrix([list(r) for r in np.asarray(matrix, float)])
    vol_obj.hide_render = True
    mesh_obj = bpy.data.objects.new("isosr_isosurface", bpy.data.meshes.new("isosr_isosurface"))
    scene.collection.objects.link(mesh_obj)
    mesh_obj.matrix_world = vol_obj.matrix_world   # the modifier's mesh is in the volume object's space
    mod = mesh_obj.modifiers.new("isosurface", "VOLUME_TO_MESH")
    mod.object = vol_obj
    mod.grid_name = grid
    mod.threshold = float(iso)
    mod.resolution_mode = "GRID"
    mod.adaptivity = 0.0
    mod.use_smooth_shade = True
    mat = bpy.data.materials.new("isosr_grey")
    mesh_obj.data.materials.append(mat)
    cam_obj = bpy.data.objects.new("isosr_camera", bpy.data.cameras.new("isosr_camera"))
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    world = bpy.data.worlds.new("isosr_world")
    scene.world = world
    world.light_settings.distance = float(ao_radius)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.render.film_transparent = True
    scene.render.resolution_percentage = 100
    vl = scene.view_layers[0]
    vl.use_pass_ambient_occlusion = bool(ao)
    vl.use_pass_normal = True
    vl.use_pass_z = True
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.color_depth = "32"
    return scene


def set_camera(scene, camera: Camera) -> None:
    from mathutils import Matrix

    cam = scene.camera.data
    scene.camera.matrix_world = Matrix([list(r) for r in camera.matrix_world])  # a nested list would be columns
    cam.lens = camera.lens
    cam.sensor_width, cam.sensor_height, cam.sensor_fit = camera.sensor_width, camera.sensor_height, camera.sensor_fit
    cam.shift_x, cam.shift_y = camera.shift_x, camera.shift_y
    cam.clip_start, cam.clip_end = camera.clip_start, camera.clip_end
    scene.render.resolution_x, scene.render.resolution_y = camera.width, camera.height


def render(scene, camera: Camera, samples: int) -> tuple[GBuffer, float]:
    """Cycles passes of `camera` as a GBuffer (coverage from alpha, world + view normals, depth, AO) and the
    render's wall time in seconds (Volume to Mesh included on the first render of a scene)."""
    import bpy

    set_camera(scene, camera)
    scene.cycles.samples = int(samples)
    with tempfile.TemporaryDirectory() as tmp:
        scene.render.filepath = os.path.join(tmp, "frame.exr")
        t0 = time.perf_counter()
        with bpy.context.temp_override(scene=scene, view_layer=scene.view_layers[0]):
            bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t0
        ch, _ = read_exr(scene.render.filepath)
    return _gbuffer(ch, camera), seconds


def _pass(ch: dict, name: str, comps: str) -> np.ndarray:
    """(H, W, len(comps)) of pass `name` from read_exr's channels ('ViewLayer.<name>.<comp>')."""
    try:
        return np.stack([ch[f"ViewLayer.{name}.{c}"] for c in comps], -1)
    except KeyError:
        raise IsoSRError(f"Cycles wrote no {name} pass (channels: {', '.join(sorted(ch))})") from None


def _gbuffer(ch: dict, camera: Camera) -> GBuffer:
    cov = _pass(ch, "Combined", "A")[..., 0].astype(np.float32)
    normal = _pass(ch, "Normal", "XYZ").astype(np.float32)
    depth = _pass(ch, "Depth", "Z")[..., 0].astype(np.float32)
    has_ao = "ViewLayer.Ambient Occlusion.R" in ch
    ao = _pass(ch, "Ambient Occlusion", "R")[..., 0].astype(np.float32) if has_ao else None
    hit = cov > 0
    # Cycles averages normals over the pixel's samples: renormalize, zero on background
    n = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(hit[..., None] & (n > 1e-6), normal / np.maximum(n, 1e-6), 0.0).astype(np.float32)
    view_normal = (normal @ camera.rotation).astype(np.float32)
    depth = np.where(hit, depth, DEPTH_BACKGROUND).astype(np.float32)
    pos = camera.points_at_depth(depth, hit)
    ao = np.where(hit, ao, 1.0).astype(np.float32) if ao is not None else None
    return GBuffer(coverage=cov, position=pos, normal=normal, view_normal=view_normal, depth=depth, ao=ao,
                   meta={"source": "cycles"})


def remove_scene(scene) -> None:
    """Delete the scene and its objects (their data blocks become orphans, dropped when the file closes)."""
    import bpy

    for obj in list(scene.collection.objects):
        bpy.data.objects.remove(obj)
    bpy.data.scenes.remove(scene)
