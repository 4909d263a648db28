"""Where 1-sample geometry's colour error lies, and what edge supersampling (raycast.edge_map) recovers: on one
frame of bench_ao's orbit per volume, the 1-sample ray-cast and the edge-supersampled one, each shaded with the
reference's AO (so only the geometry differs) and scored against the reference (2x2 spp, 256 AO rays). Per
volume: the share of the frame that edge_map marks, the share of the 1-sample colour error on those pixels, the
colour PSNR of both, and the seconds of each ray-cast (median of 3). Training volumes by default (the edge
thresholds were chosen on them). Writes JSON.

    python scripts/edge_pixels.py --out bench/edge_pixels_1080.json
"""
import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_ao  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.metrics import colour, psnr  # noqa: E402
from isosr_addon.raycast import EDGE_CREASE_COS, EDGE_PLANE_TOL, edge_map, render_gbuffer  # noqa: E402


def evaluate(name: str, size, frame: int, k: int) -> dict:
    vol, iso = bench_ao.shared_volume(name)
    cams, enc = bench_ao.orbit(vol, size, 32, 1.0)
    cam = cams[frame]
    ref = bench_ao.reference(vol, name, iso, cam, frame, enc)
    out, secs = {}, {}
    for label, edge in (("one_sample", 0), ("edge_supersampled", k)):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            g = render_gbuffer(vol, cam, iso, edge_ssaa=edge)
            times.append(time.perf_counter() - t0)
        e = enc(g)
        e[5] = ref[5]   # the reference's AO: only the geometry differs
        out[label], secs[label] = (g, (colour(e) - colour(ref)) ** 2), float(np.median(times))
    g, err = out["one_sample"]
    marked = edge_map(g.coverage, g.surface, g.position, g.normal, g.depth, cam, k) > 0
    return dict(volume=name, iso=iso, frame=frame + 1, edge_fraction=round(float(marked.mean()), 5),
                covered_fraction=round(float((g.coverage > 0).mean()), 5),
                error_share_on_edges=round(float(err[marked].sum() / max(err.sum(), 1e-30)), 4),
                colour_psnr_one_sample=round(psnr(float(err.mean())), 2),
                colour_psnr_edge_supersampled=round(psnr(float(out["edge_supersampled"][1].mean())), 2),
                seconds_one_sample=round(secs["one_sample"], 4),
                seconds_edge_supersampled=round(secs["edge_supersampled"], 4))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frame", type=int, default=21, help="frame number of bench_ao's orbit (default 21)")
    ap.add_argument("--edge-ssaa", type=int, default=2)
    ap.add_argument("--volumes", default="vtk_bolt,aneurism,niivue_ct_head")
    ap.add_argument("--out")
    args = ap.parse_args()
    size = tuple(int(x) for x in args.size.split("x"))
    doc = dict(command="python scripts/edge_pixels.py " + " ".join(sys.argv[1:]), size=list(size),
               edge_ssaa=args.edge_ssaa, plane_tol=EDGE_PLANE_TOL, crease_cos=EDGE_CREASE_COS,
               machine=f"{platform.machine()}, {os.cpu_count()} cores", volumes=[])
    for name in args.volumes.split(","):
        doc["volumes"].append(evaluate(name, size, args.frame - 1, args.edge_ssaa))
        print(doc["volumes"][-1], flush=True)
        if args.out:
            write_json_atomic(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
