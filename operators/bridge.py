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
    """Whether numba's on-disk cache holds the ray-caster for this Python (else the first render compiles it, a
    few minutes): its index file in the package's __pycache__, or under NUMBA_CACHE_DIR when that is set, written
    after kernels.py last changed (numba recompiles when the source is newer)."""
    import glob
    import sys

    from .. import isosr_addon

    here = os.path.dirname(isosr_addon.__file__)
    user = os.environ.get("NUMBA_CACHE_DIR")
    root = os.path.join(user, "**") if user else os.path.join(here, "__pycache__")
    source = os.path.getmtime(os.path.join(here, "kernels.py"))
    return any(os.path.getmtime(p) >= source for p in glob.glob(
        os.path.join(root, "kernels.cast_kernel-*.py%d%d.nbi" % sys.version_info[:2]), recursive=True))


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


def exr_codec(image_settings) -> str:
    """The EXR codec (exr.EXR_CODECS name) of Blender's Output > Codec; one IsoSR does not write (B44A, ZSTD)
    gives IsoSR's default."""
    from ..isosr_addon.exr import DEFAULT_CODEC, EXR_CODECS

    name = str(getattr(image_settings, "exr_codec", "")).lower()
    return name if name in EXR_CODECS else DEFAULT_CODEC


def path_range(scene) -> tuple[int, int]:
    """Frames of the animation's camera path: the scene's range, widened to the range the file was saved with
    (a farm's -s/-e narrows the scene's range to a chunk; warm-up and depth normalization need the whole)."""
    s = scene.isosr
    start, end = scene.frame_start, scene.frame_end
    if s.path_end >= s.path_start:
        start, end = min(start, s.path_start), max(end, s.path_end)
    return start, end


def evaluated(obj, depsgraph=None):
    """The object as this frame has it: during a render the original objects keep their state and only the
    render's depsgraph is evaluated at the frame (RenderEngine.frame_set)."""
    return obj.evaluated_get(depsgraph) if depsgraph is not None else obj


def volume_objects(scene, depsgraph=None) -> list:
    """The Volume objects rendered: IsoSR's "Only" object, else every Volume object of the view layer that is
    visible to render (by name, so the order is stable)."""
    s = scene.isosr
    if s.volume_object is not None:
        return [s.volume_object]
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    objs = {o.original.name_full: o.original for o in depsgraph.objects
            if o.type == "VOLUME" and not o.original.hide_render}
    if not objs:
        raise IsoSRError("the scene has no Volume object visible to render: add one (Add > Volume > Import "
                         "OpenVDB) or show it in renders")
    return [objs[k] for k in sorted(objs)]


def volume_file(obj, depsgraph=None) -> tuple[str, str | None]:
    """(path of the object's VDB for the current frame, grid name or None); volumes without a file (geometry
    nodes, Mesh to Volume) are saved to a temporary VDB from their evaluated grids."""
    grid = obj.data.isosr.grid or None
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


def material_color(obj) -> tuple:
    """The object's first material's Base Color (Principled BSDF), else its viewport colour; linear RGB."""
    mat = obj.active_material or (obj.data.materials[0] if len(obj.data.materials) else None)
    if mat is None:
        raise IsoSRError(f"{obj.name!r} has no material to take the isosurface colour from: add one or turn "
                         f"Material Color off")
    tree = getattr(mat, "node_tree", None)
    for node in (tree.nodes if tree is not None else ()):
        sock = node.inputs.get("Base Color") if node.type == "BSDF_PRINCIPLED" else None
        if sock is not None:
            return tuple(sock.default_value)[:3]
    return tuple(mat.diffuse_color)[:3]


def describe(scene, depsgraph=None) -> tuple:
    """What the scene's isosurfaces are, as hashable data (the render job's key): per rendered Volume object its
    file (or sequence), grid, inside, placement, isosurfaces (None: none set, the suggested one is used) and
    colour field; the cut-aways' kind and placement."""
    items = []
    for obj in volume_objects(scene, depsgraph):
        vs = obj.data.isosr
        path, grid = volume_file(obj, depsgraph)
        # a VDB sequence, or a volume without a file (saved again every frame, it may be animated), keeps its job
        # and recurrent state while the file changes from frame to frame
        sequence = bool(obj.data.is_sequence) or path in _TEMP_FILES
        surfaces = None if not len(vs.surfaces) else tuple(
            (float(x.iso), material_color(obj) if x.use_material else tuple(x.color)) for x in vs.surfaces if x.show)
        colour = None if not vs.color_grid else \
            (vs.color_grid, vs.color_map, None if vs.color_auto_range else (vs.color_min, vs.color_max))
        items.append((obj.name_full, path, (obj.name_full, "sequence") if sequence else os.path.getmtime(path),
                      grid, vs.inside, np.array(evaluated(obj, depsgraph).matrix_world, np.float64).tobytes(),
                      surfaces, colour,
                      int(obj.pass_index)))
    clips = []
    for obj in sorted(scene.objects, key=lambda o: o.name_full):
        if getattr(obj, "isosr_cutaway", False) and not obj.hide_render:
            m = np.array(evaluated(obj, depsgraph).matrix_world, np.float64)
            box = obj.type == "EMPTY" and obj.empty_display_type == "CUBE"
            if box:
                m = m @ np.diag([obj.empty_display_size] * 3 + [1.0])
            clips.append(("box" if box else "plane", m.tobytes()))
    return tuple(items), tuple(clips)


