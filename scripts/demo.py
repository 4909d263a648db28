"""`make demo`: the main job on the shipped sample volume (held out of training).

Renders a 24-frame orbit at 480x270 through the fast network (LR 120x68), the same frames with bilinear
upscaling, and the full-resolution reference (2x2 samples, 256 AO rays) of one frame; writes under out/demo/:
fast/, bilinear/ (EXR + PNG + timings.json), reference/, side_by_side.png (bilinear | network | reference of
frame 12, with the seconds each took) and animation.gif (network frames; needs Pillow, skipped otherwise).
"""
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import atomic_write  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.cli import main as cli  # noqa: E402
from isosr_addon.gbuffer import preview_rgba  # noqa: E402
from isosr_addon.pipeline import Shading  # noqa: E402
from isosr_addon.pngio import write_png  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402

VDB = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
ISO = 135.44
SIZE = (480, 270)
FRAMES = 24
SHOWN = 12
OUT = os.path.join(ROOT, "out", "demo")


def read_png(path):
    from zlib import decompress
    import struct
    data = open(path, "rb").read()
    w, h = struct.unpack(">II", data[16:24])
    idat, pos = b"", 8
    while pos < len(data):
        n, = struct.unpack(">I", data[pos:pos + 4])
        if data[pos + 4:pos + 8] == b"IDAT":
            idat += data[pos + 8:pos + 8 + n]
        pos += 12 + n
    raw = np.frombuffer(decompress(idat), np.uint8).reshape(h, 1 + 4 * w)
    assert not raw[:, 0].any(), "demo PNGs are written unfiltered"
    return raw[:, 1:].reshape(h, w, 4).astype(np.float32) / 255


def main():
    common = [VDB, "--iso", str(ISO), "--size", f"{SIZE[0]}x{SIZE[1]}", "--frames", str(FRAMES),
              "--elevation", "30", "--overwrite"]
    for name, extra in (("fast", ["--model", "fast"]), ("bilinear", ["--upscale", "bilinear"])):
        if cli(["render", *common, *extra, "--out", os.path.join(OUT, name)]) != 0:
            return 2
    vol = load_volume(VDB)
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, FRAMES, *SIZE, azimuth_start=30.0, azimuth_end=390.0, elevation=30.0)[SHOWN - 1]
    t0 = time.perf_counter()
    ref = render_gbuffer(vol, cam, ISO, ssaa=2, ao_samples=256, seed=SHOWN - 1)
    t_ref = time.perf_counter() - t0
    os.makedirs(os.path.join(OUT, "reference"), exist_ok=True)
    ref_png = os.path.join(OUT, "reference", f"{SHOWN:04d}.png")
    write_png(ref_png, preview_rgba(Shading()(ref.view_normal, ref.coverage, ref.ao)))
    secs = {n: json.load(open(os.path.join(OUT, n, "timings.json")))["median_seconds"]["total"]
            for n in ("bilinear", "fast")}
    panels = [read_png(os.path.join(OUT, "bilinear", f"{SHOWN:04d}.png")),
              read_png(os.path.join(OUT, "fast", f"{SHOWN:04d}.png")), read_png(ref_png)]
    gap = np.ones((SIZE[1], 4, 4), np.float32)
    write_png(os.path.join(OUT, "side_by_side.png"), np.concatenate([panels[0], gap, panels[1], gap, panels[2]], 1))
    print(f"demo: side_by_side.png = bilinear ({secs['bilinear']:.3f} s/frame) | fast network "
          f"({secs['fast']:.3f} s/frame) | reference ({t_ref:.2f} s, 2x2 samples, 256 AO rays), frame {SHOWN}")
    try:
        from PIL import Image
    except ImportError:
        print("demo: Pillow is not installed, no animation.gif (PNG frames are in out/demo/fast/)")
    else:
        frames = [Image.fromarray((read_png(os.path.join(OUT, "fast", f"{i:04d}.png"))[..., :3] * 255 + 0.5)
                                  .astype(np.uint8)) for i in range(1, FRAMES + 1)]
        gif = os.path.join(OUT, "animation.gif")
        with atomic_write(gif, ".gif") as tmp:
            frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=80, loop=0)
        print(f"demo: {gif}")
    print(f"demo: outputs in {OUT}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
