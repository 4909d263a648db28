"""How much better than `--sr ao` can any AO upscaler score on 1-spp geometry? On bench_ao's frames (same
volumes, orbit, reference and encoding), per scored frame: the reference's own noise (a second reference with
other seeds), the 1-spp floor (1-spp geometry with `--rays` AO rays a pixel: the AO an exact 1-spp upscaler
would output, as the reference's 2x2 sub-pixels see more than one point of the pixel; the room is measured to it
less its own rays' noise, floor_noise), and the AO PSNR of the temporal bilateral (`--sr ao`, at its default AO
rays unless --bilateral-rays) and of ray-casting 64 rays, against the reference and against the floor frame, and
the colour (shaded frame) PSNR of each against the reference: how much colour exact AO could still add. With
--edge-ssaa K the geometry of all three is the edge-supersampled one (`--sr ao`'s default is 2). Writes JSON;
with --readme the table goes into README.md's <!-- ao_floor --> block.

    python scripts/ao_floor.py --out bench/ao_floor_1080.json --readme README.md
    python scripts/ao_floor.py --table bench/ao_floor_1080.json --readme README.md   # the table only
    python scripts/ao_floor.py --edge-ssaa 2 --out bench/ao_floor_1080_edge.json --readme README.md --tag ao_floor_edge
"""
import argparse
import json
import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_ao  # noqa: E402
from readme_block import add_table_args, emit_table  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.bench import raycast_gbuffer  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.training.dataset import VALIDATION_VOLUMES  # noqa: E402

TARGET_DB = 1.5          # issue 10: the AO network over the bilateral, AO
TARGET_COLOUR_DB = 1.0   # and colour


def floor_noise(vol, name: str, iso: float, cam, i: int, rays: int, enc, edge_ssaa: int, floor) -> float:
    """The floor frame's own AO noise: its MSE against exact AO over the covered pixels, half that between it and
    a floor of other seeds (the AO rays' lattice makes noise fall faster than 1 / rays, 137x from 64 to 1024 rays
    on tests/test_bench.py's ball on a slab, so no 1 / rays rule from fewer rays can stand in for it)."""
    other = bench_ao.floor(vol, name, iso, cam, i, rays, enc, edge_ssaa, second=True)
    return 0.5 * mse(psnrs(other, floor)[0])


def mse(db: float) -> float:
    """The MSE of a PSNR (peak 1)."""
    return 10.0 ** (-db / 10.0)


def second_reference(vol, name: str, iso: float, cam, i: int, enc) -> np.ndarray:
    """bench_ao.reference of frame i with other AO seeds (its own noise: the two differ by nothing else); cached."""
    return bench_ao.cached_frame(["second", name, iso, cam.to_dict(), i], lambda: enc(
        render_gbuffer(vol, cam, iso, ssaa=2, ao_samples=256, seed=1000 + i)))


def psnrs(pred, gt) -> tuple[float, float]:
    """(AO PSNR over the covered pixels, colour PSNR over the frame) of pred against gt."""
    m = frame_metrics(pred, gt, ssim=False)
    return float(m["ao_psnr"]), float(m["colour_psnr"])


def evaluate(name: str, size, frames: int, scored: list[int], rays: int, bilateral_rays: int, log,
             edge_ssaa: int = 0) -> dict:
    vol, iso = bench_ao.shared_volume(name)
    cams, enc = bench_ao.orbit(vol, size, frames, 1.0)
    # the floor, the bilateral and the 64-ray ray-cast on one geometry: 1-spp, edge-supersampled if asked
    bilateral = SRRenderer(vol, iso, cams, SRSettings(sr="ao", ao_rays=bilateral_rays, edge_ssaa=edge_ssaa))
    per = []
    for i in range(max(scored) + 1):
        frame = bilateral.render(i)
        if i not in scored:
            continue
        ref = bench_ao.reference(vol, name, iso, cams[i], i, enc)
        floor = bench_ao.floor(vol, name, iso, cams[i], i, rays, enc, edge_ssaa)
        second = second_reference(vol, name, iso, cams[i], i, enc)
        ray64 = enc(raycast_gbuffer(vol, cams[i], iso, i, 64, edge_ssaa))
        bil = enc(frame.gbuffer)
        row = dict(frame=i + 1)
        for key, pred, gt in (("reference_vs_second_seed", second, ref), ("floor", floor, ref),
                              ("bilateral", bil, ref), ("raycast_64", ray64, ref),
                              ("bilateral_vs_floor", bil, floor), ("raycast_64_vs_floor", ray64, floor)):
            row[key], colour = psnrs(pred, gt)
            if gt is ref and key != "reference_vs_second_seed":
                row[f"colour_{key}"] = colour   # the shaded frame: what a better AO could still change
        # exact AO scores above the floor frame, which holds its own rays' noise (independent of the reference's)
        row["floor_noise"] = floor_noise(vol, name, iso, cams[i], i, rays, enc, edge_ssaa, floor)
        row["floor_noise_free"] = float(-10 * np.log10(max(mse(row["floor"]) - row["floor_noise"], 1e-12)))
        per.append(row)
        log(f"{name} frame {i + 1}: " + ", ".join(f"{k} {v:.2f}" for k, v in per[-1].items() if k != "frame"))
    mean = {k: round(float(np.mean([p[k] for p in per])), 2) for k in per[0] if k not in ("frame", "floor_noise")}
    # MSE against the reference = the method's own error + that of exact AO (independent): the share of its own
    # error that a method must remove to gain TARGET_DB over the bilateral
    def to_remove(method: float, bound: float, target: float) -> float | None:
        own, need = mse(method) - mse(bound), mse(method + target) - mse(bound)
        return round(1.0 - need / own, 3) if own > 0 and need > 0 else None   # None: beyond the bound

    return dict(volume=name, iso=iso, frames=[p["frame"] for p in per], per_frame=per, mean=mean,
                room_db=round(mean["floor_noise_free"] - mean["bilateral"], 2),
                colour_room_db=round(mean["colour_floor"] - mean["colour_bilateral"], 2),
                own_error_to_remove_for_target=to_remove(mean["bilateral"], mean["floor_noise_free"], TARGET_DB),
                colour_error_to_remove_for_target=to_remove(mean["colour_bilateral"], mean["colour_floor"],
                                                            TARGET_COLOUR_DB))


