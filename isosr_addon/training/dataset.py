"""Training data for the super-resolution networks: short camera sequences of LR passes and their 4x ground truth.

Needs only the engine (numpy + numba), no torch, so the same command runs on any machine. One sequence:
- a random isovalue in the volume's meaningful range (`iso_range`), a random camera looking at the volume and
  moving a little over `frames` frames (`sequence_cameras`), on a virtual LR frame of `full` x `full` pixels;
- a `crop` x `crop` LR window whose first frame is at least `min_coverage` covered; the LR and HR passes are
  rendered for that window only, through `Camera.crop` (exactly the window of the full frame, HR 4x finer);
- LR: 1 sample per pixel, no AO (and AO at LR for the validation split, which the classical baselines use);
  HR: `ssaa` x `ssaa` samples per pixel (antialiased coverage) and AO with `ao_samples` rays (validation:
  `val_ao_samples`, the reference count);
- LR flow of each frame towards the previous one (flow.py; frame 0 has zero flow).

Arrays per shard (one .npz per volume, S sequences, T frames), encodings of passes.py:
  lr (S, T, 5, c, c) float32, hr (S, T, 6, 4c, 4c) float16, flow (S, T, 2, c, c) float32 (LR pixels, y up),
  lr_ao (S, T, c, c) float32 (validation only), depth_range (S, 2) float64, iso (S,) float64.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..ao import DEFAULT_AO_SAMPLES
from ..camera import Camera, look_at
from ..atomic import atomic_write
from ..errors import IsoSRError
from ..flow import screen_flow
from ..gbuffer import centre_depth
from ..passes import depth_range, network_channels
from ..raycast import render_gbuffer
from ..volume import Volume, load_volume

FACTOR = 4
DATASET_VERSION = 1
# Held out of training: two CTs, a voxelized CAD part (the demo volume) and a simulation.
VALIDATION_VOLUMES = ("engine", "tooth", "vtk_nut", "vtk_neghip")


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that determines the generated data (stored with each shard; a change regenerates it)."""

    seed: int = 0
    frames: int = 10
    crop: int = 32            # LR crop side; HR is FACTOR x larger
    full: int = 128           # LR side of the virtual frame the crop is taken from
    min_coverage: float = 0.5
    ssaa: int = 2             # HR ground truth: ssaa x ssaa sub-samples per pixel
    ao_samples: int = 64      # training ground truth (L1 learns through the noise); validation: val_ao_samples
    val_ao_samples: int = DEFAULT_AO_SAMPLES
    train_sequences: int = 40
    val_sequences: int = 12
    version: int = DATASET_VERSION


def default_volumes_dir() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    return os.path.normpath(os.path.join(here, "..", "..", "..", "shared", "volumes"))


def default_cache_dir() -> str:
    return os.path.join(os.environ.get("ISOSR_CACHE", os.path.expanduser("~/.cache/isosr")), "dataset")


def iso_range(volume: Volume) -> tuple[float, float]:
    """Meaningful isovalues: the 25th..90th percentile of the voxels that differ from the background."""
    vals = volume.values[volume.values != volume.background]
    if vals.size == 0:
        raise IsoSRError(f"{volume.path}: every voxel equals the background, no isosurface to train on")
    lo, hi = np.quantile(vals, [0.25, 0.9])
    return float(lo), float(hi)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def sequence_cameras(rng: np.random.Generator, volume: Volume, frames: int, side: int) -> list[Camera]:
    """A smooth random camera path: a random view of the bounding sphere from 0.45..1.1 x the distance that
    fits it, rotating 3..15 degrees about a random axis through the target, dollying +-10%, over `frames`."""
    centre, radius = volume.bounding_sphere()
    fov = math.radians(rng.uniform(30.0, 50.0))
    base = Camera(width=side, height=side).with_fov(fov)
    fit = 1.05 / math.sin(0.5 * fov)
    dist0 = radius * fit * rng.uniform(0.45, 1.1)
    dist1 = dist0 * rng.uniform(0.9, 1.1)
    target = centre + 0.3 * radius * _unit(rng) * rng.uniform() ** (1 / 3)
    direction = _unit(rng)
    axis = np.cross(direction, _unit(rng))
    total = math.radians(rng.uniform(3.0, 15.0))
    up = _unit(rng) * 0.3 + np.array([0.0, 0.0, 1.0])
    clip_start = 1e-3 * radius
    cams = []
    for i in range(frames):
        s = i / max(frames - 1, 1)
        d = _rotation(axis, total * s) @ direction
        pos = target + (dist0 + (dist1 - dist0) * s) * d
        cams.append(replace(base, matrix_world=look_at(pos, target, up), clip_start=clip_start,
                            clip_end=10.0 * (dist0 + dist1 + 2 * radius)))
    return cams