def build_scene(description, notes: list | None = None):
    """The core Scene of describe()'s data; notes gets a line for each volume rendered at its suggested
    isovalue because it has no isosurface set."""
    from ..isosr_addon.scene import Clip, Scene, Surface
    from ..isosr_addon.shading import Shading
    from ..isosr_addon.volume import suggest_isovalue

    items, clips = description
    surfaces = []
    used = set()
    for name, path, _, grid, inside, matrix, isos, colour, index in items:
        m = np.frombuffer(matrix, np.float64).reshape(4, 4)
        vol = load_volume_cached(path, grid, inside, m)
        used.add((path, grid, inside))
        if isos is None:
            iso = suggest_isovalue(vol)
            isos = ((iso, Shading.color),)
            if notes is not None:
                notes.append(f"{name!r} has no isosurface set: rendering its suggested isovalue {iso:.6g} "
                             f"(add one in Properties > Volume > IsoSR Isosurfaces)")
        kw = {}
        if colour is not None:
            kw = dict(color_field=load_volume_cached(path, colour[0], "AUTO", m), color_map=colour[1],
                      color_range=colour[2])
            used.add((path, colour[0], "AUTO"))
        surfaces += [Surface(vol, iso, color, index=index, name=name, **kw) for iso, color in isos]
    for key in [k for k in _VOLUMES if (k[0], k[2], k[3]) not in used]:
        del _VOLUMES[key]   # only the volumes of this scene stay loaded: they can be large
    if not surfaces:
        raise IsoSRError("nothing to render: every isosurface is hidden (Properties > Volume > IsoSR Isosurfaces)")
    return Scene(surfaces, [Clip(kind, np.linalg.inv(np.frombuffer(m, np.float64).reshape(4, 4)))
                            for kind, m in clips])


def scene_lights(scene, depsgraph=None) -> tuple:
    """The scene's lights visible to render as core Lights (world space, as evaluated at this frame); lights
    point along their local -Z."""
    from ..isosr_addon.shading import Light

    out = []
    for obj in sorted(scene.objects, key=lambda o: o.name_full):
        if obj.type != "LIGHT" or obj.hide_render:
            continue
        obj = evaluated(obj, depsgraph)
        d, m = obj.data, np.array(obj.matrix_world, np.float64)
        spot = dict(spot_size=float(d.spot_size), spot_blend=float(d.spot_blend)) if d.type == "SPOT" else {}
        out.append(Light(kind=d.type.lower(), color=tuple(d.color), strength=float(d.energy),
                         direction=tuple(-m[:3, 2]), position=tuple(m[:3, 3]), **spot))
    return tuple(out)


def remove_temporary_files() -> None:
    """Remove the VDBs written for file-less volumes (a render writes them again when it needs them)."""
    for p in list(_TEMP_FILES):
        if os.path.exists(p):
            os.remove(p)
        _TEMP_FILES.discard(p)


def load_volume_cached(path: str, grid: str | None, inside: str, matrix=None):
    """The grid (loaded once per file version) placed by a volume object's matrix_world (4, 4)."""
    from ..isosr_addon.volume import load_volume

    key = (path, os.path.getmtime(path), grid, inside)
    if key not in _VOLUMES:
        for k in [k for k in _VOLUMES if k[0] == path and k[2:] == key[2:]]:
            del _VOLUMES[k]   # an older version of the file
        _VOLUMES[key] = load_volume(path, grid, None if inside == "AUTO" else inside.lower())
    v = _VOLUMES[key]
    m = np.eye(4) if matrix is None else np.asarray(matrix, np.float64)
    if np.allclose(m, np.eye(4)):
        return v
    return v.placed(m)


