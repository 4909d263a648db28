"""The AO network of `--sr ao --ao-upscale network`: data, training (checkpointed, resumable), ONNX export + card.

    python -m isosr_addon.training ao dataset      # sequences of the training volumes -> ~/.cache/isosr/aonet/
    python -m isosr_addon.training ao train        # resumes from the last checkpoint (--arch kpn: build_net's)
    python -m isosr_addon.training ao export       # models/isosr_ao_x4.onnx + .json card (--out DIR elsewhere)

Data (numpy + numba only, so it runs anywhere): per sequence a random training volume and isovalue, a smooth
camera path (training.dataset.sequence_cameras; a quarter of them still) on a virtual 1024x1024 frame, and a
fixed 192x192 HR window of it (origin on the 4-pixel block grid, so sampling matches a full-frame render). The
pipeline's own AO strategy (`SRRenderer`, sr="ao", bilateral) runs over the sequence; at its `sample_frames`
the network's input (aosr.net_features, exactly what the runtime feeds it) and the ground truth (AO of the
full-size ray-cast on the pipeline's own geometry, edge supersampling included, `gt_rays` rays, per pixel) are
stored. The ground truth takes the reference's 256 rays: at 64 its own error against 512 rays was about as large
as the bilateral filter's (an ad-hoc check), so neither the loss nor the validation could see an improvement.

Network: a small U-Net at LR (levels 1, 1/2, 1/4 of LR, additive skips), 1x1 in, 3x3 out to factor^2 channels
of a residual over the bilateral AO (zero-initialised: it starts as the bilateral filter); or (kpn) the same
U-Net weighing the samples around each HR pixel (build_net). Loss over covered
pixels: L1 on AO + L1 on the shaded grey level (ambient + diffuse |n_z|) x AO (shading.py's default headlight)
+ the RMSE of AO (PSNR is what the bench scores, and the bilateral's error is heavy-tailed: disocclusions,
creases, where L1 barely looks).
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

from .. import aosr
from ..atomic import atomic_write, write_json_atomic
from ..errors import IsoSRError
from ..pipeline import SRRenderer, SRSettings
from ..raycast import render_gbuffer
from ..shading import Shading
from ..volume import load_volume
from .dataset import VALIDATION_VOLUMES, _covered_window, default_volumes_dir, iso_range, sequence_cameras

FACTOR = 4
CHANNELS = len(aosr.NET_PLANES) * FACTOR * FACTOR


def cache_dir() -> str:
    return os.path.join(os.environ.get("ISOSR_CACHE", os.path.expanduser("~/.cache/isosr")), "aonet")


@dataclass(frozen=True)
class AODataConfig:
    seed: int = 0
    sequences_per_volume: int = 8
    frames: int = 24
    sample_frames: tuple = (3, 9, 16, 19, 23)   # mostly after the 16-phase jitter cycle, as the bench scores
    window: int = 192          # HR window side (LR 48)
    virtual: int = 1024        # HR side of the frame the window is taken from
    min_coverage: float = 0.3
    gt_rays: int = 256
    ao_rays: int = 16          # --sr ao's default
    still_fraction: float = 0.25
    version: int = 5          # 2: the accumulated samples as an input plane; 3: 256-ray ground truth; 4: 16 rays,
                              # the filter's normal fit; 5: ground truth on the pipeline's edge-supersampled geometry


def render_ao_sequence(volume, cfg: AODataConfig, rng: np.random.Generator, tries: int = 20) -> dict | None:
    """Inputs (S, C, h, w) float16 and ground truth (S, H, W) float16 + coverage, view_normal z for one
    sequence, or None when no covered window was found."""
    lo, hi = iso_range(volume)
    for _ in range(tries):
        iso = float(rng.uniform(lo, hi))
        cams = sequence_cameras(rng, volume, cfg.frames, cfg.virtual)
        if rng.random() < cfg.still_fraction:
            cams = [cams[0]] * cfg.frames
        q = FACTOR * 4   # window origin on the grid of the network's coarsest level
        preview = render_gbuffer(volume, cams[0].crop(0, 0, cfg.virtual, cfg.virtual, scale=1 / q), iso)
        win = _covered_window(preview.coverage, cfg.window // q, cfg.min_coverage, rng)
        if win is None:
            continue
        x0, y0 = win[0] * q, win[1] * q
        crops = [c.crop(x0, y0, cfg.window, cfg.window) for c in cams]
        rend = SRRenderer(volume, iso, crops, SRSettings(sr="ao", ao_rays=cfg.ao_rays, warmup=0))
        feats, gts, covs, nz = [], [], [], []
        for i in range(cfg.frames):
            frame = rend.render(i, vector=False)
            if i in cfg.sample_frames:
                g = frame.gbuffer
                value, count = rend._ao._prev.value, rend._ao._prev.count
                feats.append(aosr.net_features(g, crops[i], g.ao, count, FACTOR, value).astype(np.float16))
                # on the pipeline's geometry: with its edge supersampling (1-spp ground truth at an edge pixel sees
                # one sub-sample where the render averages several: 0.1% of pixels then held 42% of the squared
                # error, and they are not to be learned)
                gt = render_gbuffer(volume, crops[i], iso, ao_samples=cfg.gt_rays, seed=1000 + i,
                                    edge_ssaa=rend.settings.edge_ssaa)
                gts.append(gt.ao.astype(np.float16))
                covs.append(g.coverage.astype(np.float16))
                nz.append(g.view_normal[..., 2].astype(np.float16))
        return dict(features=np.stack(feats), gt=np.stack(gts), coverage=np.stack(covs), normal_z=np.stack(nz))
    return None


def make_dataset(cfg: AODataConfig, volumes_dir: str, out: str, log=print) -> list[str]:
    """One .npz shard per training volume (skipped when present with the same config); their paths."""
    os.makedirs(out, exist_ok=True)
    manifest = json.load(open(os.path.join(volumes_dir, "manifest.json")))
    paths = []
    for k, entry in enumerate(manifest):
        if entry["name"] in VALIDATION_VOLUMES:
            continue
        path = os.path.join(out, f"{entry['name']}.npz")
        paths.append(path)
        if os.path.exists(path):
            with np.load(path) as z:
                if json.loads(str(z["config"])) == json.loads(json.dumps(asdict(cfg))):
                    continue
        t0 = time.time()
        vol = load_volume(os.path.join(volumes_dir, entry["file"]))
        rng = np.random.default_rng([cfg.seed, k])
        seqs = [s for s in (render_ao_sequence(vol, cfg, rng) for _ in range(cfg.sequences_per_volume)) if s]
        if not seqs:
            log(f"{entry['name']}: no covered window found, skipped")
            paths.pop()
            continue
        arrays = {key: np.concatenate([s[key] for s in seqs]) for key in seqs[0]}
        with atomic_write(path, ".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, config=json.dumps(asdict(cfg)), **arrays)
        log(f"{entry['name']}: {len(arrays['gt'])} samples in {time.time() - t0:.0f} s")
    return paths


SAMPLE_KEYS = ("features", "gt", "coverage", "normal_z")   # a stored sample's arrays, in loss_terms' order


def load_data(paths: list[str]) -> dict:
    parts = [dict(np.load(p)) for p in paths]
    return {k: np.concatenate([p[k] for p in parts]) for k in SAMPLE_KEYS}


# --- the network (torch) ------------------------------------------------------------------------------------
ARCHS = ("unet", "kpn")
KPN_TAPS = 3               # kpn: the HR neighbourhood (side) of accumulated samples it weighs


def build_net(arch: str = "unet", ch: int = 24):
    """The AO network: features (n, CHANNELS, h, w), h and w multiples of 4 -> residual (n, FACTOR^2, h, w) over the
    bilateral AO. unet: a residual straight from a small U-Net at LR. kpn: the same U-Net predicts, per HR pixel,
    softmax weights of the accumulated samples (ao_samples) of its KPN_TAPS^2 HR neighbours on the surface and of
    the bilateral AO itself (a learned filter over the samples, as kernel-predicting denoisers), plus a residual."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    if arch not in ARCHS:
        raise IsoSRError(f"unknown AO network architecture {arch!r}; use one of {', '.join(ARCHS)}")
    f2 = FACTOR * FACTOR

    class AONetTorch(nn.Module):
        def __init__(self):
            super().__init__()
            c1, c2, c3 = ch, ch + 8, 2 * ch
            conv = lambda i, o, s=1: nn.Conv2d(i, o, 3, stride=s, padding=1)
            self.inp = nn.Conv2d(CHANNELS, c1, 1)
            self.e1 = conv(c1, c1)
            self.d1, self.e2 = conv(c1, c2, 2), conv(c2, c2)
            self.d2, self.e3 = conv(c2, c3, 2), conv(c3, c3)
            self.u2, self.m2 = nn.Conv2d(c3, c2, 1), conv(c2, c2)
            self.u1, self.m1 = nn.Conv2d(c2, c1, 1), conv(c1, c1)
            self.out = conv(c1, f2)
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)
            if arch == "kpn":
                taps = KPN_TAPS * KPN_TAPS
                self.weights = nn.Conv2d(c1, (taps + 1) * f2, 1)
                nn.init.zeros_(self.weights.weight)
                with torch.no_grad():   # starts as the bilateral AO: its weight e^8 against 1 per tap
                    self.weights.bias.zero_()
                    self.weights.bias[taps * f2:] = 8.0

        def forward(self, x):
            relu = torch.relu
            up = lambda t: torch.repeat_interleave(torch.repeat_interleave(t, 2, 2), 2, 3)
            a = relu(self.e1(relu(self.inp(x))))
            b = relu(self.e2(relu(self.d1(a))))
            c = relu(self.e3(relu(self.d2(b))))
            b = relu(self.m2(b + up(self.u2(c))))
            a = relu(self.m1(a + up(self.u1(b))))
            residual = self.out(a)
            if arch == "unet":
                return residual
            bil, samples, cov = plane(x, "ao_bilateral"), plane(x, "ao_samples"), plane(x, "coverage")
            logits = unfold(self.weights(a))    # (n, taps + 1, H, W)
            k, r = KPN_TAPS, KPN_TAPS // 2
            H, W = bil.shape[2:]
            sp = F.pad(samples, (r, r, r, r), mode="replicate")
            cp = F.pad(cov, (r, r, r, r))
            diffs, on = [], []
            for dy in range(k):
                for dx in range(k):
                    diffs.append(sp[:, :, dy:dy + H, dx:dx + W] - bil)
                    on.append(cp[:, :, dy:dy + H, dx:dx + W] > 0)
            diffs.append(torch.zeros_like(bil))
            on.append(torch.ones_like(bil, dtype=torch.bool))
            # off-surface neighbours weigh nothing (the bilateral, always a candidate, keeps the sum at 1)
            w = torch.softmax(torch.where(torch.cat(on, 1), logits, torch.full_like(logits, -1e4)), 1)
            mixed = (w * torch.cat(diffs, 1)).sum(1, keepdim=True)
            return residual + F.pixel_unshuffle(mixed, FACTOR)

    return AONetTorch()


