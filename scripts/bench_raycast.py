"""Ray-caster speed: ms/frame with and without empty-space skipping, and AO cost.

    .venv/bin/python scripts/bench_raycast.py [--volume PATH] [--iso V] [--runs N] [--json OUT]
    .venv/bin/python scripts/bench_raycast.py --table OUT.json [--before OLD.json ...] [--readme README.md]

The no-skip baseline is the same kernel with no brick and no cell marked skippable, measured in the same run.
--table writes the README block from the JSON; --before adds, per row, the medians of runs of this script in
another checkout (the code before a change), each JSON one whole process, interleaved with this one's.
"""
import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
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
    ap.add_argument("--table", nargs="+", help="JSON files of this script's runs: the README table from them")
    ap.add_argument("--before", nargs="*", default=[], help="with --table: runs of the code before a change")
    ap.add_argument("--readme", help="with --table: write it into this file's <!-- bench_raycast --> block")
    args = ap.parse_args()
    if args.table:
        body = table(args.table, args.before)
        print(body)
        if args.readme:
            from readme_block import replace_block
            replace_block(args.readme, "bench_raycast", body)
        return
    vol = load_volume(args.volume)
    centre, radius = vol.bounding_sphere()
    rows = []
    for (w, h) in [(480, 270), (1920, 1080)]:
        cam = orbit_path(centre, radius, 1, w, h, azimuth_start=30.0, elevation=25.0)[0]
        t_skip, g = median_time(lambda: raycast.render_gbuffer(vol, cam, args.iso, step=0.25), args.runs)
        nominal = g.meta["primary_rays"]
        # Baseline: same kernel, nothing marked skippable.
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
        write_json_atomic(args.json, dict(command=" ".join(["scripts/bench_raycast.py"] + sys.argv[1:]),
                                          volume=os.path.basename(args.volume), iso=args.iso, runs=args.runs,
                                          machine=f"{platform.machine()}, {os.cpu_count()} cores", rows=rows))


def table(paths: list, before: list) -> str:
    """Markdown: per frame size (and AO rays), the median over the runs given of ms with skipping, without, and
    (with `before`) the same medians of the other checkout's runs and the ratio."""
    load = lambda ps: [json.load(open(p)) for p in ps]
    docs, olds = load(paths), load(before)
    key = lambda r: (r["size"], r.get("ao_samples", 0))
    med = lambda ds, k, f: statistics.median(r[f] for d in ds for r in (d["rows"] if isinstance(d, dict) else d)
                                             if key(r) == k and f in r)
    head = docs[0]
    lines = [f"`{head['volume']}` at iso {head['iso']}, 0.25-voxel steps; each figure the median over "
             f"{len(docs)} whole-process runs ({head['runs']} timed renders each, median) of `{head['command']}`"
             + (f", beside {len(olds)} runs of the code before, interleaved" if olds else "") + f"; {head['machine']}.",
             "", "| frame | AO rays | skipping, ms | no skipping, ms | ratio |" + (" before, ms | now vs before |"
                                                                            if olds else ""),
             "|---" * (7 if olds else 5) + "|"]
    for r in head["rows"]:
        k = key(r)
        now = med(docs, k, "ms_skip")
        plain = f"{med(docs, k, 'ms_plain'):.0f}" if "ms_plain" in r else "-"
        ratio = f"{med(docs, k, 'ms_plain') / now:.1f}x" if "ms_plain" in r else "-"
        row = f"| {k[0]} | {k[1] or '-'} | {now:.0f} | {plain} | {ratio} |"
        if olds:
            old = med(olds, k, "ms_skip")
            row += f" {old:.0f} | {old / now:.2f}x faster |"
        lines.append(row)
    return "\n".join(lines)


if __name__ == "__main__":
    main()
