"""Where is `--sr ao`'s AO error, and which part of it could an upscaler of the same samples remove? On ao_floor's
frames (bench_ao's volumes, orbit and encoding), the temporal bilateral is run with `--seeds` independent AO
stratifications (the samples' seed offset; geometry and jitter unchanged) and scored against the 1-spp floor
(1-spp geometry, `--rays` AO rays a pixel: the exact AO of these pixels). Per pixel, over the seeds:

- variance: the spread of the result between seeds (sample noise left after accumulation and filtering);
- bias^2: the squared error of the mean over the seeds, less the variance it still holds (var / seeds) and
  less the floor's own noise (half the squared difference from a floor of other seeds, ao_floor.floor_noise).

MSE = bias^2 + variance, each split by pixel class: silhouette (a covered pixel with an uncovered 4-neighbour),
crease (the tangent planes of a 4-neighbour disagree by more than 1% of the depth: contacts and folds), and
the rest, and by the samples accumulated in the pixel's 4x4 block (one a frame, as far back as the history
keeps). A denoiser can cut the variance only as far as the samples' information allows; bias (the filter's blur,
the history's, resolution lost between the sampled pixels) is what the HR geometry could guide away. Writes
JSON; prints a table.

    python scripts/ao_error_budget.py --out bench/ao_error_budget_1080.json
    python scripts/ao_error_budget.py --table bench/ao_error_budget_1080.json --readme README.md [--tag TAG]
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_ao  # noqa: E402
from ao_floor import add_frame_args, run_volumes  # noqa: E402
from readme_block import add_table_args, emit_table  # noqa: E402
from isosr_addon import aosr  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.training.export import git_commit  # noqa: E402

SEED_STRIDE = 100003   # seed offset between the runs: far from every frame index's own seed
COUNT_BINS = ((0, 4), (4, 16), (16, 1e9))   # accumulated samples in a pixel's factor x factor block


class SeedOffset:
    """aosr.sample_ao with its seed moved by `offset` (the pipeline passes the frame index): another
    stratification of the same samples' positions."""

    def __init__(self):
        self.offset = 0
        self._sample_ao = aosr.sample_ao

    def __call__(self, *args, seed=0, **kw):
        return self._sample_ao(*args, seed=seed + self.offset, **kw)


def block_sum(x: np.ndarray, f: int) -> np.ndarray:
    """(H, W) -> (H, W): each pixel's sum over its f x f block (sizes the factor does not divide padded)."""
    H, W = x.shape
    p = np.pad(x, ((0, -H % f), (0, -W % f)))
    b = p.reshape(p.shape[0] // f, f, p.shape[1] // f, f).sum((1, 3))
    return np.repeat(np.repeat(b, f, 0), f, 1)[:H, :W]


def pixel_classes(g) -> dict[str, np.ndarray]:
    """(H, W) bool masks of the covered pixels: silhouette, crease, interior (disjoint, in that priority)."""
    cov = g.coverage > 0
    pad = np.pad(cov, 1, constant_values=False)
    edge = cov & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])
    # tangent-plane test as the bilateral's range term: the neighbour's point off this pixel's plane
    p = np.pad(g.position, ((1, 1), (1, 1), (0, 0)), mode="edge")
    n = g.normal
    crease = np.zeros_like(cov)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        q = p[dy:dy + cov.shape[0], dx:dx + cov.shape[1]]
        off = np.abs(np.sum((q - g.position) * n, -1))
        crease |= off > 0.01 * np.maximum(g.depth, 1e-6)
    crease &= cov & ~edge
    return dict(silhouette=edge, crease=crease, interior=cov & ~edge & ~crease)