def table(doc: dict) -> str:
    edge = doc.get("edge_ssaa", 0)
    geometry = f"1-spp geometry with {edge}x{edge} at its edge pixels (`--edge-ssaa {edge}`)" if edge > 1 else \
        "1-spp geometry"
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, bench_ao's orbit, frames {', '.join(map(str, doc['frames']))} "
             f"(mean); AO PSNR in dB over the covered pixels. Floor: {geometry} with {doc['rays']} AO rays a "
             f"pixel, scored against the 2x2-spp reference, and without its own rays' noise (half the MSE between "
             f"it and a floor of other seeds): exact AO, which room and `to remove` are measured to; `--sr ao` and the "
             f"64 rays on the same geometry. `to remove`: the share of the bilateral's own error (its MSE above "
             f"exact AO's) that a method must remove to score +{TARGET_DB} dB over it. Colour: "
             f"PSNR of the shaded frame over the whole window; its room is what exact AO would add to `--sr ao`'s "
             f"colour (issue 10 asks +{TARGET_COLOUR_DB:g} dB), and `to remove` the share of `--sr ao`'s colour "
             f"error above the floor's that a method must remove for it.", "",
             "| volume | reference vs a second seed | floor | exact AO (floor less its noise) | "
             f"`--sr ao --edge-ssaa {edge}` (bilateral, {doc.get('bilateral_rays', 8)} rays) | "
             f"64 rays | room above `--sr ao` | to remove for +{TARGET_DB} dB | colour: floor | colour: `--sr ao` | "
             f"colour room | colour: to remove for +{TARGET_COLOUR_DB:g} dB |", "|---" * 12 + "|"]
    share = lambda x: "unreachable" if x is None else f"{100 * x:.0f}%"
    for v in doc["volumes"]:
        m = v["mean"]
        lines.append(f"| {v['volume']} | {m['reference_vs_second_seed']:.2f} | {m['floor']:.2f} | "
                     f"{m['floor_noise_free']:.2f} | {m['bilateral']:.2f} | {m['raycast_64']:.2f} | "
                     f"{v['room_db']:+.2f} | {share(v['own_error_to_remove_for_target'])} | "
                     f"{m['colour_floor']:.2f} | {m['colour_bilateral']:.2f} | {v['colour_room_db']:+.2f} | "
                     f"{share(v['colour_error_to_remove_for_target'])} |")
    return "\n".join(lines)


def add_frame_args(ap) -> None:
    """The frames a floor script scores (bench_ao's orbit, the scored frames, the floor's rays, the volumes) and
    --out; ao_error_budget.py takes the same."""
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=32, help="bench_ao's orbit length (default 32)")
    ap.add_argument("--scored", default="21,29", help="frame numbers scored (1-based, default 21,29)")
    ap.add_argument("--rays", type=int, default=1024, help="AO rays a pixel of the floor frame (default 1024)")
    ap.add_argument("--volumes", default=",".join(VALIDATION_VOLUMES))
    ap.add_argument("--out")


def run_volumes(args, evaluate, **fields) -> dict:
    """The JSON of a run: its frames, the floor's rays, `fields`, the machine, and per volume
    evaluate(name, size, frames, scored, log), written to --out after each volume."""
    size = tuple(int(x) for x in args.size.split("x"))
    scored = [int(x) - 1 for x in args.scored.split(",")]
    doc = dict(size=list(size), frames=[i + 1 for i in scored], rays=args.rays, **fields,
               machine=f"{platform.machine()}, {os.cpu_count()} cores", volumes=[])
    log = lambda m: print(m, file=sys.stderr, flush=True)
    for name in args.volumes.split(","):
        doc["volumes"].append(evaluate(name, size, args.frames, scored, log))
        if args.out:
            write_json_atomic(args.out, doc)
    return doc


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_frame_args(ap)
    ap.add_argument("--edge-ssaa", type=int, default=0,
                    help="the geometry of the floor, the bilateral and the ray-cast: 1-spp (default 0) or with "
                         "K x K samples at its edge pixels")
    ap.add_argument("--bilateral-rays", type=int, default=SRSettings().ao_rays,
                    help=f"AO rays a sample of the bilateral (default {SRSettings().ao_rays}, --sr ao's)")
    add_table_args(ap, "ao_floor")
    args = ap.parse_args()
    if args.table:
        doc = json.load(open(args.table))
    else:
        doc = run_volumes(args, lambda name, size, frames, scored, log: evaluate(
            name, size, frames, scored, args.rays, args.bilateral_rays, log, args.edge_ssaa),
            bilateral_rays=args.bilateral_rays, edge_ssaa=args.edge_ssaa, command=" ".join(sys.argv))
    emit_table(args, table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
