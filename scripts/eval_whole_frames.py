"""Whole-frame check of the shipped networks on held-out volumes (the validation set is crops; users render
whole frames): frame 2 of an orbit at 320x240 (LR 80x60), the network fed frame 1's output warped, against the
ray-caster at 2x2 samples with 128 AO rays; bilinear gets LR AO with 64 rays. Prints PSNRs per method.

    python scripts/eval_whole_frames.py
"""
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon import sr  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.flow import screen_flow  # noqa: E402
from isosr_addon.gbuffer import centre_depth  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.passes import depth_range, network_channels  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402

CASES = [("demo_data/vtk_nut.vdb", 135.44, None), ("demo_data/vtk_nut.vdb", 135.44, 1.6),
         ("../shared/volumes/engine.vdb", 72.93, None), ("../shared/volumes/engine.vdb", 72.93, 1.5)]


def main():
    for name, iso, dist in CASES:
        path = os.path.normpath(os.path.join(ROOT, name))
        if not os.path.exists(path):
            print(f"skipped {name} (not found)")
            continue
        vol = load_volume(path)
        c, r = vol.bounding_sphere()
        cams = orbit_path(c, r, 24, 80, 60, elevation=35.0, distance=dist)
        near, far = depth_range(c, r, cams)
        lrs = [render_gbuffer(vol, cam, iso, ao_samples=64) for cam in cams[:2]]
        flow = np.moveaxis(screen_flow(lrs[1].position, lrs[1].coverage, cams[1], cams[0],
                                       centre_depth(vol, cams[1])), -1, 0)
        gt = network_channels(render_gbuffer(vol, cams[1].crop(0, 0, 80, 60, scale=4), iso, ssaa=2,
                                             ao_samples=128), near, far, with_ao=True)
        lr = [network_channels(g, near, far) for g in lrs]
        preds = {"bilinear": sr.upscale_passes(lr[1], lrs[1].ao, 4, "bilinear")}
        for m in ("fast",):   # (the quality network is no longer shipped)
            model = sr.SRModel(m)
            first = model.run(lr[0], np.zeros((6, 240, 320), np.float32))
            preds[m] = model.run(lr[1], sr.warp_previous_lr(first, flow, 4))
        for m, p in preds.items():
            fm = frame_metrics(p, gt)
            print(f"{os.path.basename(name)} distance {dist or 'framing'} {m:9s} " + " ".join(
                f"{k} {fm[k]:.2f}" for k in ("normal_psnr", "depth_psnr", "ao_psnr", "colour_psnr", "mask_psnr")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
