"""A still (frame 1 of bench_ao.py's 1080p orbit) with more sub-frames and AO rays than the defaults, scored
against bench_ao.py's reference: how far the rays alone take a still towards the reference.

python scripts/still_rays.py engine tooth --out bench/still_rays_1080.json
python scripts/still_rays.py engine --modes "sr ao" --budgets 16x256 --ssaa 2 --edge-ssaa 4 --out X.json
python scripts/still_rays.py --table bench/still_rays_1080.json --readme README.md --tag still_rays   # its table
"""
import argparse
import dataclasses
import json
import os
import shlex
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_ao import orbit, reference, shared_volume  # noqa: E402
from isosr_addon.atomic import write_text_atomic  # noqa: E402
from isosr_addon.bench import reference_gbuffer  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402

MODES = {"sr ao": SRSettings(sr="ao"), "fast network": SRSettings(model="fast")}
# the classical baseline: the reference's own recipe (a full-size ray-cast, --ssaa samples, AO rays a pixel shared by
# its sub-samples) at fewer rays, seeded apart from the reference; its sub-frames are 1 whatever the budget says
RAYCAST = "raycast"
RAYCAST_SEED = 4242
BUDGETS = ((16, 16), (16, 64), (16, 256), (64, 64))   # (sub-frames, AO rays per sample)


FLOOR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench",
                     "reference_noise_1080.json")


def table(doc: dict, floor: dict) -> str:
    """The markdown table of a JSON this script wrote, each row beside its volume's reference seed-to-seed colour
    (reference_noise.py's JSON, `floor`)."""
    seeds = {v["volume"]: v["colour"] for v in floor["volumes"]}
    ref_s = doc.get("reference_seconds", {})
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, frame 1 of bench_ao's orbit alone, `{doc['command']}`; colour "
             f"and AO PSNR (dB) against bench_ao's reference (2x2 samples, 256 AO rays), seconds in-process (the "
             f"first row of a run includes compiling). Below the floor: under the reference's colour against a "
             f"second seed of itself (`{floor['command']}`, frames {', '.join(map(str, floor['frames']))}); the "
             f"network issue asks a still within 1.5 dB of the reference." + (
                 " `raycast`: the reference's own recipe with fewer rays (AO rays a pixel, shared by its sub-samples; "
                 "one sub-frame), seeded apart from it: the classical baseline." if any(
                     r["method"] == RAYCAST for r in doc["rows"]) else "") + (
                 " x reference: the seconds over the reference's own render of that still, timed in the same run "
                 "(`--time-reference`)." if ref_s else ""), "",
             "| volume | mode | sub-frames x AO rays | geometry | s |" + (" x reference |" if ref_s else "") +
             " colour | AO | below the floor |",
             "|---|---|---|---|---|" + ("---|" if ref_s else "") + "---|---|---|"]
    for r in doc["rows"]:
        below = f"{seeds[r['volume']] - r['colour_psnr']:.2f}" if r["volume"] in seeds else "-"
        geometry = f"{r.get('ssaa', 1)}x{r.get('ssaa', 1)}, edges {r.get('edge_ssaa', 2)}x{r.get('edge_ssaa', 2)}"
        ratio = (f" {r['seconds'] / ref_s[r['volume']]:.2f} |" if r["volume"] in ref_s else " - |") if ref_s else ""
        lines.append(f"| {r['volume']} | {r['method']} | {r['accumulate']} x {r['ao_rays']} | {geometry} | "
                     f"{r['seconds']:.1f} |{ratio} {r['colour_psnr']:.2f} | {r['ao_psnr']:.2f} | {below} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("volumes", nargs="*", help="names in ../shared/volumes/manifest.json")
    ap.add_argument("--modes", default=";".join(MODES), help="semicolon-separated subset of " + ", ".join(MODES) +
                    f", {RAYCAST} (a ray-cast with the AO rays a pixel, the classical baseline)")
    ap.add_argument("--budgets", default=",".join(f"{a}x{r}" for a, r in BUDGETS),
                    help="comma-separated SUBFRAMESxRAYS (default %(default)s)")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--floor", default=FLOOR, help="with --table: reference_noise.py's JSON of the same size "
                                                   "(default %(default)s)")
    ap.add_argument("--ssaa", type=int, default=1, help="geometry samples per axis (default 1)")
    ap.add_argument("--edge-ssaa", type=int, default=SRSettings().edge_ssaa, help="the edge pass's (default "
                                                                                 "%(default)s)")
    ap.add_argument("--time-reference", action="store_true",
                    help="also time the reference's own render of each volume's still (in-process, after its rows)")
    ap.add_argument("--out")
    ap.add_argument("--table", help="print the markdown table of a JSON this script wrote (several, comma-separated: "
                                    "one table of their rows)")
    ap.add_argument("--readme", help="with --table: write it into this file's <!-- TAG:begin/end --> block")
    ap.add_argument("--tag", default="still_rays")
    args = ap.parse_args()
    if args.table:
        docs = []
        for path in args.table.split(","):
            with open(path) as f:
                docs.append(json.load(f))
        doc = dict(docs[0], command="`; `".join(d["command"] for d in docs), rows=[r for d in docs for r in d["rows"]],
                   reference_seconds={k: v for d in docs for k, v in d.get("reference_seconds", {}).items()})
        with open(args.floor) as g:
            text = table(doc, json.load(g))
        print(text)
        if args.readme:
            from readme_block import replace_block
            replace_block(args.readme, args.tag, text)
        return
    if not args.volumes or not args.out:
        ap.error("give the volumes and --out (or --table)")
    size = tuple(int(x) for x in args.size.split("x"))
    rows, ref_seconds = [], {}
    for name in args.volumes:
        vol, iso = shared_volume(name)
        cams, enc = orbit(vol, size, 32, 1.0)
        ref = reference(vol, name, iso, cams[0], 0, enc)
        for label in args.modes.split(";"):
            for acc, rays in (tuple(int(x) for x in b.split("x")) for b in args.budgets.split(",")):
                t0 = time.perf_counter()
                if label == RAYCAST:
                    acc = 1
                    g = render_gbuffer(vol, cams[0], iso, ssaa=args.ssaa, ao_samples=rays, seed=RAYCAST_SEED,
                                       edge_ssaa=args.edge_ssaa if args.edge_ssaa > args.ssaa else 0)
                else:
                    settings = dataclasses.replace(MODES[label], accumulate=acc, ao_rays=rays, ssaa=args.ssaa,
                                                   edge_ssaa=args.edge_ssaa)
                    g = SRRenderer(vol, iso, [cams[0]], settings).render(0, vector=False).gbuffer
                secs = time.perf_counter() - t0
                m = frame_metrics(enc(g), ref, ssim=False)
                rows.append(dict(volume=name, method=label, accumulate=acc, ao_rays=rays, ssaa=args.ssaa,
                                 edge_ssaa=args.edge_ssaa, seconds=round(secs, 3),
                                 colour_psnr=round(float(m["colour_psnr"]), 2), ao_psnr=round(float(m["ao_psnr"]), 2)))
                print(rows[-1], flush=True)
        if args.time_reference:   # (its kernels compiled by now: the rows ran them)
            t0 = time.perf_counter()
            reference_gbuffer(vol, cams[0], iso, 0)
            ref_seconds[name] = round(time.perf_counter() - t0, 3)
            print(name, "reference", ref_seconds[name], "s", flush=True)
    doc = dict(command="python scripts/still_rays.py " + shlex.join(sys.argv[1:]), size=list(size), rows=rows)
    if ref_seconds:
        doc["reference_seconds"] = ref_seconds
    write_text_atomic(args.out, json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
