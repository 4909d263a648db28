"""Evaluate the shipped networks against classical upscaling on the held-out validation volumes.

Every method runs as the pipeline does: classical baselines upscale the LR passes and the LR AO (128 rays at LR);
networks run recurrently through onnxruntime with the previous output warped by the upsampled LR flow
(isosr_addon.sr). Metrics over the validation crops, a border of `border` HR pixels left out (the crop edge is not
an image edge; the same region for every method):
- normal, depth, AO: PSNR and SSIM over the pixels the ground truth covers (coverage > 0); values mapped to [0, 1]
  (normal as 0.5 n + 0.5, depth and AO as encoded), peak 1, MSE averaged over those pixels;
- colour: isosr_addon.shading.shade (headlight, ambient 0.1, diffuse 0.9, AO strength 1) over black, grey
  level, over every pixel of the window (silhouette errors count);
- REC curves of the normal's angular error and the AO's absolute error over the covered pixels;
- temporal coherence: mean |colour(t) - warp(colour(t-1))| per frame, network vs ground truth.
Writes `models/evaluation.json`, the PNG figures in `models/`, and the `validation` section of each model card.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from ..atomic import atomic_write, write_json_atomic, write_text_atomic
from ..errors import IsoSRError
from ..flow import warp
from ..metrics import colour, frame_metrics
from ..sr import MODELS_DIR, SRModel, upsample_flow, upscale_passes, warp_previous
from .dataset import FACTOR, default_cache_dir, load_split

BORDER = 16
BASELINES = ("nearest", "bilinear", "bicubic")
NETWORKS = ("fast",)   # the shipped ones ("quality": `make train-quality`)


def run_sequence(method, lr: np.ndarray, lr_ao: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """(T, 6, H, W) predictions for one sequence: lr (T, 5, h, w), lr_ao (T, h, w), flow (T, 2, h, w)."""
    out = []
    for t in range(lr.shape[0]):
        if isinstance(method, str):
            out.append(upscale_passes(lr[t], lr_ao[t], FACTOR, method))
        else:
            prev = np.zeros((6, lr.shape[2] * FACTOR, lr.shape[3] * FACTOR), np.float32) if t == 0 else \
                warp_previous(out[-1], upsample_flow(flow[t], FACTOR))
            out.append(method.run(lr[t], prev))
    return np.stack(out)


def errors_for_rec(pred: np.ndarray, gt: np.ndarray, border: int) -> tuple[np.ndarray, np.ndarray]:
    """Angular normal error (degrees) and |AO error| at the covered pixels of one frame."""
    sl = (slice(None), slice(border, gt.shape[-2] - border), slice(border, gt.shape[-1] - border))
    p, g = pred[sl], gt[sl]
    covered = g[0] > -1.0
    gn = g[1:4] / np.maximum(np.linalg.norm(g[1:4], axis=0), 1e-6)
    cosang = np.clip((p[1:4] * gn).sum(0), -1, 1)
    return np.degrees(np.arccos(cosang))[covered], np.abs(p[5] - g[5])[covered]


def temporal_error(frames: np.ndarray, flow: np.ndarray, border: int) -> np.ndarray:
    """(T-1,) mean |colour(t) - colour(t-1) warped to t| over the window, frames (T, 6, H, W)."""
    out = []
    sl = (slice(border, frames.shape[-2] - border), slice(border, frames.shape[-1] - border))
    for t in range(1, frames.shape[0]):
        fhr = upsample_flow(flow[t], FACTOR)
        warped = warp(colour(frames[t - 1]), np.moveaxis(fhr, 0, -1))
        out.append(float(np.abs(colour(frames[t]) - warped)[sl].mean()))
    return np.array(out)


def evaluate(cache: str, models_dir: str, networks=NETWORKS, border: int = BORDER, log=print) -> dict:
    data, metas = load_split(cache, "val")
    methods: dict[str, object] = {m: m for m in BASELINES}
    for n in networks:
        methods[n] = SRModel(os.path.join(models_dir, f"isosr_{n}_x4.onnx"), threads=os.cpu_count())
    S, T = data["lr"].shape[:2]
    per = {m: [] for m in methods}
    per_volume = {m: {} for m in methods}
    rec = {m: ([], []) for m in methods}
    temporal = {m: [] for m in list(methods) + ["ground truth"]}
    seconds = {m: 0.0 for m in methods}
    for s in range(S):
        gt = data["hr"][s].astype(np.float32)
        vol = metas[int(data["volume_index"][s])]["volume"]
        temporal["ground truth"].append(temporal_error(gt, data["flow"][s], border))
        for m, method in methods.items():
            t0 = time.perf_counter()
            pred = run_sequence(method, data["lr"][s], data["lr_ao"][s], data["flow"][s])
            seconds[m] += time.perf_counter() - t0
            for t in range(T):
                fm = frame_metrics(pred[t], gt[t], border)
                per[m].append(fm)
                per_volume[m].setdefault(vol, []).append(fm)
                ne, ae = errors_for_rec(pred[t], gt[t], border)
                rec[m][0].append(ne)
                rec[m][1].append(ae)
            temporal[m].append(temporal_error(pred, data["flow"][s], border))
        log(f"sequence {s + 1}/{S} ({vol})")
    mean = lambda rows: {k: round(float(np.mean([r[k] for r in rows])), 3) for k in rows[0]}
    result = {
        "validation_volumes": sorted({m["volume"] for m in metas}),
        "sequences": S, "frames": S * T, "border_px": border,
        "hr_size": list(data["hr"].shape[-2:]), "factor": FACTOR,
        "ground_truth": f"ray-caster, {metas[0]['config']['ssaa'] ** 2} samples per pixel, "
                        f"{metas[0]['config']['val_ao_samples']} AO rays",
        "metrics": {m: mean(per[m]) for m in methods},
        "per_volume": {m: {v: mean(rows) for v, rows in per_volume[m].items()} for m in methods},
        "temporal_error": {m: [round(float(x), 5) for x in np.mean(v, 0)] for m, v in temporal.items()},
        "seconds_per_frame_128px": {m: round(seconds[m] / (S * T), 5) for m in methods},
    }
    result["_rec"] = {m: (np.concatenate(a), np.concatenate(b)) for m, (a, b) in rec.items()}
    return result


def plot_rec(result: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m, (ne, ae) in result["_rec"].items():
        for ax, err, xmax in ((axes[0], ne, 30.0), (axes[1], ae, 0.3)):
            x = np.linspace(0, xmax, 200)
            srt = np.sort(err)
            ax.plot(x, np.searchsorted(srt, x, side="right") / max(len(srt), 1), label=m)
    axes[0].set(xlabel="normal error (degrees)", ylabel="fraction of covered pixels", title="REC: normal")
    axes[1].set(xlabel="|AO error|", ylabel="fraction of covered pixels", title="REC: ambient occlusion")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def plot_temporal(result: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m, v in result["temporal_error"].items():
        ax.plot(range(1, len(v) + 1), v, marker="o", label=m, lw=2.5 if m == "ground truth" else 1.2,
                color="black" if m == "ground truth" else None)
    ax.set(xlabel="frame t", ylabel="mean |colour(t) - warped colour(t-1)|",
           title="Temporal coherence on the validation sequences")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def plot_training(runs: dict[str, list[dict]], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(6 * len(runs), 4), squeeze=False)
    for ax, (name, hist) in zip(axes[0], runs.items()):
        steps = np.array([h["step"] for h in hist])
        for k in ("loss", "mask", "normal", "depth", "ao", "temporal"):
            v = np.array([h[k] for h in hist])
            w = max(1, len(v) // 50)
            smooth = np.convolve(v, np.ones(w) / w, mode="valid")
            ax.plot(steps[w - 1:], smooth, label=k)
        ax.set(yscale="log", xlabel="step", ylabel="training loss (moving mean)", title=f"{name} network")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def markdown_table(res: dict) -> str:
    """The metrics as a markdown table (written to models/evaluation.md)."""
    cols = [("normal_psnr", "normal PSNR"), ("normal_ssim", "normal SSIM"), ("depth_psnr", "depth PSNR"),
            ("depth_ssim", "depth SSIM"), ("ao_psnr", "AO PSNR"), ("ao_ssim", "AO SSIM"),
            ("colour_psnr", "colour PSNR"), ("colour_ssim", "colour SSIM")]
    lines = ["| method | " + " | ".join(c[1] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for m, row in res["metrics"].items():
        lines.append(f"| {m} | " + " | ".join(f"{row[k]:.2f}" if "psnr" in k else f"{row[k]:.3f}" for k, _ in cols)
                     + " |")
    t = res["temporal_error"]
    lines += ["", "Temporal error, mean over frames 1..9 of |colour(t) - warped colour(t-1)|: "
              + ", ".join(f"{m} {np.mean(v):.4f}" for m, v in t.items()) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default=default_cache_dir())
    ap.add_argument("--models", default=MODELS_DIR)
    ap.add_argument("--networks", nargs="*", default=list(NETWORKS))
    ap.add_argument("--runs", default=os.path.join(os.path.expanduser("~/.cache/isosr"), "runs"),
                    help="training runs whose loss histories are plotted")
    a = ap.parse_args(argv)
    try:
        res = evaluate(a.cache, a.models, a.networks, log=lambda m: print(m, flush=True))
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    plot_rec(res, os.path.join(a.models, "rec_curves.png"))
    plot_temporal(res, os.path.join(a.models, "temporal_coherence.png"))
    import torch
    runs = {}
    for n in a.networks:
        p = os.path.join(a.runs, n, "final.pt")
        if os.path.exists(p):
            runs[n] = torch.load(p, map_location="cpu", weights_only=True)["history"]
    if runs:
        plot_training(runs, os.path.join(a.models, "training_curves.png"))
    res.pop("_rec")
    write_json_atomic(os.path.join(a.models, "evaluation.json"), res)
    write_text_atomic(os.path.join(a.models, "evaluation.md"),
                      f"Validation ({', '.join(res['validation_volumes'])}; {res['frames']} frames of "
                      f"{res['hr_size'][0]}x{res['hr_size'][1]}, border {res['border_px']} px left out; ground "
                      f"truth {res['ground_truth']}). Command: `python -m isosr_addon.training evaluate`.\n\n"
                      + markdown_table(res))
    for n in a.networks:
        card_path = os.path.join(a.models, f"isosr_{n}_x4.json")
        card = json.load(open(card_path))
        card["validation"] = {
            "volumes": res["validation_volumes"], "sequences": res["sequences"], "frames": res["frames"],
            "border_px": res["border_px"], "ground_truth": res["ground_truth"],
            "metrics": res["metrics"][n],
            "baselines": {b: res["metrics"][b] for b in BASELINES},
            "temporal_error": res["temporal_error"][n],
            "temporal_error_ground_truth": res["temporal_error"]["ground truth"],
            "command": "python -m isosr_addon.training evaluate",
        }
        write_json_atomic(card_path, card)
    print(json.dumps(res["metrics"], indent=1))
    return 0
