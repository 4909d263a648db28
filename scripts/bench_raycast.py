"""Ray-caster speed: ms/frame and effective samples/s, with and without brick skipping, and AO cost.

    .venv/bin/python scripts/bench_raycast.py [--volume PATH] [--iso V] [--runs N]

"Effective samples/s" counts the samples a plain march at the same step would take from box entry to the hit
(or the box exit), divided by the wall time: it is what skipping buys over the naive march. The no-skip baseline is
the same kernel with every brick marked as crossing, measured in the same run.
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from isosr_addon import raycast  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_VOLUME = os.path.join(HERE, "..", "..", "shared", "volumes", "engine.vdb")


def median_time(fn, runs):
    fn()  # warm-up (compilation, caches)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--volume", default=DEFAULT_VOLUME)
    ap.add_argument("--iso", type=float, default=72.93)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    vol = load_volume(args.volume)
    centre, radius = vol.bounding_sphere()
    rows = []
    for (w, h) in [(480, 270), (1920, 1080)]:
        cam = orbit_path(centre, radius, 1, w, h, azimuth_start=30.0, elevation=25.0)[0]
        t_skip, g = median_time(lambda: raycast.render_gbuffer(vol, cam, args.iso, step=0.25), args.runs)
        nominal = g.meta["primary_rays"]
        # Baseline: same kernel, no brick marked skippable.
        t_plain, g2 = median_time(lambda: raycast.render_gbuffer(vol, cam, args.iso, step=0.25, skip_empty=False),
                                  args.runs)
        both = g.hit & g2.hit
        same = float(np.abs(g.depth[both] - g2.depth[both]).max()) if both.any() else 0.0
        differ = int((g.hit != g2.hit).sum())  # thin features met by one sampling grid and not the other
        rows.append(dict(size=f"{w}x{h}", ms_skip=1e3 * t_skip, ms_plain=1e3 * t_plain,
                         speedup=t_plain / t_skip, eff_mrays_s=nominal / t_skip / 1e6,
                         plain_mrays_s=nominal / t_plain / 1e6, coverage=float(g.coverage.mean()),
                         max_depth_diff_vs_plain=same, hit_pixels_differing=differ))
    cam = orbit_path(centre, radius, 1, 480, 270, azimuth_start=30.0, elevation=25.0)[0]
    for n in (16, 64, 128):
        t_ao, _ = median_time(lambda: raycast.render_gbuffer(vol, cam, args.iso, step=0.25, ao_samples=n),
                              args.runs)
        rows.append(dict(size="480x270", ao_samples=n, ms_skip=1e3 * t_ao))
    print(f"volume {os.path.basename(args.volume)} iso {args.iso}, step 0.25 voxel, median of {args.runs} runs")
    for r in rows:
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}))
    if args.json:
        write_json_atomic(args.json, rows)


if __name__ == "__main__":
    main()