def world_color(world) -> tuple:
    """The World's background colour: its Background node's Color (unlinked), else its viewport colour."""
    tree = getattr(world, "node_tree", None)
    for node in (tree.nodes if tree is not None else ()):
        if node.type == "BACKGROUND" and not node.inputs["Color"].is_linked:
            return tuple(node.inputs["Color"].default_value)[:3]
    return tuple(world.color)[:3]


def shading_for(settings, transparent: bool, lights: tuple = (), world=None):
    """Shading of IsoSR's settings; the scene's lights when given; the World's colour as background (else
    IsoSR's) unless the film is transparent."""
    from ..isosr_addon.pipeline import Shading

    background = None if transparent else world_color(world) if world is not None else tuple(settings.background)
    return Shading(color=tuple(settings.color), ambient=settings.ambient, diffuse=settings.diffuse,
                   specular=settings.specular, shininess=settings.shininess, ao_strength=settings.ao_strength,
                   light_dir=tuple(settings.light), background=background, lights=lights)


def scene_sr_settings(scene, depsgraph=None):
    """sr_settings of a Blender scene: its film, lights (as `depsgraph` has them), World and frame step."""
    s = scene.isosr
    lights = scene_lights(scene, depsgraph) if s.use_scene_lights else ()
    return sr_settings(s, bool(scene.render.film_transparent), scene.frame_step, lights, scene.world)


# the Upscaler property's items -> SRSettings fields
UPSCALER_MODES = {"FAST": dict(model="fast"), "FAST_INT8": dict(model="fast_int8"),
                  "BILINEAR": dict(upscale="bilinear"),
                  "BILINEAR_ACCUMULATED": dict(upscale="bilinear", classical_ao="accumulated",
                                               classical_geometry="accumulated"),
                  "AO_BILATERAL": dict(sr="ao", ao_upscale="bilateral")}
# Upscaler items no longer offered, by the number a file stores -> (what it was, the item it gets on load)
DROPPED_UPSCALERS = {2: ("Quality", "FAST")}   # below the fast network on colour (README, "Models")
# a new scene's Upscaler: the mode on this CPU's time-vs-colour front on every held-out volume (README,
# bench/ao_sr_1080.json), as the CLI's default --sr
DEFAULT_UPSCALER = "AO_BILATERAL"


def runs_geometry_network(upscaler: str) -> bool:
    """The Upscaler item is a geometry network (its AO ray-cast at low res, or inferred with Ray-cast AO off)."""
    return "model" in UPSCALER_MODES[upscaler]


def accumulated_classical(upscaler: str) -> bool:
    """The Upscaler item is a classical upscaler given the networks' accumulated geometry and AO."""
    return UPSCALER_MODES[upscaler].get("classical_geometry") == "accumulated"


def full_res_geometry(upscaler: str) -> bool:
    """The Upscaler item ray-casts the geometry at full size (sr "ao"): no low-res passes, so no G-buffer source."""
    return UPSCALER_MODES[upscaler].get("sr") == "ao"

# A file remembers the version of these defaults it was saved under (settings_version, stamped by
# handlers.on_save_pre). An IsoSR scene of an older file whose property was left at its default meant that
# version's default, and gets it on load (handlers.on_load_post), so the file renders as it did. Version 0: every
# file saved before the defaults changed to the full-res geometry Upscaler and 16 AO rays; 1: before edge
# supersampling (2x2 at the aliasing pixels) was on by default; 2: before the geometry networks' AO was ray-cast
# by default (Ray-cast AO); 3: before their geometry took the jittered ray-cast's hits (Accumulate Geometry).
SETTINGS_VERSION = 4
OLD_DEFAULTS = {0: {"model": "FAST", "ao_rays": 8}, 1: {"edge_ssaa": 0}, 2: {"ray_cast_ao": False},
                3: {"accumulate_geometry": False}}


def keep_old_defaults(scene) -> list[str]:
    """On load: set what an IsoSR scene of an older settings_version left at that version's defaults to those
    values (the oldest version's first), then stamp the current version. Returns `name = value` of each one set;
    nothing for a current file or a scene of another render engine (it takes the new defaults)."""
    s = scene.isosr
    kept = []
    if s.get("model") in DROPPED_UPSCALERS:   # whatever the engine: the property must read as an item
        was, now = DROPPED_UPSCALERS[s.get("model")]
        s.model = now
        kept.append(f"model = {now!r} (the {was} network is no longer shipped)")
    if scene.render.engine == "ISOSR":
        for version in range(s.settings_version, SETTINGS_VERSION):
            for name, value in OLD_DEFAULTS.get(version, {}).items():
                if not s.is_property_set(name):
                    setattr(s, name, value)
                    kept.append(f"{name} = {value!r}")
    s.settings_version = SETTINGS_VERSION
    return kept