def unfold(t, f: int = FACTOR):
    """torch twin of aosr.depth_to_space for (n, C f^2, h, w) -> (n, C, f h, f w) (one DepthToSpace in ONNX)."""
    from torch.nn import functional as F

    return F.pixel_shuffle(t, f)


def plane(feats, name: str):
    """The HR plane `name` (aosr.NET_PLANES) of folded features (n, CHANNELS, h, w): (n, 1, FACTOR h, FACTOR w)."""
    k, f2 = aosr.NET_PLANES.index(name), FACTOR * FACTOR
    return unfold(feats[:, k * f2:(k + 1) * f2])


@dataclass(frozen=True)
class AOTrainConfig:
    steps: int = 20000
    batch: int = 8
    lr: float = 2e-3
    lr_final: float = 2e-5
    w_colour: float = 1.0
    w_rmse: float = 1.0
    seed: int = 0
    checkpoint_every: int = 200
    held_out: float = 0.1     # of the sequences, for the validation loss in the history (at most 64 samples used)
    arch: str = "unet"        # build_net's


def loss_terms(net, feats, gt, cov, nz, shading: Shading = Shading()) -> dict:
    """Over covered pixels: AO L1 and RMSE of the network's and of the bilateral result, colour (grey) L1."""
    import torch

    bil = plane(feats, "ao_bilateral")[:, 0]
    pred = torch.clamp(bil + unfold(net(feats))[:, 0], 0.0, 1.0)
    m = (cov > 0).float()
    denom = m.sum().clamp_min(1.0)
    grey = shading.ambient + shading.diffuse * nz.abs()
    mean = lambda e: (e * m).sum() / denom
    return dict(ao_l1=mean((pred - gt).abs()), colour_l1=mean((pred - gt).abs() * grey),
                ao_rmse=mean((pred - gt) ** 2).clamp_min(1e-12).sqrt(),
                bilateral_ao_l1=mean((bil - gt).abs()), bilateral_ao_rmse=mean((bil - gt) ** 2).sqrt())


