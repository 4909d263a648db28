"""The README's scene figure: one panel per scene feature, rendered here by the core (the same code Blender's
engine runs): two placed volumes, a CT head's skin and bone with a box cut-away, colour by a second grid, a sun
at 90 degrees, and a volume rendered with nothing set (its suggested isovalue). Also prints the Blender panels as
they are laid out (their draw code run against a recording layout).

    .venv/bin/python scripts/scene_figures.py --out docs/scenes.png     # needs ../shared/volumes
    .venv/bin/python scripts/scene_figures.py --panels --readme README.md   # the panel layout as text (bpy)
"""
import argparse
import math
import os
import sys
import tempfile
import textwrap
from dataclasses import replace

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

from isosr_addon.atomic import atomic_write  # noqa: E402
from isosr_addon.camera import Camera, look_at  # noqa: E402
from isosr_addon.gbuffer import preview_rgba  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.scene import Clip, Scene, Surface  # noqa: E402
from isosr_addon.shading import Light, Shading  # noqa: E402
from isosr_addon.volume import load_volume, suggest_isovalue  # noqa: E402

SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
W, H = 400, 300


def camera(target, direction, distance, fov=40.0):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    pos = np.asarray(target, float) + distance * d
    return Camera(matrix_world=look_at(pos, target), width=W, height=H).with_fov(math.radians(fov))


def shot(scene, cam, shading=Shading(background=(0.05, 0.05, 0.07))):
    g = render_gbuffer(scene, cam, ssaa=2, ao_samples=32)
    return preview_rgba(shading.frame(g, cam))[..., :3]


def panels():
    sphere = load_volume(os.path.join(SHARED, "sphere.vdb"))
    m = np.eye(4)
    m[:3, :3] *= 0.6
    m[:3, 3] = [1.0, -1.4, 0.6]
    small = replace(sphere, index_to_world=m @ sphere.index_to_world, _bricks=sphere.bricks())
    c, r = sphere.bounding_sphere()
    yield ("Two volume objects, each placed by its transform: the nearest surface wins",
           shot(Scene([Surface(sphere, 0.0, (0.8, 0.3, 0.25)), Surface(small, 0.0, (0.25, 0.45, 0.85))]),
                camera(c, (1, -0.6, 0.5), 3.2 * r)))

    head = load_volume(os.path.join(SHARED, "niivue_ct_head.vdb"))
    c, r = head.bounding_sphere()
    skin = Surface(head, 60.0, (0.8, 0.42, 0.32), name="skin")
    bone = Surface(head, 225.0, (0.95, 0.95, 0.82), name="bone")
    lo, hi = np.array(head.corners_world()).min(0), np.array(head.corners_world()).max(0)
    box = Clip.box(hi, 0.5 * (hi - lo))   # the box removes the upper quadrant the camera looks into
    yield ("CT head (niivue): iso 60 and dense bone at iso 225 (white where the box cut-away opens it), capped",
           shot(Scene([skin, bone], [box]), camera(c, (1, 1.2, 0.8), 2.4 * r)))

    from test_scene import write_two_grids

    path = write_two_grids(os.path.join(tempfile.mkdtemp(), "two_grids.vdb"))
    vol, field = load_volume(path, "density"), load_volume(path, "temperature")
    c, r = vol.bounding_sphere()
    yield ("Coloured by a second grid of the same file (temperature = x, magma), cut by a plane",
           shot(Scene([Surface(vol, 0.0, color_field=field, color_map="magma", color_range=(-3.2, 3.2))],
                      [Clip.plane(c, (0.0, -0.3, 1.0))]), camera(c, (0.3, -1, 0.8), 2.6 * r)))

    engine = load_volume(os.path.join(SHARED, "engine.vdb"))
    c, r = engine.bounding_sphere()
    cam = camera(c, (1, -1, 0.6), 2.3 * r)
    sun = Light("sun", direction=tuple(-cam.rotation[:, 0]), strength=1.0)   # travels to the camera's left
    yield ("engine.vdb lit by a sun at 90 degrees to the view (from the right): the far side is ambient only",
           shot(Scene([Surface(engine, 72.93)]), cam, Shading(lights=(sun,), background=(0.05, 0.05, 0.07))))

    nut = load_volume(os.path.join(SHARED, "vtk_nut.vdb"))
    c, r = nut.bounding_sphere()
    iso = suggest_isovalue(nut)
    yield (f"vtk_nut.vdb with nothing set: the suggested isovalue {iso:.1f} (Otsu)",
           shot(Scene([Surface(nut, iso)]), camera(c, (1, -0.8, 0.6), 2.2 * r)))


def figure(path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shots = list(panels())
    fig, axes = plt.subplots(1, len(shots), figsize=(3.6 * len(shots), 3.3))
    for ax, (title, img) in zip(axes, shots):
        ax.imshow(img)
        ax.set_title(textwrap.fill(title, 48), fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    print(f"wrote {path}")


class Recorder:
    """Stands in for UILayout (not constructible headless): records the panel's rows as indented text."""

    def __init__(self, lines, depth=0):
        self.lines, self.depth, self.use_property_split, self.active = lines, depth, True, True

    def column(self, **_):
        return Recorder(self.lines, self.depth + 1)

    row = column

    def separator(self, **_):
        self.lines.append("")

    def label(self, text="", **_):
        self.lines.append("  " * self.depth + f"({text})")

    def prop(self, data, name, text=None, **_):
        p = data.bl_rna.properties[name]
        self.lines.append("  " * self.depth + (text if text is not None else p.name or name)
                          + ("" if self.active else " (greyed out)"))

    def operator(self, idname, text=None, icon=None, **_):
        import bpy

        mod, op = idname.split(".")
        label = getattr(getattr(bpy.ops, mod), op).get_rna_type().name
        self.lines.append("  " * self.depth + f"[{text or label}]")

    def template_list(self, list_id, _, data, prop, *__, **___):
        self.lines.append("  " * self.depth + f"[list of {data.bl_rna.properties[prop].name}: show, isovalue, colour]")


def print_panels(readme=None):
    import bpy

    from conftest import import_addon

    mod = import_addon()
    bpy.ops.wm.read_homefile(use_empty=True)
    mod.register()
    panels_mod = mod.operators.panels
    blocks = []
    vd = bpy.data.volumes.new("ct")
    vd.isosr.surfaces.add()
    obj = bpy.data.objects.new("ct", vd)
    bpy.context.scene.collection.objects.link(obj)
    for title, draw in (("Properties > Render > IsoSR", lambda lay: panels_mod.draw_settings(lay, bpy.context.scene.isosr)),
                        ("Properties > Render > IsoSR > Shading", lambda lay: panels_mod.draw_shading(lay, bpy.context.scene.isosr)),
                        ("Properties > Volume > IsoSR Isosurfaces", lambda lay: panels_mod.draw_volume(lay, vd.isosr)),
                        ("Properties > Object > IsoSR Cut-away", lambda lay: lay.prop(obj, "isosr_cutaway"))):
        lines = []
        draw(Recorder(lines))
        blocks.append(f"{title}\n" + "\n".join(lines))
    mod.unregister()
    text = "```\n" + "\n\n".join(blocks) + "\n```"
    print(text)
    if readme:
        from readme_block import replace_block

        replace_block(readme, "scene_panels", text)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", help="the figure (PNG)")
    ap.add_argument("--panels", action="store_true", help="print the Blender panels as laid out")
    ap.add_argument("--readme", help="with --panels: write them into this file's scene_panels block")
    args = ap.parse_args()
    if args.out:
        figure(args.out)
    if args.panels:
        print_panels(args.readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
