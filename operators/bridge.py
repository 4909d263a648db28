"""Blender scene -> core engine objects (camera, volume, settings) and the cached render job. Thin glue: every
convention lives in isosr_addon; heavy modules (numba, onnxruntime) are imported here only when a render runs."""
from __future__ import annotations

import json
import os
import tempfile

import bpy
import numpy as np

from ..isosr_addon.camera import Camera
from ..isosr_addon.errors import IsoSRError

_VOLUMES: dict = {}      # (path, mtime, grid, inside) -> Volume
_JOB: dict = {}          # "job" -> RenderJob of the last render
_TEMP_FILES: set = set()  # VDBs written for volumes without a file, removed when a render ends


def kernels_compiled() -> bool:
    """Whether numba's on-disk cache of the ray-caster exists (else the first render compiles it, ~1 min)."""
    from .. import isosr_addon

    cache = os.path.join(os.path.dirname(isosr_addon.__file__), "__pycache__")
    return os.path.isdir(cache) and any(f.startswith("kernels.") and f.endswith(".nbi") for f in os.listdir(cache))


def camera_from_object(obj, scene, matrix=None) -> Camera:
    """Our Camera for a Blender camera object at the scene's output size (resolution percentage applied)."""
    if obj is None or obj.type != "CAMERA":
        raise IsoSRError("the scene has no camera: add one and make it the scene camera")
    d = obj.data
    if d.type != "PERSP":
        raise IsoSRError(f"camera {obj.name!r} is {d.type.lower()}: IsoSR renders perspective cameras only")
    r = scene.render
    w = max(1, int(r.resolution_x * r.resolution_percentage / 100))
    h = max(1, int(r.resolution_y * r.resolution_percentage / 100))
    m = np.array(matrix if matrix is not None else obj.matrix_world, np.float64)
    return Camera(matrix_world=m, width=w, height=h, lens=d.lens, sensor_width=d.sensor_width,
                  sensor_height=d.sensor_height, sensor_fit=d.sensor_fit, shift_x=d.shift_x, shift_y=d.shift_y,
                  clip_start=d.clip_start, clip_end=d.clip_end)


def path_cameras(scene, frames, frame_set, camera=None) -> list[Camera]:
    """Cameras of `frames`, each after frame_set(frame, subframe) (RenderEngine.frame_set inside a render,
    Scene.frame_set outside), then back to the current frame; camera(): the object to read (default the scene's)."""
    current, sub = scene.frame_current, scene.frame_subframe
    cams = []
    try:
        for f in frames:
            frame_set(f, subframe=0.0)
            cams.append(camera_from_object(camera() if camera else scene.camera, scene))
    finally:
        frame_set(current, subframe=sub)
    return cams


def path_range(scene) -> tuple[int, int]:
    """Frames of the animation's camera path: the scene's range, widened to the range the file was saved with
    (a farm's -s/-e narrows the scene's range to a chunk; warm-up and depth normalization need the whole)."""
    s = scene.isosr
    start, end = scene.frame_start, scene.frame_end
    if s.path_end >= s.path_start:
        start, end = min(start, s.path_start), max(end, s.path_end)
    return start, end


def volume_settings(settings):
    """The chosen Volume object's own settings (grid, iso, inside), with a clear error when none is chosen."""
    obj = settings.volume_object
    if obj is None:
        raise IsoSRError("choose a Volume object in IsoSR's settings (Properties > Render > IsoSR)")
    return obj.data.isosr


def volume_file(settings, depsgraph=None) -> tuple[str, str | None]:
    """(path of the VDB for the current frame, grid name or None); volumes without a file (geometry nodes,
    Mesh to Volume) are saved to a temporary VDB from their evaluated grids."""
    obj = settings.volume_object
    grid = volume_settings(settings).grid or None
    # the evaluated volume knows the current frame's file of a VDB sequence
    vd = obj.evaluated_get(depsgraph).data if depsgraph is not None else obj.data
    file = vd.grids.frame_filepath or vd.filepath
    path = bpy.path.abspath(file, library=obj.data.library) if file else ""
    if path and os.path.exists(path):
        return path, grid
    if path and not obj.modifiers:
        raise IsoSRError(f"the VDB file of {obj.name!r} is missing: {path}")
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph).data
    if not ev.grids.load() or len(ev.grids) == 0:
        raise IsoSRError(f"volume {obj.name!r} has no grids to render")
    tmp = os.path.join(tempfile.gettempdir(), f"isosr_{obj.name_full.replace(os.sep, '_')}_{os.getpid()}.vdb")
    ev.grids.save(tmp)
    _TEMP_FILES.add(tmp)
    return tmp, grid


def remove_temporary_files() -> None:
    """Remove the VDBs written for file-less volumes (a render writes them again when it needs them)."""
    for p in list(_TEMP_FILES):
        if os.path.exists(p):
            os.remove(p)
        _TEMP_FILES.discard(p)