def held_out_split(n: int, data_paths: list[str], cfg: AOTrainConfig, rng: np.random.Generator) -> tuple:
    """(validation, training) sample indices: whole sequences held out, cfg.held_out of them (at most 64 samples
    used); the frames of one sequence are alike, so a frame of a trained sequence would flatter."""
    per = len(json.loads(str(np.load(data_paths[0])["config"]))["sample_frames"])
    seqs = rng.permutation(n // per)
    val_seq = np.sort(seqs[:max(1, int(cfg.held_out * len(seqs)))])
    val = np.zeros(n, bool)
    val[(val_seq[:, None] * per + np.arange(per)).ravel()] = True
    return np.flatnonzero(val)[:64], np.flatnonzero(~val)


def scores(net, data: dict, idx: np.ndarray) -> dict:
    """loss_terms over the samples idx (in batches of 16), averaged."""
    import torch

    net.eval()
    with torch.no_grad():
        vals = [loss_terms(net, *(torch.from_numpy(data[k][idx[i:i + 16]].astype(np.float32))
                                  for k in SAMPLE_KEYS))
                for i in range(0, len(idx), 16)]
    net.train()
    return {k: float(np.mean([v[k].item() for v in vals])) for k in vals[0]}


def train(cfg: AOTrainConfig, data_paths: list[str], run_dir: str, threads: int | None = None, log=print) -> str:
    """Train (resuming from run_dir/last.pt when its config matches); returns the checkpoint path."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    data = load_data(data_paths)
    rng = np.random.default_rng(cfg.seed)
    val_idx, train_idx = held_out_split(len(data["gt"]), data_paths, cfg, rng)
    torch.manual_seed(cfg.seed)
    net = build_net(cfg.arch)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    os.makedirs(run_dir, exist_ok=True)
    ckpt = os.path.join(run_dir, "last.pt")
    step, history = 0, []
    if os.path.exists(ckpt):
        ck = torch.load(ckpt, map_location="cpu", weights_only=True)
        if ck["config"] == json.dumps(asdict(cfg)) and ck.get("planes") == list(aosr.NET_PLANES):
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            step, history = int(ck["step"]), json.loads(ck["history"])
            log(f"resumed at step {step}")
    tensors = lambda idx: [torch.from_numpy(data[k][idx].astype(np.float32))
                           for k in SAMPLE_KEYS]

    def save():
        with atomic_write(ckpt, ".pt") as tmp:
            torch.save(dict(model=net.state_dict(), optimizer=opt.state_dict(), step=step,
                            config=json.dumps(asdict(cfg)), history=json.dumps(history),
                            planes=list(aosr.NET_PLANES)), tmp)

    t0 = time.time()
    while step < cfg.steps:
        for group in opt.param_groups:   # cosine decay
            group["lr"] = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * step / cfg.steps))
        idx = rng.choice(train_idx, cfg.batch, replace=False)
        feats, gt, cov, nz = tensors(idx)
        if rng.random() < 0.5:   # mirror x: columns of blocks and of sub-pixels reversed, normal.x negated
            feats, gt, cov, nz = (mirror_x(feats), gt.flip(-1), cov.flip(-1), nz.flip(-1))
        t = loss_terms(net, feats, gt, cov, nz)
        loss = t["ao_l1"] + cfg.w_colour * t["colour_l1"] + cfg.w_rmse * t["ao_rmse"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            v = scores(net, data, val_idx)
            history.append(dict(step=step, train_ao_l1=t["ao_l1"].item(), **{f"val_{k}": x for k, x in v.items()},
                                seconds=round(time.time() - t0, 1)))
            log(f"step {step}: val AO L1 {v['ao_l1']:.5f} (bilateral {v['bilateral_ao_l1']:.5f}), RMSE "
                f"{v['ao_rmse']:.5f} ({v['bilateral_ao_rmse']:.5f}), colour L1 {v['colour_l1']:.5f}")
            save()
    return ckpt


def mirror_x(feats):
    """Mirror folded features left-right: LR columns reversed, sub-pixel columns reversed, normal.x negated."""
    n, C, h, w = feats.shape
    f = FACTOR
    x = feats.reshape(n, C // (f * f), f, f, h, w).flip(-1).flip(3)
    x = x.reshape(n, C, h, w).clone()
    nx = aosr.NET_PLANES.index("view_normal.x")
    x[:, nx * f * f:(nx + 1) * f * f] *= -1
    return x


def export_graph(net, path: str) -> None:
    """net as ONNX at path (atomically): input features (n, CHANNELS, 4h, 4w) -> residual, dynamic n, h, w."""
    import torch

    from .export import OPSET

    n, h, w = torch.export.Dim("n", min=1, max=64), torch.export.Dim("h", min=1), torch.export.Dim("w", min=1)
    with atomic_write(path, ".onnx") as tmp:
        prog = torch.onnx.export(net, (torch.zeros(2, CHANNELS, 16, 24),), dynamo=True, opset_version=OPSET,
                                 input_names=["features"], output_names=["residual"],
                                 dynamic_shapes={"x": {0: n, 2: 4 * h, 3: 4 * w}})
        prog.save(tmp, external_data=False)


def export(ckpt: str, out_dir: str, data_paths: list[str], log=print) -> str:
    """models/isosr_ao_x4.onnx and its card; checks onnxruntime against torch on stored inputs."""
    import torch

    import onnxruntime as ort

    from .export import OPSET, cpu_name, git_commit

    ck = torch.load(ckpt, map_location="cpu", weights_only=True)
    cfg = AOTrainConfig(**json.loads(ck["config"]))   # (a checkpoint from before `arch` gets the default, unet)
    net = build_net(cfg.arch)
    net.load_state_dict(ck["model"])
    net.eval()
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"isosr_ao_x{FACTOR}.onnx")
    export_graph(net, path)
    data = load_data(data_paths)
    x = data["features"][:4].astype(np.float32)
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    with torch.no_grad():
        diff = float(np.abs(sess.run(["residual"], {"features": x})[0] - net(torch.from_numpy(x)).numpy()).max())
    if not diff < 1e-3:
        raise IsoSRError(f"ONNX export differs from torch by {diff}")
    history = json.loads(ck["history"])
    final = history[-1] if history else None
    # AO PSNR over the bilateral result (the baseline to beat) on the held-out sequences, and on as many training
    # samples (how well it fits what it saw)
    gain = lambda t: round(20 * math.log10(t["bilateral_ao_rmse"] / t["ao_rmse"]), 3) \
        if t["bilateral_ao_rmse"] > 0 else None   # (a filter without error: nothing to gain)
    val_idx, train_idx = held_out_split(len(data["gt"]), data_paths, cfg, np.random.default_rng(cfg.seed))
    spread = train_idx[np.linspace(0, len(train_idx) - 1, len(val_idx)).astype(int)]   # over all the volumes
    fit = {split: scores(net, data, idx) for split, idx in (("held_out", val_idx), ("training", spread))}
    card = dict(name="isosr_ao_x4", factor=FACTOR, kind="ao-residual", arch=cfg.arch, inputs=list(aosr.NET_PLANES),
                input_channels=CHANNELS, parameters=int(sum(p.numel() for p in net.parameters())),
                train_config=asdict(cfg), data_config=json.loads(str(np.load(data_paths[0])["config"])),
                training_volumes=[os.path.splitext(os.path.basename(p))[0] for p in data_paths],
                held_out_volumes=list(VALIDATION_VOLUMES), final=final,
                ao_psnr_gain_db={split: gain(t) for split, t in fit.items()}, scores=fit,
                onnx_max_abs_diff=diff, opset=OPSET, commit=git_commit(), cpu=cpu_name(),
                machine=f"{platform.machine()}, {os.cpu_count()} cores")
    write_json_atomic(os.path.splitext(path)[0] + ".json", card)
    log(f"wrote {path} ({card['parameters']} parameters, ONNX vs torch {diff:.2e})")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training ao")
    ap.add_argument("step", choices=("dataset", "train", "export"))
    ap.add_argument("--volumes", default=default_volumes_dir())
    ap.add_argument("--cache", default=cache_dir())
    ap.add_argument("--sequences", type=int, default=AODataConfig.sequences_per_volume)
    ap.add_argument("--steps", type=int, default=AOTrainConfig.steps)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--arch", choices=ARCHS, default=AOTrainConfig.arch)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "models"))
    args = ap.parse_args(argv)
    data_dir = os.path.join(args.cache, "data")
    dcfg = AODataConfig(sequences_per_volume=args.sequences)
    try:
        if args.step == "dataset":
            make_dataset(dcfg, args.volumes, data_dir)
            return 0
        paths = sorted(os.path.join(data_dir, p) for p in os.listdir(data_dir) if p.endswith(".npz")) \
            if os.path.isdir(data_dir) else []
        if not paths:
            raise IsoSRError(f"no AO training data in {data_dir}: run `python -m isosr_addon.training ao dataset`")
        run = os.path.join(args.cache, "run" if args.arch == "unet" else f"run-{args.arch}")
        if args.step == "train":
            train(AOTrainConfig(steps=args.steps, arch=args.arch), paths, run, args.threads)
        else:
            export(os.path.join(run, "last.pt"), os.path.normpath(args.out), paths)
        return 0
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