def accumulates(settings) -> bool:
    """Whether the settings' Upscaler takes jittered sub-frames (Accumulate): the full-res geometry modes, and a
    geometry network whose AO (Ray-cast AO) or geometry (Accumulate Geometry) comes from the jittered ray-cast, and
    a classical upscaler given both."""
    if full_res_geometry(settings.model) or accumulated_classical(settings.model):
        return True
    return runs_geometry_network(settings.model) and (
        settings.accumulate_geometry or (settings.ao and settings.ray_cast_ao))


def sr_settings(settings, transparent: bool, frame_step: int = 1, lights: tuple = (), world=None):
    from ..isosr_addon.pipeline import SRSettings

    mode = UPSCALER_MODES[settings.model]
    # G-buffer picks the source of the low-res passes that a geometry upscaler reads: the full-res geometry modes
    # ray-cast at full size whatever it says (the panel shows it inactive then)
    source = "raycast" if full_res_geometry(settings.model) else settings.source.lower()
    return SRSettings(factor=int(settings.factor), ao=settings.ao, temporal=settings.temporal,
                      warmup=settings.warmup, restart_every=settings.restart_every, source=source,
                      max_gap=max(1, frame_step),
                      ao_rays=settings.ao_rays, accumulate=settings.accumulate if accumulates(settings) else 1,
                      edge_ssaa=settings.edge_ssaa,
                      network_ao=SRSettings.network_ao if settings.ray_cast_ao else "inferred",
                      network_geometry=SRSettings.network_geometry if settings.accumulate_geometry else "network",
                      shading=shading_for(settings, transparent, lights, world), **mode)


class RenderJob:
    """One SRRenderer over the scene's frame range, rebuilt when anything it depends on changes."""

    def __init__(self, key, scene, cameras, frame_start, settings, notes=(), clips=()):
        from ..isosr_addon.pipeline import SRRenderer

        self.key, self.frame_start, self.notes = key, frame_start, list(notes)
        self.clips = clips   # the cut-aways (describe()'s) the renderer's scene has
        self.renderer = SRRenderer(scene, None, cameras, settings)

    def render(self, frame: int):
        return self.renderer.render(frame - self.frame_start)

    # --- rendering ahead (`blender -b -a`): frame N+1 computes while Blender writes frame N's file ----------
    _ahead = None   # (frame, thread, result box, recurrent state before it, the renderer's scene and settings)

    ahead_missed = False   # a frame rendered ahead met another scene (it changes every frame): stop trying

    def render_ahead(self, frame: int) -> None:
        """Start rendering `frame` in a background thread (Blender releases the GIL while it writes)."""
        import threading

        if self.ahead_missed:
            return
        r, box = self.renderer, {}

        def run():
            try:
                box["out"] = r.render(frame - self.frame_start)
            except Exception as exc:  # noqa: BLE001 - the frame is rendered again in Blender's thread, which reports
                box["error"] = exc
        thread = threading.Thread(target=run, name="isosr-render-ahead", daemon=True)
        self._ahead = (frame, thread, box, r.recurrent_state(), r.scene, r.settings)
        thread.start()

    def wait_ahead(self) -> None:
        """Let a frame rendering ahead finish (before anything changes or closes the renderer)."""
        if self._ahead is not None:
            self._ahead[1].join()

    def take_ahead(self, frame: int):
        """The frame rendered ahead, if it is `frame` and was rendered from the renderer's current scene and
        settings (refresh_job may have changed them: a VDB sequence's next file, animated lights); otherwise
        None, the recurrent state rolled back to before it."""
        if self._ahead is None:
            return None
        f, thread, box, state, scene, settings = self._ahead
        self._ahead = None
        thread.join()
        r = self.renderer
        same = scene is r.scene and settings == r.settings
        if f == frame and "out" in box and same:
            return box["out"]
        self.ahead_missed = self.ahead_missed or not same
        r.restore_recurrent_state(state)
        return None


def wait_ahead() -> None:
    """Let the cached job's frame rendering ahead finish (job_for and clear_caches call this before they may change
    or close its renderer)."""
    job = _JOB.get("job")
    if job is not None:
        job.wait_ahead()


def new_job(scene, cameras: list[Camera], frame_start: int, depsgraph=None, key=None, description=None) -> RenderJob:
    """A render job for the scene (every rendered volume's isosurfaces, cut-aways, lights, settings) over
    `cameras` (the path starting at frame_start); `description`: describe()'s, when the caller has it already
    (file-less volumes are saved once)."""
    notes = []
    description = description or describe(scene, depsgraph)
    return RenderJob(key, build_scene(description, notes), cameras, frame_start,
                     scene_sr_settings(scene, depsgraph), notes, clips=description[1])