def evaluate(name, size, frames, scored, rays, seeds, ao_rays, log) -> dict:
    vol, iso = bench_ao.shared_volume(name)
    cams, enc = bench_ao.orbit(vol, size, frames, 1.0)
    patch = SeedOffset()
    aosr.sample_ao = patch
    try:
        # 1-spp geometry, as the floor's: no edge supersampling
        runs = [SRRenderer(vol, iso, cams, SRSettings(sr="ao", ao_rays=ao_rays, edge_ssaa=0)) for _ in range(seeds)]
        per = []
        for i in range(max(scored) + 1):
            outs, counts = [], []
            for k, ren in enumerate(runs):
                patch.offset = k * SEED_STRIDE
                frame = ren.render(i)
                if i in scored:
                    outs.append(enc(frame.gbuffer)[5].astype(np.float64))
                    counts.append(ren._ao._prev.count)
            if i not in scored:
                continue
            floor = bench_ao.floor(vol, name, iso, cams[i], i, rays, enc)[5].astype(np.float64)
            other = bench_ao.floor(vol, name, iso, cams[i], i, rays, enc, second=True)[5].astype(np.float64)
            g = frame.gbuffer
            classes = pixel_classes(g)
            stack = np.stack(outs)
            mean = stack.mean(0)
            var = stack.var(0, ddof=1)                       # per pixel, unbiased
            mse1 = ((stack - floor) ** 2).mean(0)            # one seed's squared error, averaged over the seeds
            cov = g.coverage > 0
            ncov = cov.sum()
            noise = 0.5 * (other - floor) ** 2                # the floor's own rays' (ao_floor.floor_noise)
            bias2 = (mean - floor) ** 2 - var / seeds - noise
            count = block_sum(np.mean(counts, 0), 4)
            row = dict(frame=i + 1, covered_pixels=int(ncov),
                       psnr_vs_floor=float(-10 * np.log10(mse1[cov].mean())),
                       mse=float(mse1[cov].mean()), variance=float(var[cov].mean()),
                       bias2=float(bias2[cov].mean()), floor_noise=float(noise[cov].mean()), classes={},
                       counts={})
            for cname, m in list(classes.items()) + [(f"count {lo:g}-{hi:g}", cov & (count >= lo) & (count < hi))
                                                     for lo, hi in COUNT_BINS]:
                # each class's share of the frame's MSE sum, and its own variance / bias split
                d = dict(pixels=round(float(m.sum() / ncov), 4),
                         mse_share=round(float(mse1[m].sum() / mse1[cov].sum()), 4),
                         variance_share=round(float(var[m].sum() / mse1[cov].sum()), 4),
                         bias2_share=round(float(bias2[m].sum() / mse1[cov].sum()), 4))
                (row["counts"] if cname.startswith("count") else row["classes"])[cname] = d
            per.append(row)
            log(f"{name} frame {i + 1}: {row['psnr_vs_floor']:.2f} dB vs floor, variance "
                f"{row['variance'] / row['mse']:.0%}, bias^2 {row['bias2'] / row['mse']:.0%}; "
                + ", ".join(f"{c} {v['pixels']:.0%} px {v['mse_share']:.0%} mse" for c, v in row["classes"].items()))
        for ren in runs:
            ren.close()
    finally:
        aosr.sample_ao = patch._sample_ao
    tot = lambda k: float(np.mean([p[k] for p in per]))
    return dict(volume=name, iso=iso, per_frame=per, psnr_vs_floor=round(tot("psnr_vs_floor"), 2),
                variance_share=round(tot("variance") / tot("mse"), 3), bias2_share=round(tot("bias2") / tot("mse"), 3),
                # the PSNR against the floor if all variance (or all bias) were removed
                psnr_without_variance=round(float(-10 * np.log10(tot("bias2"))), 2),
                psnr_without_bias=round(float(-10 * np.log10(tot("variance"))), 2))


def table(doc: dict) -> str:
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, frames {', '.join(map(str, doc['frames']))} of bench_ao's orbit, "
             f"`--sr ao` ({doc['ao_rays']} rays) over {doc['seeds']} seeds, AO against the 1-spp floor "
             f"({doc['rays']} rays). Shares of the MSE over covered pixels.", "",
             "| volume | PSNR vs floor | variance | bias^2 | without variance | without bias | "
             "silhouette px / MSE | crease px / MSE | interior px / MSE |", "|---|---|---|---|---|---|---|---|---|"]
    for v in doc["volumes"]:
        cl = {c: (np.mean([p["classes"][c]["pixels"] for p in v["per_frame"]]),
                  np.mean([p["classes"][c]["mse_share"] for p in v["per_frame"]]))
              for c in ("silhouette", "crease", "interior")}
        lines.append(f"| {v['volume']} | {v['psnr_vs_floor']:.2f} | {100 * v['variance_share']:.0f}% | "
                     f"{100 * v['bias2_share']:.0f}% | {v['psnr_without_variance']:.2f} | "
                     f"{v['psnr_without_bias']:.2f} | "
                     + " | ".join(f"{100 * a:.0f}% / {100 * b:.0f}%" for a, b in cl.values()) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_frame_args(ap)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--ao-rays", type=int, default=SRSettings().ao_rays)
    add_table_args(ap, "ao_error_budget")
    args = ap.parse_args()
    if args.table:
        doc = json.load(open(args.table))
    else:
        doc = run_volumes(args, lambda name, size, frames, scored, log: evaluate(
            name, size, frames, scored, args.rays, args.seeds, args.ao_rays, log),
            seeds=args.seeds, ao_rays=args.ao_rays, command=" ".join(["python"] + sys.argv), commit=git_commit())
    emit_table(args, table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
