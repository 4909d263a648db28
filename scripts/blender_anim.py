"""The e2e bench's scene as a .blend rendered by the IsoSR engine, as `blender -b scene.blend -a` renders it (no
Blender binary here: the bpy module opens the file and runs render(animation=True), Blender's own writer writes
the frames: multilayer EXR, half float, ZIP, with Depth, Normal, AO and Vector).

    python scripts/blender_anim.py build --volume V.vdb --iso 72.93 --camera anim.json --blend scene.blend --out DIR
    python scripts/blender_anim.py render --blend scene.blend [--frames N]
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import bpy  # noqa: E402

from conftest import import_addon  # noqa: E402  (the repository as the extension package, as Blender loads it)
from isosr_addon.camera import load_camera_path  # noqa: E402


def build(a) -> None:
    from mathutils import Matrix

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    vd = bpy.data.volumes.new("volume")
    vd.filepath = os.path.abspath(a.volume)
    vol = bpy.data.objects.new("volume", vd)
    scene.collection.objects.link(vol)
    vd.isosr.iso = a.iso
    cams = load_camera_path(a.camera)
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    c0 = cams[0]
    cam.data.lens, cam.data.sensor_width, cam.data.sensor_fit = c0.lens, c0.sensor_width, c0.sensor_fit
    cam.data.clip_start, cam.data.clip_end = c0.clip_start, c0.clip_end
    for i, c in enumerate(cams):
        cam.matrix_world = Matrix(c.matrix_world.tolist())
        cam.keyframe_insert("location", frame=i + 1)
        cam.keyframe_insert("rotation_euler", frame=i + 1)
    scene.frame_start, scene.frame_end = 1, len(cams)
    r = scene.render
    r.engine = "ISOSR"
    r.resolution_x, r.resolution_y, r.resolution_percentage = c0.width, c0.height, 100
    r.image_settings.media_type = "MULTI_LAYER_IMAGE"
    r.image_settings.color_depth = "16"
    r.image_settings.exr_codec = a.codec   # Output > Codec
    r.filepath = os.path.join(os.path.abspath(a.out), "frame_")
    vl = scene.view_layers[0]
    vl.use_pass_z = vl.use_pass_normal = vl.use_pass_ambient_occlusion = vl.use_pass_vector = True
    scene.isosr.model = a.model
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(a.blend))


def render(a) -> None:
    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(a.blend))
    if a.frames:
        bpy.context.scene.frame_end = bpy.context.scene.frame_start + a.frames - 1
    bpy.ops.render.render(animation=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--volume", required=True)
    b.add_argument("--iso", type=float, required=True)
    b.add_argument("--camera", required=True)
    b.add_argument("--blend", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--model", default="FAST")
    b.add_argument("--codec", default="ZIP", help="Output > Codec (Blender's default: ZIP)")
    r = sub.add_parser("render")
    r.add_argument("--blend", required=True)
    r.add_argument("--frames", type=int, help="render only the first N frames")
    a = ap.parse_args()
    import_addon().register()
    (build if a.cmd == "build" else render)(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
