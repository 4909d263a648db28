"""The `--sr ao` filter's settings (aosr.FilterSettings) and AO rays, measured on training volumes only (the
bench's held-out volumes stay unseen by the choice): bench_ao's orbit, whole frames, every variant rendering in
lockstep, scored (frame_metrics) on frames 17+ against the cached reference (2x2 spp, 256 AO rays).

    python scripts/tune_aosr.py --out bench/aosr_tuning_1080.json [--size 1920x1080] [--volumes a,b,c]
    python scripts/tune_aosr.py --table bench/aosr_tuning_1080.json --readme README.md [--tag aosr_tuning]
"""
import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from bench_ao import KEYS, orbit, reference, shared_volume  # noqa: E402
from isosr_addon.aosr import FilterSettings  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.training.dataset import VALIDATION_VOLUMES  # noqa: E402

BASE = SRSettings(sr="ao")
F = FilterSettings()


def variants() -> dict:
    """name -> SRSettings: the default, then one change at a time."""
    v = {"default": BASE}
    for field, values in (("history", (8, 16, 64)), ("sigma", (0.25, 0.5, 0.6, 0.8, 1.0)), ("truncate", (1.0, 2.0)),
                          ("plane_tol", (1.0, 4.0)), ("refine_spread", (0.0, 0.005, 0.02, 0.04)),
                          ("refine_budget", (0.25, 1.0)), ("normal_fit", (None, 0.02, 0.2))):
        for x in values:
            v[f"{field} {'off' if x is None else format(x, 'g')}"] = \
                dataclasses.replace(BASE, ao_filter=dataclasses.replace(F, **{field: x}))
    for k in (4, 8, 32):
        v[f"ao_rays {k}"] = dataclasses.replace(BASE, ao_rays=k)
    v["1/2 size"] = dataclasses.replace(BASE, factor=2)
    for k in (0, 2):
        v[f"edge_ssaa {k}"] = dataclasses.replace(BASE, edge_ssaa=k)
    v["edge_points off"] = dataclasses.replace(BASE, ao_filter=dataclasses.replace(F, edge_points=False))
    return v


def evaluate(name: str, size, frames: int, scored: list[int], chosen: dict, log) -> dict:
    vol, iso = shared_volume(name)
    cams, enc = orbit(vol, size, frames, 1.0)
    ref = {i: reference(vol, name, iso, cams[i], i, enc) for i in scored}
    rends = {m: SRRenderer(vol, iso, cams, s) for m, s in chosen.items()}
    ts = {m: [] for m in rends}
    per = {m: [] for m in rends}
    for i in range(frames):   # lockstep, as bench_ao: the machine's drift reaches every variant alike
        for m, rend in rends.items():
            t0 = time.perf_counter()
            g = rend.render(i, vector=False).gbuffer
            ts[m].append(time.perf_counter() - t0)
            if i in ref:
                per[m].append(frame_metrics(enc(g), ref[i], ssim=False))
    rows = []
    for m in rends:
        scores = {k: round(float(np.mean([p[k] for p in per[m]])), 3) for k in KEYS if k != "colour_ssim"}
        rows.append(dict(variant=m, seconds_per_frame=round(float(np.median(ts[m])), 4), metrics_17_on=scores))
        log(f"{name} {m}: {rows[-1]['seconds_per_frame']:.3f} s, AO {scores['ao_psnr']:.2f}, "
            f"colour {scores['colour_psnr']:.2f}")
    return dict(volume=name, iso=iso, rows=rows)


def table(doc: dict) -> str:
    """Markdown: per variant, the mean over volumes of AO and colour PSNR (17+) and time, against the default."""
    names = [r["variant"] for r in doc["volumes"][0]["rows"]]
    base = {v["volume"]: {r["variant"]: r for r in v["rows"]}["default"] for v in doc["volumes"]}
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, bench_ao's {doc['frames']}-frame orbit, frames 17+, training volumes "
             f"{', '.join(v['volume'] for v in doc['volumes'])}; {doc['machine']}. `default`: the settings of the "
             f"run's code ({doc.get('default', 'see the command')}); each row changes what it names.", "",
             "| variant | AO PSNR vs default (mean, min..max over volumes) | colour PSNR vs default | time vs default |",
             "|---|---|---|---|"]
    for n in names:
        d_ao, d_c, d_t = [], [], []
        for v in doc["volumes"]:
            r, b = {r["variant"]: r for r in v["rows"]}[n], base[v["volume"]]
            d_ao.append(r["metrics_17_on"]["ao_psnr"] - b["metrics_17_on"]["ao_psnr"])
            d_c.append(r["metrics_17_on"]["colour_psnr"] - b["metrics_17_on"]["colour_psnr"])
            d_t.append(r["seconds_per_frame"] / b["seconds_per_frame"])
        lines.append(f"| {n} | {np.mean(d_ao):+.2f} ({min(d_ao):+.2f}..{max(d_ao):+.2f}) | {np.mean(d_c):+.2f} | "
                     f"{np.mean(d_t):.2f}x |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--scored", default="17,21,25,29,32")
    ap.add_argument("--volumes", default="vtk_bolt,aneurism,niivue_ct_head")
    ap.add_argument("--variants", help="semicolon-separated variant names (default all)")
    ap.add_argument("--out")
    ap.add_argument("--table", metavar="JSON", help="only print (and with --readme write) the table of a run")
    ap.add_argument("--readme", help="with --table: write it into this file's <!-- TAG:begin/end --> block")
    ap.add_argument("--tag", default="aosr_tuning")
    a = ap.parse_args()
    if a.table:
        doc = json.load(open(a.table))
        if a.readme:
            from readme_block import replace_block
            replace_block(a.readme, a.tag, table(doc))
        print(table(doc))
        return 0
    names = a.volumes.split(",")
    held_out = [n for n in names if n in VALIDATION_VOLUMES]
    if held_out:
        raise SystemExit(f"tune_aosr: {', '.join(held_out)} held out for the bench: tune on training volumes")
    size = tuple(int(x) for x in a.size.split("x"))
    scored = [int(x) - 1 for x in a.scored.split(",")]
    chosen = variants()
    if a.variants:
        unknown = [k for k in a.variants.split(";") if k not in chosen]
        if unknown:
            ap.error(f"unknown variant(s) {', '.join(map(repr, unknown))}; the variants are: {'; '.join(chosen)}")
        chosen = {k: chosen[k] for k in ["default", *a.variants.split(";")]}
    doc = dict(command="python scripts/tune_aosr.py " + " ".join(sys.argv[1:]), size=list(size), frames=a.frames,
               default=f"{BASE.ao_rays} rays, edge_ssaa {BASE.edge_ssaa}, {F}",
               scored_frames=scored, machine=f"{platform.machine()}, {os.cpu_count()} cores", volumes=[])
    for n in names:
        doc["volumes"].append(evaluate(n, size, a.frames, scored, chosen, lambda s: print(s, flush=True)))
        if a.out:
            write_json_atomic(a.out, doc)
    print(table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
