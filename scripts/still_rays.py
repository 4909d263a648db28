"""A still (frame 1 of bench_ao.py's 1080p orbit) with more sub-frames and AO rays than the defaults, scored
against bench_ao.py's reference: how far the rays alone take a still towards the reference.

python scripts/still_rays.py engine tooth --out bench/still_rays_1080.json
"""
import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_ao import orbit, reference, shared_volume  # noqa: E402
from isosr_addon.atomic import write_text_atomic  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402

MODES = {"sr ao": SRSettings(sr="ao"), "fast network": SRSettings(model="fast")}
BUDGETS = ((16, 16), (16, 64), (16, 256), (64, 64))   # (sub-frames, AO rays per sample)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("volumes", nargs="+", help="names in ../shared/volumes/manifest.json")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    rows = []
    for name in args.volumes:
        vol, iso = shared_volume(name)
        cams, enc = orbit(vol, (1920, 1080), 32, 1.0)
        ref = reference(vol, name, iso, cams[0], 0, enc)
        for label, base in MODES.items():
            for acc, rays in BUDGETS:
                t0 = time.perf_counter()
                g = SRRenderer(vol, iso, [cams[0]], dataclasses.replace(base, accumulate=acc, ao_rays=rays)).render(
                    0, vector=False).gbuffer
                secs = time.perf_counter() - t0
                m = frame_metrics(enc(g), ref, ssim=False)
                rows.append(dict(volume=name, method=label, accumulate=acc, ao_rays=rays, seconds=round(secs, 3),
                                 colour_psnr=round(float(m["colour_psnr"]), 2), ao_psnr=round(float(m["ao_psnr"]), 2)))
                print(rows[-1], flush=True)
    write_text_atomic(args.out, json.dumps(dict(command="python scripts/still_rays.py " + " ".join(sys.argv[1:]),
                                                size=[1920, 1080], rows=rows), indent=1) + "\n")


if __name__ == "__main__":
    main()