def _is_sequence(item) -> bool:
    """Whether a describe() volume item is a VDB sequence (or a file-less volume saved every frame)."""
    return isinstance(item[2], tuple)


def job_for(scene, cameras: list[Camera], depsgraph, frame_start: int) -> RenderJob:
    """The cached job for this scene state (volume files, isosurfaces, settings, cameras of the path whose first
    frame is frame_start). Animated cut-aways and lights do not rebuild it: the job carries on with this frame's
    (its recurrent state kept, as for the files of a VDB sequence)."""
    from dataclasses import replace

    wait_ahead()   # nothing may change or close the renderer under a frame rendering ahead
    desc = describe(scene, depsgraph)
    settings = scene_sr_settings(scene, depsgraph)
    # a sequence's key leaves its current file out: the job and its recurrent state carry on across files
    stable = tuple(it[:1] + it[2:] if _is_sequence(it) else it for it in desc[0])
    key = (stable, replace(settings, shading=replace(settings.shading, lights=())),
           json.dumps([c.to_dict() for c in cameras], sort_keys=True), frame_start)
    job = _JOB.get("job")
    if job is not None and job.key == key:
        refresh_job(job, scene, depsgraph, desc, settings)
        return job
    if job is not None:
        job.renderer.close()
    _JOB["job"] = new_job(scene, cameras, frame_start, depsgraph, key, description=desc)
    return _JOB["job"]


def refresh_job(job: RenderJob, scene, depsgraph=None, desc=None, settings=None) -> None:
    """Bring a job to the scene's current frame: VDB sequences' files and cut-aways (a new core scene, the
    recurrent state kept) and the lights."""
    from dataclasses import replace

    desc = desc or describe(scene, depsgraph)
    settings = settings or scene_sr_settings(scene, depsgraph)
    if any(_is_sequence(it) for it in desc[0]) or desc[1] != job.clips:
        job.renderer.set_scene(build_scene(desc))
        job.clips = desc[1]
    if settings.shading != job.renderer.settings.shading:
        job.renderer.settings = replace(job.renderer.settings, shading=settings.shading)


_VIEW: dict = {"key": None, "preview": None}   # the Rendered viewport's ViewportPreview and what it was built for


def viewport_camera(context) -> Camera:
    """Our Camera for a 3D viewport region (perspective views only; the view's lens, clipping and size)."""
    rv3d, region, space = context.region_data, context.region, context.space_data
    if rv3d is None or not rv3d.is_perspective:
        raise IsoSRError("IsoSR's Rendered viewport draws perspective views only")
    wm = np.array(rv3d.window_matrix, np.float64)
    w, h = max(1, region.width), max(1, region.height)
    sensor = 36.0
    # window matrix: x_ndc = wm00 x / -z + wm02, so the focal length in pixels is wm00 w / 2 (sensor fit by width);
    # its off-centre terms are the frame's shift (camera view)
    return Camera(matrix_world=np.linalg.inv(np.array(rv3d.view_matrix, np.float64)), width=w, height=h,
                  lens=float(wm[0, 0]) * sensor / 2.0, sensor_width=sensor, sensor_height=sensor,
                  sensor_fit="HORIZONTAL", shift_x=float(wm[0, 2]) / 2.0, shift_y=float(wm[1, 2]) * h / (2.0 * w),
                  clip_start=space.clip_start, clip_end=space.clip_end)


def viewport_preview(scene, depsgraph):
    """The viewport's ViewportPreview, rebuilt when the scene's surfaces, cut-aways or settings change."""
    from ..isosr_addon.pipeline import SRSettings
    from ..isosr_addon.preview import ViewportPreview

    desc = describe(scene, depsgraph)
    settings = scene_sr_settings(scene)
    key = (desc, settings)
    if _VIEW["key"] != key:
        moving = SRSettings(model="fast", temporal=False, network_ao="inferred", network_geometry="network",
                            shading=settings.shading)
        _VIEW.update(key=key, preview=ViewportPreview(build_scene(desc), moving))
    return _VIEW["preview"]


def close_temporary():
    """Remove temporary scenes and files of the cached job (the recurrent state stays for the next render)."""
    job = _JOB.get("job")
    if job is not None:
        job.renderer.close()
    remove_temporary_files()


def clear_caches():
    _VIEW.update(key=None, preview=None)
    wait_ahead()
    job = _JOB.pop("job", None)
    if job is not None:
        job.renderer.close()
    _VOLUMES.clear()
    remove_temporary_files()
