"""`make demo`: the main job on the shipped sample volume (held out of training), as a newcomer should see it.

Renders a 24-frame orbit of demo_data/vtk_neghip.vdb at 640x360 three ways through the CLI: LR ray-cast + bilinear
upscaling, LR ray-cast + the fast network (the geometry is super-resolved), and `--sr ao` (the geometry ray-cast
at full size, AO sampled at 1/4 size, accumulated and joint-bilateral filtered: the mode this CPU favours); then
the full-resolution reference (2x2 samples, 256 AO rays) of frame 20, the first after `--sr ao`'s 16-frame
jitter cycle. Writes under out/demo/: bilinear/, fast/, sr_ao/ (EXR + PNG + timings.json), reference/,
side_by_side.png (the four of frame 20, each labelled with its seconds per frame and colour PSNR against the
reference, the bench's definition: metrics.colour over the whole frame) and animation.gif (the `--sr ao`
frames). Needs Pillow (the train extra that `make demo` installs).
"""
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import atomic_write  # noqa: E402
from isosr_addon.bench import reference_gbuffer  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.cli import main as cli  # noqa: E402
from isosr_addon.exr import read_exr  # noqa: E402
from isosr_addon.gbuffer import frame_name, preview_u8  # noqa: E402
from isosr_addon.metrics import colour, masked_psnr  # noqa: E402
from isosr_addon.passes import LAYER, mask_from_coverage  # noqa: E402
from isosr_addon.pipeline import Shading  # noqa: E402
from isosr_addon.pngio import write_png  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402

# neghip, not the nut the tests use: its lobes occlude each other (at 64 rays a tenth of its pixels have AO < 0.8
# on this orbit, none of the nut's), so the picture shows what the AO passes are for
VDB = os.path.join(ROOT, "demo_data", "vtk_neghip.vdb")
ISO = 100.71
DISTANCE = 3.6  # bounding radii: the surface fills ~12% of the frame and stays inside it all the orbit
SIZE = (640, 360)
FRAMES = 24
SHOWN = 20      # after --sr ao's jitter cycle (16 frames): what every later frame of an animation looks like
OUT = os.path.join(ROOT, "out", "demo")
METHODS = (   # (folder, label, render options)
    ("bilinear", "LR ray-cast + bilinear (LR AO 64 rays)", ["--upscale", "bilinear"]),
    ("fast", "LR ray-cast + fast network (jittered hits, edges re-cast, AO 16 rays)", ["--model", "fast"]),
    ("sr_ao", "--sr ao (full-res geometry, AO upscaled)", ["--sr", "ao"]),
)


def grey_colour(mask, view_normal, ao) -> np.ndarray:
    """(H, W) the bench's colour (metrics.colour) of a frame's passes: mask (H, W) in [-1, 1], view_normal
    (H, W, 3), ao (H, W)."""
    return colour(np.stack([mask, *np.moveaxis(view_normal, -1, 0), np.zeros_like(mask), ao]))


def exr_colour(path: str) -> np.ndarray:
    ch, _ = read_exr(path)
    vn = np.stack([ch[f"{LAYER}.ViewNormal.{c}"] for c in "XYZ"], -1)
    return grey_colour(ch[f"{LAYER}.Mask.V"], vn, ch[f"{LAYER}.Ambient Occlusion.R"])


def labelled(rgba_u8: np.ndarray, lines: list[str]):
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(rgba_u8[..., :3])
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=15)
    y = 6
    for line in lines:
        box = draw.textbbox((8, y), line, font=font)
        draw.rectangle((box[0] - 4, box[1] - 2, box[2] + 4, box[3] + 2), fill=(0, 0, 0))
        draw.text((8, y), line, font=font, fill=(255, 255, 255))
        y = box[3] + 6
    return img


def main():
    from PIL import Image

    common = [VDB, "--iso", str(ISO), "--size", f"{SIZE[0]}x{SIZE[1]}", "--frames", str(FRAMES),
              "--elevation", "30", "--distance", str(DISTANCE), "--overwrite"]
    for name, _, extra in METHODS:
        if cli(["render", *common, *extra, "--out", os.path.join(OUT, name)]) != 0:
            return 2
    vol = load_volume(VDB)
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, FRAMES, *SIZE, azimuth_start=30.0, azimuth_end=390.0, elevation=30.0,
                     distance=DISTANCE)[SHOWN - 1]
    t0 = time.perf_counter()
    ref = reference_gbuffer(vol, cam, ISO, SHOWN - 1)
    t_ref = time.perf_counter() - t0
    ref_combined = Shading()(ref.view_normal, ref.coverage, ref.ao)
    ref_grey = grey_colour(mask_from_coverage(ref.coverage), ref.view_normal, ref.ao)
    os.makedirs(os.path.join(OUT, "reference"), exist_ok=True)
    ref_png = os.path.join(OUT, "reference", frame_name(SHOWN, "png"))
    everywhere = np.ones(ref.shape, bool)
    panels, summary = [], []
    for name, label, _ in METHODS:
        secs = json.load(open(os.path.join(OUT, name, "timings.json")))["median_seconds"]["total"]
        psnr = masked_psnr(exr_colour(os.path.join(OUT, name, frame_name(SHOWN, "exr"))), ref_grey, everywhere)
        png = np.asarray(Image.open(os.path.join(OUT, name, frame_name(SHOWN, "png"))).convert("RGBA"))
        panels.append(labelled(png, [label, f"{secs:.3f} s/frame, colour {psnr:.1f} dB"]))
        summary.append(f"{label} {secs:.3f} s/frame {psnr:.2f} dB")
    ref_u8 = preview_u8(ref_combined)
    write_png(ref_png, ref_u8)
    panels.append(labelled(ref_u8, ["reference: 2x2 samples, 256 AO rays", f"{t_ref:.2f} s"]))
    w, h = SIZE
    grid = Image.new("RGB", (2 * w + 4, 2 * h + 4), (255, 255, 255))
    for i, p in enumerate(panels):
        grid.paste(p, ((i % 2) * (w + 4), (i // 2) * (h + 4)))
    side = os.path.join(OUT, "side_by_side.png")
    with atomic_write(side, ".png") as tmp:
        grid.save(tmp, format="PNG")
    print(f"demo: {side}, frame {SHOWN}: " + "; ".join(summary) + f"; reference {t_ref:.2f} s")
    frames = [Image.open(os.path.join(OUT, "sr_ao", frame_name(i, "png"))).convert("RGB")
              for i in range(1, FRAMES + 1)]
    gif = os.path.join(OUT, "animation.gif")
    with atomic_write(gif, ".gif") as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0)
    print(f"demo: {gif} (--sr ao); outputs in {OUT}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