def _covered_window(coverage: np.ndarray, crop: int, min_coverage: float, rng) -> tuple[int, int] | None:
    """(x0, y0) of a random crop x crop window (rows top first) with mean coverage >= min_coverage."""
    c = np.pad(np.cumsum(np.cumsum(coverage, 0), 1), ((1, 0), (1, 0)))
    sums = c[crop:, crop:] - c[:-crop, crop:] - c[crop:, :-crop] + c[:-crop, :-crop]
    rows, cols = np.nonzero(sums >= min_coverage * crop * crop)
    if rows.size == 0:
        return None
    k = rng.integers(rows.size)
    return int(cols[k]), int(rows[k])


def render_sequence(volume: Volume, cfg: DatasetConfig, rng: np.random.Generator, validation: bool,
                    tries: int = 30) -> dict | None:
    """One training sequence (see the module docstring) or None when `tries` random views found no window."""
    lo, hi = iso_range(volume)
    centre, radius = volume.bounding_sphere()
    for _ in range(tries):
        iso = float(rng.uniform(lo, hi))
        cams = sequence_cameras(rng, volume, cfg.frames, cfg.full)
        first = render_gbuffer(volume, cams[0], iso)
        window = _covered_window(first.coverage, cfg.crop, cfg.min_coverage, rng)
        if window is not None:
            break
    else:
        return None
    x0, y0 = window
    lr_cams = [c.crop(x0, y0, cfg.crop, cfg.crop) for c in cams]
    hr_cams = [c.crop(x0, y0, cfg.crop, cfg.crop, scale=FACTOR) for c in cams]
    near, far = depth_range(centre, radius, cams)
    ao_seed = int(rng.integers(2**31))
    ao_samples = cfg.val_ao_samples if validation else cfg.ao_samples
    T, c = cfg.frames, cfg.crop
    out = dict(lr=np.zeros((T, 5, c, c), np.float32), hr=np.zeros((T, 6, c * FACTOR, c * FACTOR), np.float16),
               flow=np.zeros((T, 2, c, c), np.float32), lr_ao=np.zeros((T, c, c), np.float32),
               depth_range=np.array([near, far]), iso=iso, window=np.array(window))
    for t in range(T):
        lr = render_gbuffer(volume, lr_cams[t], iso, ao_samples=ao_samples if validation else 0, seed=ao_seed + t)
        hr = render_gbuffer(volume, hr_cams[t], iso, ssaa=cfg.ssaa, ao_samples=ao_samples, seed=ao_seed + t)
        out["lr"][t] = network_channels(lr, near, far)
        out["hr"][t] = network_channels(hr, near, far, with_ao=True)
        if validation:
            out["lr_ao"][t] = lr.ao
        if t > 0:
            f = screen_flow(lr.position, lr.coverage, lr_cams[t], lr_cams[t - 1], centre_depth(volume, lr_cams[t]))
            out["flow"][t] = np.moveaxis(f, -1, 0)
    return out


def _seed_for(cfg: DatasetConfig, name: str, index: int) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"{cfg.seed}:{name}:{index}".encode()).digest()[:8], "little")
    return np.random.default_rng(h)


def manifest_entries(volumes_dir: str) -> list[dict]:
    path = os.path.join(volumes_dir, "manifest.json")
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise IsoSRError(f"no manifest.json in {volumes_dir}: pass --volumes DIR with the shared volumes") from None


