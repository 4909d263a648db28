"""Run by test_extension.py in a fresh interpreter that sees only bpy and numpy (python -S, PYTHONPATH of links):
install the built linux zip into BLENDER_USER_RESOURCES, enable it, render a 2-frame animation with the IsoSR
engine and every pass (as a user would: Render Animation with a multilayer EXR output). Prints one JSON line with
what it found; exits non-zero on failure."""
import json
import os
import sys
import warnings

# An API Blender warns is going away in 6.0 fails the check (as in the tests: conftest.no_blender_deprecations).
warnings.filterwarnings("always", message=".*expected to be removed in Blender", category=DeprecationWarning)
_deprecated, _show = [], warnings.showwarning


def _record(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, DeprecationWarning) and "expected to be removed in Blender" in str(message):
        _deprecated.append(f"{filename}:{lineno}: {message}")
    _show(message, category, filename, lineno, file, line)


warnings.showwarning = _record
zip_path, vdb, out_dir, cameras = sys.argv[1:5]
cameras = json.loads(cameras)
import bpy  # noqa: E402

for banned in ("numba", "onnxruntime", "OpenEXR", "llvmlite", "isosr_addon"):
    assert banned not in sys.modules
    try:
        __import__(banned)
    except ImportError:
        pass
    else:
        raise SystemExit(f"{banned} is importable outside the extension: the check would prove nothing")

bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)

enabled = [m for m in bpy.context.preferences.addons.keys() if m.endswith(".isosr")]
assert enabled, f"extension not enabled: {list(bpy.context.preferences.addons.keys())}"
assert "numba" not in sys.modules and "onnxruntime" not in sys.modules, "heavy imports at start-up"

from mathutils import Matrix  # noqa: E402

scene = bpy.context.scene
vd = bpy.data.volumes.new("nut")
vd.filepath = vdb
vol = bpy.data.objects.new("nut", vd)
scene.collection.objects.link(vol)
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
scene.collection.objects.link(cam)
scene.camera = cam
for frame, camera in enumerate(cameras, start=1):
    cam.matrix_world = Matrix(camera["matrix_world"])
    cam.keyframe_insert("location", frame=frame)
    cam.keyframe_insert("rotation_euler", frame=frame)
cam.data.lens = cameras[0]["lens"]
cam.data.clip_start, cam.data.clip_end = cameras[0]["clip_start"], cameras[0]["clip_end"]
scene.frame_start, scene.frame_end = 1, len(cameras)
vl = scene.view_layers[0]
vl.use_pass_z = vl.use_pass_normal = vl.use_pass_ambient_occlusion = True
r = scene.render
r.engine = "ISOSR"
r.resolution_x, r.resolution_y, r.resolution_percentage = 96, 64, 100
r.film_transparent = True
r.image_settings.media_type = "MULTI_LAYER_IMAGE"
r.image_settings.color_depth = "32"
r.filepath = os.path.join(out_dir, "frame_")
scene.isosr.volume_object = vol
vd.isosr.iso = 135.44
scene.isosr.model = "FAST"
bpy.ops.render.render(animation=True)
import numpy  # noqa: E402
import OpenEXR  # noqa: E402  (now from the extension's own site-packages)

mods = {m: os.path.abspath(sys.modules[m].__file__) for m in ("numba", "onnxruntime", "OpenEXR")}
frames, coverage = [], []
for frame in range(1, len(cameras) + 1):
    path = os.path.join(out_dir, f"frame_{frame:04d}.exr")
    if not os.path.exists(path):
        raise SystemExit(f"frame {frame} was not written: {sorted(os.listdir(out_dir))}")
    channels = {name: ch.pixels for part in OpenEXR.File(path).parts for name, ch in part.channels.items()}
    # "ViewLayer.Depth.Z"; OpenEXR groups a pass's R,G,B(,A) as one "ViewLayer.Combined" entry
    passes = sorted({name.split(".")[1] for name in channels if "." in name})
    cov = next((v for k, v in channels.items() if k.endswith("Coverage.X")), None)
    frames.append({"passes": passes, "coverage_mean": None if cov is None else float(cov.mean())})
    coverage.append(cov)
moved = all(c is not None for c in coverage) and bool(numpy.abs(coverage[0] - coverage[1]).max() > 0.1)
if _deprecated:
    raise SystemExit("reached an API Blender deprecates: " + "; ".join(dict.fromkeys(_deprecated)))
print(json.dumps({"enabled": enabled, "modules": mods, "frames": frames, "frames_differ": moved,
                  "blender": bpy.app.version_string, "python": "%d.%d" % sys.version_info[:2],
                  "numpy": numpy.__version__}))
