"""Soak test (not in `make test`): a long render through one SRRenderer, as a long animation would run it.

For each camera path (a slow orbit, a still camera): `--frames` frames at `--size` through the chosen method;
resident memory (VmRSS) sampled every frame, every frame checked for non-finite values, colour PSNR against the
reference (2x2 spp, 256 AO rays) at frames 50 and the last. Writes JSON.

    python scripts/soak.py [--frames 1000] [--size 480x270] [--model fast | --sr ao] --out bench/soak.json
"""
import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.bench import reference_gbuffer  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.passes import depth_range, network_channels  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def soak(vol, iso, cams, settings, checks) -> dict:
    near, far = depth_range(*vol.bounding_sphere(), cams)
    rend = SRRenderer(vol, iso, cams, settings)
    rss, bad, psnr, t0 = [], 0, {}, time.perf_counter()

    def colour_psnr(f, ref):
        return round(frame_metrics(network_channels(f.gbuffer, near, far, with_ao=True), ref,
                                   ssim=False)["colour_psnr"], 3)

    for i in range(len(cams)):
        f = rend.render(i, vector=False)
        bad += int(not (np.isfinite(f.combined).all() and np.isfinite(f.gbuffer.depth).all()))
        rss.append(rss_mb())
        if i + 1 in checks:
            ref = network_channels(reference_gbuffer(vol, cams[i], iso, i), near, far,
                                   with_ao=True)
            psnr[i + 1] = colour_psnr(f, ref)
    # drift at the same view: the last frame after the whole run against the same frame rendered fresh (a new
    # renderer warming up its 4 frames), both against the reference
    fresh = colour_psnr(SRRenderer(vol, iso, cams, settings).render(len(cams) - 1, vector=False), ref)
    first = checks[0]
    half = first + (len(cams) - first) // 2   # peaks of the two halves after `first`: growth shows past noise
    peaks = [round(max(rss[first - 1:half]), 1), round(max(rss[half:]), 1)] if len(cams) - first >= 2 else None
    return dict(frames=len(cams), seconds=round(time.perf_counter() - t0, 1), nonfinite_frames=bad,
                rss_mb_at={str(k): round(rss[k - 1], 1) for k in (first, len(cams))},
                rss_growth=round(rss[-1] / rss[first - 1] - 1, 4), rss_peak_mb_halves=peaks,
                rss_mb_every_10=[round(x, 1) for x in rss[9::10]], colour_psnr_at=psnr,
                colour_psnr_change_db=round(psnr[len(cams)] - psnr[first], 3), colour_psnr_last_fresh=fresh,
                drift_db=round(psnr[len(cams)] - fresh, 3))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default=os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    ap.add_argument("--iso", type=float, default=135.44)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--model", default="fast")
    ap.add_argument("--sr", default="geometry", choices=("geometry", "ao"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--readme", help="write the table into this file's <!-- soak:begin/end --> block")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    vol = load_volume(args.volume)
    c, r = vol.bounding_sphere()
    settings = SRSettings(model=args.model, sr=args.sr)
    n = args.frames
    paths = {"slow orbit": orbit_path(c, r, n, w, h, azimuth_start=30, azimuth_end=30 + 360.0 * (n - 1) / n),
             "still camera": orbit_path(c, r, 1, w, h, azimuth_start=30)[0:1] * n}
    doc = dict(volume=os.path.basename(args.volume), size=[w, h], method=args.sr if args.sr == "ao" else args.model,
               command=" ".join(sys.argv), paths={})
    for name, cams in paths.items():
        doc["paths"][name] = soak(vol, args.iso, cams, settings, checks=[min(50, n), n])
        print(name, doc["paths"][name], flush=True)
        write_json_atomic(args.out, doc)
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "soak", table(doc))
    return 0


def table(doc: dict) -> str:
    lines = [f"{doc['volume']}, {doc['size'][0]}x{doc['size'][1]}, {doc['method']}:", "",
             "| camera path | frames | s | RSS at 50 / last (MiB) | RSS growth | peak RSS, 1st / 2nd half after 50 (MiB) "
             "| colour PSNR at 50 / last (dB) | last frame, rendered fresh (dB) | drift (dB) | non-finite frames |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, p in doc["paths"].items():
        r, c = list(p["rss_mb_at"].values()), list(p["colour_psnr_at"].values())
        peaks = " / ".join(f"{x:.0f}" for x in p["rss_peak_mb_halves"]) if p.get("rss_peak_mb_halves") else ""
        lines.append(f"| {name} | {p['frames']} | {p['seconds']:.0f} | {r[0]:.0f} / {r[1]:.0f} | "
                     f"{100 * p['rss_growth']:.1f}% | {peaks} | {c[0]:.2f} / {c[1]:.2f} | "
                     f"{p['colour_psnr_last_fresh']:.2f} | "
                     f"{p['drift_db']:+.2f} | {p['nonfinite_frames']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
