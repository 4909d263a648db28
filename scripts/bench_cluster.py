"""Chunked renders (`render --cluster`): speed as a user waits for it, and how far chunks stray from a sequential
render. Not in `make test`; writes JSON (and the README's tables with --readme).

Speed: whole processes, files written, warm numba caches: `render` of an N-frame orbit sequentially, then with
`--cluster local:1` and `local:2` (chunks of --chunk frames); wall time per process, frames per second, and the
warm-up frames the chunks re-rendered (from timings.json).
Fidelity (in-process, the same chunks a cluster renders; tests/test_cluster.py shows the cluster's frames equal
them exactly): chunks of --chunk frames with warm-up W in --warmups, and --restart-every = chunk, against the
sequential render (largest |difference| over every pass, share of pixels off by > 1e-3) and against the
reference (2x2 samples, 256 AO rays: colour PSNR over the frames after the first chunk).

    python scripts/bench_cluster.py --out bench/cluster.json --readme README.md
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.bench import reference_gbuffer  # noqa: E402
from isosr_addon.camera import orbit_path, save_camera_path  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.passes import depth_range, network_channels  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def timed_render(volume, iso, camera, out, extra) -> dict:
    cmd = [sys.executable, "-m", "isosr_addon", "render", volume, "--iso", str(iso), "--camera", camera,
           "--out", out, *extra]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    secs = time.perf_counter() - t0
    frames = json.load(open(os.path.join(out, "timings.json")))["frames"]
    warm = sum(f.get("warmup", 0.0) > 0 for f in frames)
    return dict(args=" ".join(extra), seconds=round(secs, 2), frames=len(frames),
                frames_per_second=round(len(frames) / secs, 3), chunks_warmed_up=int(warm))


def speed(args, tmp) -> dict:
    vol = load_volume(args.volume)
    c, r = vol.bounding_sphere()
    w, h = (int(x) for x in args.size.split("x"))
    cams = orbit_path(c, r, args.frames, w, h, azimuth_start=30, azimuth_end=30 + 2.0 * args.frames)
    camera = os.path.join(tmp, "camera.json")
    save_camera_path(camera, cams)
    model = ["--model", args.model]
    timed_render(args.volume, args.iso, camera, os.path.join(tmp, "warm"), [*model, "--end", "2"])  # numba cache
    rows = [dict(method="sequential", **timed_render(args.volume, args.iso, camera, os.path.join(tmp, "seq"), model))]
    for n in (1, 2):
        run = timed_render(args.volume, args.iso, camera, os.path.join(tmp, f"local{n}"),
                           [*model, "--cluster", f"local:{n}", "--chunk", str(args.chunk)])
        rows.append(dict(method=f"local:{n}", **run))
    base = rows[0]["seconds"]
    for row in rows:
        row["speedup"] = round(base / row["seconds"], 3)
    return dict(size=[w, h], frames=args.frames, chunk=args.chunk, warmup=4, model=args.model,
                cores=os.cpu_count(), rows=rows)


def chunked(vol, iso, cams, settings, chunk):
    """Frames as a cluster renders them: a fresh renderer per chunk of `chunk` frames."""
    out = []
    for s in range(0, len(cams), chunk):
        rend = SRRenderer(vol, iso, cams, settings)
        out += [rend.render(i, vector=False) for i in range(s, min(s + chunk, len(cams)))]
    return out


def fidelity(args) -> dict:
    vol = load_volume(args.volume)
    c, r = vol.bounding_sphere()
    w, h = (int(x) for x in args.fidelity_size.split("x"))
    cams = orbit_path(c, r, args.frames, w, h, azimuth_start=30, azimuth_end=30 + 2.0 * args.frames)
    near, far = depth_range(c, r, cams)
    scored = range(args.chunk, args.frames)   # after the first chunk, which every scheme renders alike

    def passes(f):   # Combined and every pass in the network encoding (depth over the path's range, 0..1)
        return [f.combined, *network_channels(f.gbuffer, near, far, with_ao=True)]

    refs = {i: network_channels(reference_gbuffer(vol, cams[i], args.iso, i),
                                near, far, with_ao=True) for i in scored}

    def colour_psnr(frames):
        return round(float(np.mean([frame_metrics(network_channels(frames[i].gbuffer, near, far, with_ao=True),
                                                  refs[i], ssim=False)["colour_psnr"] for i in scored])), 3)

    base = SRSettings(model=args.model)
    rend = SRRenderer(vol, args.iso, cams, base)
    seq = [rend.render(i, vector=False) for i in range(len(cams))]
    rows = [dict(scheme="sequential", colour_psnr=colour_psnr(seq), max_abs_diff=0.0, pixels_off=0.0)]
    for warm in args.warmups:
        frames = chunked(vol, args.iso, cams, SRSettings(model=args.model, warmup=warm), args.chunk)
        d = [np.abs(a - b) for i in scored for a, b in zip(passes(frames[i]), passes(seq[i]))]
        off = np.mean([np.any(np.stack([np.abs(a - b).reshape(h, w, -1).max(-1) if a.ndim == 3 else np.abs(a - b)
                                        for a, b in zip(passes(frames[i]), passes(seq[i]))]) > 1e-3, 0).mean()
                       for i in scored])
        rows.append(dict(scheme=f"chunks of {args.chunk}, warm-up {warm}", colour_psnr=colour_psnr(frames),
                         max_abs_diff=round(float(max(x.max() for x in d)), 6), pixels_off=round(float(off), 6),
                         rerendered=round(warm / args.chunk, 3)))
    restart = SRSettings(model=args.model, restart_every=args.chunk)
    rend = SRRenderer(vol, args.iso, cams, restart)
    rs = [rend.render(i, vector=False) for i in range(len(cams))]
    rc = chunked(vol, args.iso, cams, restart, args.chunk)
    exact = max(float(np.abs(a - b).max()) for i in range(len(cams)) for a, b in zip(passes(rs[i]), passes(rc[i])))
    rows.append(dict(scheme=f"restart every {args.chunk} (sequential and chunks)", colour_psnr=colour_psnr(rs),
                     max_abs_diff=round(exact, 6), pixels_off=0.0 if exact <= 1e-3 else None, rerendered=0.0))
    return dict(size=[w, h], frames=args.frames, chunk=args.chunk, model=args.model, scored_frames=len(scored),
                rows=rows)


def table_speed(s: dict) -> str:
    lines = [f"{s['frames']}-frame orbit at {s['size'][0]}x{s['size'][1]}, {s['model']} network, chunks of "
             f"{s['chunk']} (warm-up {s['warmup']}), {s['cores']} cores, whole processes with files written:", "",
             "| run | seconds | frames/s | vs sequential | chunks that warmed up |", "|---|---|---|---|---|"]
    for r in s["rows"]:
        lines.append(f"| {r['method']} | {r['seconds']:.1f} | {r['frames_per_second']:.2f} | {r['speedup']:.2f}x | "
                     f"{r['chunks_warmed_up']} |")
    return "\n".join(lines)


def table_fidelity(f: dict) -> str:
    lines = [f"{f['frames']}-frame orbit at {f['size'][0]}x{f['size'][1]}, {f['model']} network; differences over "
             f"frames {f['chunk'] + 1}..{f['frames']} against the sequential render, colour PSNR against the "
             f"reference (2x2 samples, 256 AO rays):", "",
             "| scheme | extra frames rendered | max abs difference (any pass) | pixels off by > 1e-3 | "
             "colour PSNR (dB) |", "|---|---|---|---|---|"]
    for r in f["rows"]:
        extra = f"{100 * r['rerendered']:.0f}%" if "rerendered" in r else "-"
        off = "-" if r["pixels_off"] is None else f"{100 * r['pixels_off']:.2f}%"
        lines.append(f"| {r['scheme']} | {extra} | {r['max_abs_diff']:.3g} | {off} | {r['colour_psnr']:.2f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default=os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    ap.add_argument("--iso", type=float, default=135.44)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--chunk", type=int, default=12)
    ap.add_argument("--size", default="1920x1080", help="speed runs")
    ap.add_argument("--fidelity-size", default="480x270")
    ap.add_argument("--warmups", type=lambda t: [int(x) for x in t.split(",")], default=[0, 2, 4, 8, 16])
    ap.add_argument("--model", default="fast")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--out", required=True)
    ap.add_argument("--readme", help="write the tables into this file's <!-- cluster_*:begin/end --> blocks")
    args = ap.parse_args()
    doc = dict(volume=os.path.basename(args.volume), command=" ".join(sys.argv))
    if os.path.exists(args.out):
        doc = dict(json.load(open(args.out)), command=doc["command"])
    doc["fidelity"] = fidelity(args)
    print(table_fidelity(doc["fidelity"]), flush=True)
    write_json_atomic(args.out, doc)
    if not args.skip_speed:
        with tempfile.TemporaryDirectory() as tmp:
            doc["speed"] = speed(args, tmp)
        print(table_speed(doc["speed"]), flush=True)
        write_json_atomic(args.out, doc)
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "cluster_fidelity", table_fidelity(doc["fidelity"]))
        if "speed" in doc:
            replace_block(args.readme, "cluster_speed", table_speed(doc["speed"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
