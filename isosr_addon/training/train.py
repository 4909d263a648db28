"""Train a super-resolution network on the generated dataset, recurrently over whole sequences, with checkpoints.

Losses (weights in TrainConfig): L1 mask; L1 normal x10, L1 depth x50, L1 AO x1, masked by the ground-truth
coverage; 0.1 x L2 between the shaded frame t and the warped shaded frame t-1 (both network output). A border of
`border` HR pixels is left out of every term: the crop edge is not an image edge. Gradients flow through the whole
sequence (no detaching). Resumes from the last checkpoint in the run folder when the config matches.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..atomic import atomic_write
from ..errors import IsoSRError
from . import nets
from .dataset import default_cache_dir, load_split


@dataclass(frozen=True)
class TrainConfig:
    arch: str = "fast"
    steps: int = 3000
    batch: int = 8
    frames: int = 10          # frames per training sequence (sub-sequences of the stored ones)
    lr: float = 1e-3
    lr_final: float = 1e-5    # cosine decay from lr to lr_final over `steps`
    w_mask: float = 1.0
    w_normal: float = 10.0
    w_depth: float = 50.0
    w_ao: float = 1.0
    w_temporal: float = 0.1
    border: int = 16
    seed: int = 0
    checkpoint_every: int = 100


# Per-architecture defaults sized for a 2-core CPU (see models/README.md for the measured wall times).
ARCH_DEFAULTS = {
    "fast": dict(steps=3000, batch=8, frames=10, lr=1e-3),
    "quality": dict(steps=1200, batch=4, frames=5, lr=5e-4),
}


def config_for(arch: str, **overrides) -> TrainConfig:
    """TrainConfig for `arch`: its ARCH_DEFAULTS, then the overrides that are not None."""
    values = dict(ARCH_DEFAULTS.get(arch, {}), arch=arch)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)


def default_run_dir(arch: str) -> str:
    return os.path.join(os.environ.get("ISOSR_CACHE", os.path.expanduser("~/.cache/isosr")), "runs", arch)


def batch_tensors(data: dict, idx: np.ndarray, frames: int, rng: np.random.Generator, augment: bool = True):
    """(lr (T,N,5,h,w), hr (T,N,6,H,W), flow (T,N,2,h,w)) float32 tensors of the sequences `idx`, a random
    sub-sequence of `frames` frames; augment: random horizontal/vertical flips (normal and flow signs follow)."""
    T = data["lr"].shape[1]
    t0 = rng.integers(0, T - frames + 1)
    sl = slice(t0, t0 + frames)
    lr = data["lr"][idx, sl].astype(np.float32)
    hr = data["hr"][idx, sl].astype(np.float32)
    flow = data["flow"][idx, sl].astype(np.float32).copy()
    flow[:, 0] = 0.0  # the sub-sequence's first frame has no previous
    if augment:
        for n in range(len(idx)):
            if rng.random() < 0.5:  # mirror x: columns reversed, normal.x and flow.x negated
                lr[n], hr[n], flow[n] = lr[n, ..., ::-1], hr[n, ..., ::-1], flow[n, ..., ::-1]
                lr[n, :, 1] *= -1
                hr[n, :, 1] *= -1
                flow[n, :, 0] *= -1
            if rng.random() < 0.5:  # mirror y
                lr[n], hr[n], flow[n] = lr[n, ..., ::-1, :], hr[n, ..., ::-1, :], flow[n, ..., ::-1, :]
                lr[n, :, 2] *= -1
                hr[n, :, 2] *= -1
                flow[n, :, 1] *= -1
    to = lambda a: torch.from_numpy(np.ascontiguousarray(np.swapaxes(a, 0, 1)))
    return to(lr), to(hr), to(flow)


def sequence_loss(net, lr, hr, flow, cfg: TrainConfig) -> tuple[torch.Tensor, dict]:
    """Run the network over a sequence (T, N, ...) recurrently; total loss and per-term means."""
    T, N = lr.shape[:2]
    H, W = hr.shape[-2:]
    b = cfg.border
    inner = torch.zeros((1, 1, H, W))
    inner[..., b:H - b, b:W - b] = 1.0
    prev = torch.zeros((N, 6, H, W))
    out = prev_shaded = None   # the previous frame's output, fed back warped
    terms = {k: 0.0 for k in ("mask", "normal", "depth", "ao", "temporal")}
    total = 0.0
    for t in range(T):
        if out is not None:
            fhr = nets.upsample_flow(flow[t])
            prev = nets.warp_previous(out, fhr)
            prev_shaded = nets.warp(nets.shade(out), fhr)
        out = net(lr[t], prev)
        gt = hr[t]
        cov = (0.5 * gt[:, 0:1] + 0.5) * inner
        denom = cov.sum().clamp_min(1.0)
        l_mask = ((out[:, 0:1] - gt[:, 0:1]).abs() * inner).sum() / (inner.sum() * N)
        l_normal = ((out[:, 1:4] - gt[:, 1:4]).abs().sum(1, keepdim=True) * cov).sum() / denom
        l_depth = ((out[:, 4:5] - gt[:, 4:5]).abs() * cov).sum() / denom
        l_ao = ((out[:, 5:6] - gt[:, 5:6]).abs() * cov).sum() / denom
        loss = cfg.w_mask * l_mask + cfg.w_normal * l_normal + cfg.w_depth * l_depth + cfg.w_ao * l_ao
        terms["mask"] += float(l_mask.detach())
        terms["normal"] += float(l_normal.detach())
        terms["depth"] += float(l_depth.detach())
        terms["ao"] += float(l_ao.detach())
        if prev_shaded is not None:
            l_temp = (((nets.shade(out) - prev_shaded) ** 2) * inner).sum() / (inner.sum() * N)
            loss = loss + cfg.w_temporal * l_temp
            terms["temporal"] += float(l_temp.detach())
        total = total + loss
    terms = {k: v / T for k, v in terms.items()}
    return total / T, terms


def learning_rate(cfg: TrainConfig, step: int) -> float:
    s = min(step / max(cfg.steps, 1), 1.0)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * s))


def _save(path: str, obj) -> None:
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)


def train(cfg: TrainConfig, cache: str, run_dir: str, threads: int | None = None, log=print) -> dict:
    """Train (or resume) to cfg.steps; returns the final checkpoint dict (also at run_dir/final.pt)."""
    if threads:
        torch.set_num_threads(threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    data, metas = load_split(cache, "train")
    torch.manual_seed(cfg.seed)
    net = nets.build({"arch": cfg.arch}).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    os.makedirs(run_dir, exist_ok=True)
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    step, history, seconds = 0, [], 0.0
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location=device, weights_only=True)
        if ck["train_config"] == asdict(cfg):
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            step, history, seconds = ck["step"], ck["history"], ck["seconds"]
            log(f"resumed {cfg.arch} at step {step}")
        else:
            log(f"checkpoint in {run_dir} has another config: starting over")
    S = data["lr"].shape[0]
    log(f"{cfg.arch}: {nets.parameter_count(net)} parameters, {S} training sequences, device {device}")

    def checkpoint(final=False):
        ck = dict(model=net.state_dict(), optimizer=opt.state_dict(), step=step, history=history,
                  seconds=seconds, train_config=asdict(cfg), net_config=net.config,
                  parameters=nets.parameter_count(net), datasets=[{k: m[k] for k in ("volume", "sha256", "sequences")}
                                                                 for m in metas],
                  dataset_config=metas[0]["config"], device=str(device),
                  hardware=f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"
                  if device.type == "cpu" else torch.cuda.get_device_name())
        _save(ckpt_path, ck)
        if final:
            _save(os.path.join(run_dir, "final.pt"), ck)
        return ck

    while step < cfg.steps:
        t0 = time.perf_counter()
        rng = np.random.default_rng([cfg.seed, step])  # per-step RNG: resuming replays the same batches
        idx = rng.choice(S, size=min(cfg.batch, S), replace=False)
        lr, hr, flow = (x.to(device) for x in batch_tensors(data, idx, cfg.frames, rng))
        for g in opt.param_groups:
            g["lr"] = learning_rate(cfg, step)
        loss, terms = sequence_loss(net, lr, hr, flow, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        seconds += time.perf_counter() - t0
        history.append(dict(step=step, loss=float(loss.detach()), seconds=seconds, **terms))
        if step % 10 == 0 or step == 1:
            log(f"{cfg.arch} step {step}/{cfg.steps} loss {history[-1]['loss']:.4f} "
                + " ".join(f"{k} {v:.4f}" for k, v in terms.items()) + f" ({seconds:.0f} s)")
        if step % cfg.checkpoint_every == 0:
            checkpoint()
    return checkpoint(final=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training train", description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default=default_cache_dir(), help="dataset folder (see `dataset`)")
    ap.add_argument("--run-dir", help="checkpoint folder (default ~/.cache/isosr/runs/ARCH)")
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    for f, v in asdict(TrainConfig()).items():
        ap.add_argument(f"--{f.replace('_', '-')}", type=type(v), default="fast" if f == "arch" else None,
                        **({"choices": list(nets.ARCHS)} if f == "arch" else {}),
                        help=None if f == "arch" else f"default {ARCH_DEFAULTS['fast'].get(f, v)} (fast), "
                                                      f"{ARCH_DEFAULTS['quality'].get(f, v)} (quality)")
    a = ap.parse_args(argv)
    cfg = config_for(a.arch, **{f: getattr(a, f) for f in asdict(TrainConfig()) if f != "arch"})
    try:
        ck = train(cfg, a.cache, a.run_dir or default_run_dir(cfg.arch), a.threads,
                   log=lambda m: print(m, flush=True))
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"steps": ck["step"], "seconds": round(ck["seconds"]), "final_loss": ck["history"][-1]}))
    return 0