def shard_path(cache: str, split: str, name: str) -> str:
    return os.path.join(cache, f"v{DATASET_VERSION}", split, f"{name}.npz")


def generate_shard(entry: dict, volumes_dir: str, cfg: DatasetConfig, split: str, path: str, log=print) -> None:
    """Render all sequences of one volume and write them atomically to `path` (.npz)."""
    volume = load_volume(os.path.join(volumes_dir, entry["file"]), entry.get("grid"))
    n = cfg.val_sequences if split == "val" else cfg.train_sequences
    seqs, t0 = [], time.perf_counter()
    for i in range(n):
        s = render_sequence(volume, cfg, _seed_for(cfg, entry["name"], i), validation=split == "val")
        if s is not None:
            seqs.append(s)
    if not seqs:
        raise IsoSRError(f"{entry['name']}: no view with a covered {cfg.crop}x{cfg.crop} window")
    arrays = {k: np.stack([s[k] for s in seqs]) for k in seqs[0]}
    if split != "val":
        del arrays["lr_ao"]
    meta = dict(config=asdict(cfg), volume=entry["name"], file=entry["file"], sha256=entry.get("sha256"),
                split=split, sequences=len(seqs), seconds=time.perf_counter() - t0)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_write(path, ".npz") as tmp:   # np.savez appends .npz to names without it
        np.savez(tmp, meta=np.array(json.dumps(meta)), **arrays)
    log(f"{split} {entry['name']}: {len(seqs)} sequences in {meta['seconds']:.0f} s")


def shard_meta(path: str) -> dict:
    with np.load(path) as z:
        return json.loads(str(z["meta"]))


def generate(volumes_dir: str, cache: str, cfg: DatasetConfig, only: list[str] | None = None, log=print) -> list[str]:
    """Generate (or resume) the dataset; a shard is reused when its config matches. Returns shard paths."""
    paths = []
    for entry in manifest_entries(volumes_dir):
        if only and entry["name"] not in only:
            continue
        split = "val" if entry["name"] in VALIDATION_VOLUMES else "train"
        path = shard_path(cache, split, entry["name"])
        if os.path.exists(path) and shard_meta(path)["config"] == asdict(cfg):
            log(f"{split} {entry['name']}: cached")
        else:
            generate_shard(entry, volumes_dir, cfg, split, path, log)
        paths.append(path)
    return paths


def load_split(cache: str, split: str) -> tuple[dict[str, np.ndarray], list[dict]]:
    """All shards of a split concatenated along the sequence axis, and their metadata."""
    folder = os.path.join(cache, f"v{DATASET_VERSION}", split)
    if not os.path.isdir(folder):
        raise IsoSRError(f"no {split} data in {folder}: run `python -m isosr_addon.training dataset` first")
    parts, metas = [], []
    for name in sorted(os.listdir(folder)):
        if name.endswith(".npz") and ".tmp" not in name:
            with np.load(os.path.join(folder, name)) as z:
                parts.append({k: z[k] for k in z.files if k != "meta"})
                metas.append(json.loads(str(z["meta"])))
    if not parts:
        raise IsoSRError(f"no {split} shards in {folder}")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    data["volume_index"] = np.concatenate([np.full(len(p["iso"]), i) for i, p in enumerate(parts)])
    return data, metas


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training dataset", description=__doc__.split("\n")[0])
    ap.add_argument("--volumes", default=default_volumes_dir(), help="folder with manifest.json and the .vdb files")
    ap.add_argument("--cache", default=default_cache_dir(), help="output folder (default ~/.cache/isosr/dataset)")
    ap.add_argument("--only", nargs="*", help="volume names to (re)generate")
    for f, v in asdict(DatasetConfig()).items():
        if f != "version":
            ap.add_argument(f"--{f.replace('_', '-')}", type=type(v), default=v)
    a = ap.parse_args(argv)
    cfg = DatasetConfig(**{f: getattr(a, f) for f in asdict(DatasetConfig()) if f != "version"})
    try:
        generate(a.volumes, a.cache, cfg, a.only, log=lambda m: print(m, flush=True))
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    return 0
