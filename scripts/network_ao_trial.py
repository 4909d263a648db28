"""Ad hoc trial, kept for its command: can a geometry network's AO gain from jittered samples accumulated over
frames, filtered on the network's geometry as `--sr ao` filters them on the exact one?

Per frame, the LR camera is shifted by the jitter phase (aosr.jitter_order) so that its pixel centres are exact HR
pixel centres; its ray-cast with `rays` AO rays gives one exact sample per block, kept as points
(aosr.SampleHistory) and filtered by aosr.filter_frame on the network's HR geometry (no refinement: its extra
samples need the exact geometry). Scored against bench_ao's reference, with the bilinear upsampling of unjittered
LR AO (`--network-ao rays`) and the network's geometry shaded with the reference's AO beside it. On a
training volume (tuning on the held-out ones is not allowed):

    python scripts/network_ao_trial.py --volume niivue_ct_head --out bench/network_ao_trial_640.json
"""
import argparse
import dataclasses
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from bench_ao import orbit, reference, shared_volume  # noqa: E402
from isosr_addon import aosr  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings, jittered_lr_camera  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402

FILTERS = {   # tangent-plane tolerance (footprints) and reprojection normal test of the kept samples
    "plane_tol 2 (--sr ao's)": aosr.FilterSettings(refine_spread=0.0),
    "plane_tol 8": aosr.FilterSettings(refine_spread=0.0, plane_tol=8.0),
    "plane_tol 8, normal 0.5": aosr.FilterSettings(refine_spread=0.0, plane_tol=8.0, reproject_normal=0.5),
    "plane_tol 32, normal 0.5": aosr.FilterSettings(refine_spread=0.0, plane_tol=32.0, reproject_normal=0.5),
}


def jittered_samples(vol, iso, cam, i: int, factor: int, rays: int):
    """(SurfacePoints, AO) of frame i: the LR ray-cast shifted so each LR pixel centre is the HR pixel of jitter
    phase i in its block (exact hit points, `rays` AO rays, seed i)."""
    jc, dy, dx = jittered_lr_camera(cam, factor, i)
    g = render_gbuffer(vol, jc, iso, ao_samples=rays, seed=i)
    r, c = np.nonzero(g.coverage > 0)
    keep = (r * factor + dy < cam.height) & (c * factor + dx < cam.width)
    r, c = r[keep], c[keep]
    return aosr.SurfacePoints(g.position[r, c], g.normal[r, c], g.surface[r, c]), g.ao[r, c]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default="niivue_ct_head")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--scored", default="17,20,23", help="frame numbers scored (1-based)")
    ap.add_argument("--rays", type=int, default=16)
    ap.add_argument("--model", default="fast")
    ap.add_argument("--out")
    args = ap.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    scored = [int(x) - 1 for x in args.scored.split(",")]
    vol, iso = shared_volume(args.volume)
    cams, enc = orbit(vol, size, args.frames, 1.0)
    ref = {i: reference(vol, args.volume, iso, cams[i], i, enc) for i in scored}
    settings = SRSettings(model=args.model, network_ao="rays", ao_rays=args.rays)
    ren = SRRenderer(vol, iso, cams, settings)
    history = {k: aosr.SampleHistory() for k in FILTERS}
    scores = {k: [] for k in ("rays (bilinear upsampling)", "reference AO", *FILTERS)}
    for i in range(args.frames):
        g = ren.render(i, vector=True).gbuffer   # (vector: the world positions the filter needs)
        pts, ao = jittered_samples(vol, iso, cams[i], i, settings.factor, args.rays)
        outs = {"rays (bilinear upsampling)": enc(g)}
        outs["reference AO"] = np.concatenate([outs["rays (bilinear upsampling)"][:5], ref[i][5:6]]) if i in ref else None
        for k, fs in FILTERS.items():
            a, history[k], _ = aosr.filter_frame(g, cams[i], history[k], pts, ao, settings.factor, fs, None)
            outs[k] = enc(dataclasses.replace(g, ao=a)) if i in ref else None
        if i in ref:
            for k in scores:
                scores[k].append(frame_metrics(outs[k], ref[i], ssim=False))
    rows = [dict(method=k, **{m: round(float(np.mean([s[m] for s in v])), 3)
                              for m in ("normal_psnr", "ao_psnr", "colour_psnr")}) for k, v in scores.items()]
    for r in rows:
        print(f"{r['method']}: AO {r['ao_psnr']:.2f} dB, colour {r['colour_psnr']:.2f} dB")
    if args.out:
        write_json_atomic(args.out, dict(command=" ".join(sys.argv), volume=args.volume, size=list(size),
                                         frames=args.frames, scored_frames=[i + 1 for i in scored],
                                         model=args.model, rays=args.rays, rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