def load_volume_cached(path: str, grid: str | None, inside: str, obj=None):
    """The grid (loaded once per file version) placed by the volume object's matrix_world."""
    from dataclasses import replace

    from ..isosr_addon.volume import load_volume

    key = (path, os.path.getmtime(path), grid, inside)
    if key not in _VOLUMES:
        _VOLUMES.clear()   # one volume at a time: they can be large
        _VOLUMES[key] = load_volume(path, grid, None if inside == "AUTO" else inside.lower())
    v = _VOLUMES[key]
    m = np.eye(4) if obj is None else np.array(obj.matrix_world, np.float64)
    if np.allclose(m, np.eye(4)):
        return v
    # values and brick tables are shared; only the placement differs
    return replace(v, index_to_world=m @ v.index_to_world, object_matrix=m, _bricks=v.bricks())


def shading_for(settings, transparent: bool):
    from ..isosr_addon.pipeline import Shading

    return Shading(color=tuple(settings.color), ambient=settings.ambient, diffuse=settings.diffuse,
                   specular=settings.specular, shininess=settings.shininess, ao_strength=settings.ao_strength,
                   light_dir=tuple(settings.light), background=None if transparent else tuple(settings.background))


def sr_settings(settings, transparent: bool, frame_step: int = 1):
    from ..isosr_addon.pipeline import SRSettings

    mode = {"FAST": dict(model="fast"), "QUALITY": dict(model="quality"), "BILINEAR": dict(upscale="bilinear"),
            "AO_BILATERAL": dict(sr="ao", ao_upscale="bilateral")}[settings.model]
    if mode.get("sr") == "ao" and settings.source != "RAYCAST":
        raise IsoSRError("the full-res geometry modes ray-cast the volume: set G-buffer to IsoSR ray-caster")
    return SRSettings(factor=int(settings.factor), ao=settings.ao, temporal=settings.temporal,
                      warmup=settings.warmup, restart_every=settings.restart_every, source=settings.source.lower(),
                      max_gap=max(1, frame_step),
                      ao_rays=settings.ao_rays, accumulate=settings.accumulate,
                      shading=shading_for(settings, transparent), **mode)


class RenderJob:
    """One SRRenderer over the scene's frame range, rebuilt when anything it depends on changes."""

    def __init__(self, key, volume, iso, cameras, frame_start, settings):
        from ..isosr_addon.pipeline import SRRenderer

        self.key, self.frame_start = key, frame_start
        self.renderer = SRRenderer(volume, iso, cameras, settings)

    def render(self, frame: int):
        return self.renderer.render(frame - self.frame_start)


def new_job(scene, cameras: list[Camera], frame_start: int, depsgraph=None, key=None, file=None) -> RenderJob:
    """A render job for the scene's settings over `cameras` (the path starting at frame_start); `file`: the
    (path, grid) of volume_file when the caller has it already (file-less volumes are saved once)."""
    s = scene.isosr
    vs = volume_settings(s)
    path, grid = file or volume_file(s, depsgraph)
    volume = load_volume_cached(path, grid, vs.inside, s.volume_object)
    return RenderJob(key, volume, vs.iso, cameras, frame_start,
                     sr_settings(s, bool(scene.render.film_transparent), scene.frame_step))


def job_for(scene, cameras: list[Camera], depsgraph, frame_start: int) -> RenderJob:
    """The cached job for this scene state (volume file, settings, cameras of the path whose first frame is
    frame_start)."""
    s = scene.isosr
    vs = volume_settings(s)
    path, grid = volume_file(s, depsgraph)
    # a VDB sequence, or a volume without a file (saved again every frame, it may be animated), keeps its job and
    # recurrent state while the file changes from frame to frame
    sequence = bool(s.volume_object.data.is_sequence) or path in _TEMP_FILES
    source = (s.volume_object.name_full, "sequence") if sequence else (path, os.path.getmtime(path))
    key = (source, grid, vs.inside, vs.iso, sr_settings(s, bool(scene.render.film_transparent), scene.frame_step),
           np.array(s.volume_object.matrix_world).tobytes(),
           json.dumps([c.to_dict() for c in cameras], sort_keys=True), frame_start)
    job = _JOB.get("job")
    if job is not None and job.key == key:
        if sequence:
            job.renderer.set_volume(load_volume_cached(path, grid, vs.inside, s.volume_object))
        return job
    if job is not None:
        job.renderer.close()
    _JOB["job"] = new_job(scene, cameras, frame_start, depsgraph, key, file=(path, grid))
    return _JOB["job"]


def close_temporary():
    """Remove temporary scenes and files of the cached job (the recurrent state stays for the next render)."""
    job = _JOB.get("job")
    if job is not None:
        job.renderer.close()
    remove_temporary_files()


def clear_caches():
    job = _JOB.pop("job", None)
    if job is not None:
        job.renderer.close()
    _VOLUMES.clear()
    remove_temporary_files()
