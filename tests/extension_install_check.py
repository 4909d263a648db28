"""Run by test_extension.py in a fresh interpreter that sees only bpy and numpy (python -S, PYTHONPATH of links):
install the built linux zip into BLENDER_USER_RESOURCES, enable it, render one frame with the IsoSR engine.
Prints one JSON line with what it found; exits non-zero on failure."""
import json
import os
import sys

zip_path, vdb, out_dir, camera = sys.argv[1:5]
camera = json.loads(camera)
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
cam.matrix_world = Matrix(camera["matrix_world"])
cam.data.lens = camera["lens"]
cam.data.clip_start, cam.data.clip_end = camera["clip_start"], camera["clip_end"]
r = scene.render
r.engine = "ISOSR"
r.resolution_x, r.resolution_y, r.resolution_percentage = 96, 64, 100
r.film_transparent = True
r.image_settings.media_type = "MULTI_LAYER_IMAGE"
r.image_settings.color_depth = "32"
r.filepath = os.path.join(out_dir, "still.exr")
scene.isosr.volume_object = vol
vd.isosr.iso = 135.44
scene.isosr.model = "FAST"
bpy.ops.render.render(write_still=True)
import OpenEXR  # noqa: E402  (now from the extension's own site-packages)

mods = {m: os.path.abspath(sys.modules[m].__file__) for m in ("numba", "onnxruntime", "OpenEXR")}
f = OpenEXR.File(r.filepath)
alpha = None
for part in f.parts:
    for name, ch in part.channels.items():
        if name.endswith("Coverage.X") or name == "ViewLayer.Coverage.X":
            alpha = ch.pixels
print(json.dumps({"enabled": enabled, "modules": mods,
                  "coverage_mean": None if alpha is None else float(alpha.mean())}))
