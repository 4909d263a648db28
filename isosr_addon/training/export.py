"""Export a trained checkpoint to ONNX (dynamic batch, height, width), check it against PyTorch on real validation
inputs, and write the model card (`models/isosr_<arch>_x4.json`; `evaluate` adds the validation metrics)."""
from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import warnings

import numpy as np
import torch

from ..ao import AO_RADIUS_FRACTION
from ..atomic import atomic_write, write_json_atomic
from ..errors import IsoSRError
from ..gbuffer import AO_DEFINITION
from ..passes import HR_CHANNELS, LR_CHANNELS
from ..sr import MODELS_DIR
from . import nets
from .graph import PASS_NAME, fold_file
from .dataset import default_cache_dir, load_split
from .train import default_run_dir

OPSET = 18
PARITY_TOLERANCE = 1e-4


def load_checkpoint(path: str) -> tuple[nets.SRNet, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    net = nets.build(ck["net_config"])
    net.load_state_dict(ck["model"])
    return net.eval(), ck


def export_onnx(net: nets.SRNet, path: str) -> None:
    """Write `net` as ONNX: inputs lr (n, 5, h, w), previous (n, 6, 4h, 4w); output hr (n, 6, 4h, 4w)."""
    n, h, w = torch.export.Dim("n", min=1, max=64), torch.export.Dim("h", min=2), torch.export.Dim("w", min=2)
    args = (torch.zeros(2, 5, 8, 12), torch.zeros(2, 6, 32, 48))
    with atomic_write(path, ".onnx") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(net, args, dynamo=True, opset_version=OPSET, input_names=["lr", "previous"],
                                 output_names=["hr"], verbose=False,
                                 dynamic_shapes={"lr": {0: n, 2: h, 3: w},
                                                 "previous": {0: n, 2: nets.FACTOR * h, 3: nets.FACTOR * w}})
        prog.save(tmp, external_data=False)


def parity(net: nets.SRNet, onnx_path: str, lr: np.ndarray, previous: np.ndarray) -> float:
    """Max |onnxruntime - torch| over the outputs for inputs (N, 5, h, w), (N, 6, 4h, 4w)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    out = sess.run(["hr"], {"lr": lr.astype(np.float32), "previous": previous.astype(np.float32)})[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(lr).float(), torch.from_numpy(previous).float()).numpy()
    return float(np.abs(out - ref).max())


def parity_inputs(cache: str, count: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Real inputs: validation LR frames 1 and their ground-truth previous HR frame warped (as at run time)."""
    from ..sr import upsample_flow, warp_previous

    data, _ = load_split(cache, "val")
    lr = data["lr"][:count, 1]
    prev = np.stack([warp_previous(data["hr"][i, 0].astype(np.float32), upsample_flow(data["flow"][i, 1], 4))
                     for i in range(count)])
    return lr, prev


def conv_flops(onnx_path: str, h: int = 64, w: int = 64) -> int:
    """Multiply-adds x 2 of every Conv in the graph for one (1, 5, h, w) LR input (shapes by ONNX inference)."""
    import onnx
    from onnx import shape_inference

    model = onnx.load(onnx_path)
    dims = {"lr": (1, 5, h, w), "previous": (1, 6, h * nets.FACTOR, w * nets.FACTOR)}
    for inp in model.graph.input:
        for d, v in zip(inp.type.tensor_type.shape.dim, dims[inp.name]):
            d.ClearField("dim_param")
            d.dim_value = v
    del model.graph.value_info[:]
    model = shape_inference.infer_shapes(model, data_prop=True)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(model.graph.value_info) + list(model.graph.output)}
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    total = 0
    for node in model.graph.node:
        if node.op_type == "Conv":
            cout, cin_g, kh, kw = weights[node.input[1]]
            out = shapes[node.output[0]]
            if not all(out):
                raise IsoSRError(f"shape inference left {node.output[0]} unknown")
            total += 2 * cout * cin_g * kh * kw * out[2] * out[3]
    return total


def git_commit() -> str:
    root = os.path.dirname(MODELS_DIR)
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True).stdout.strip()
        return sha + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def model_card(ck: dict, onnx_name: str, max_diff: float, note: str | None = None) -> dict:
    tc, dc = ck["train_config"], ck["dataset_config"]
    train_seqs = sum(d["sequences"] for d in ck["datasets"])
    return {
        "name": onnx_name[:-5],
        "file": onnx_name,
        "architecture": dict(ck["net_config"], description=nets.ARCHS[ck["net_config"]["arch"]].__doc__.strip()),
        "parameters": ck["parameters"],
        "factor": nets.FACTOR,
        "opset": OPSET,
        "inputs": {
            "lr": {"shape": ["n", 5, "h", "w"], "channels": list(LR_CHANNELS)},
            "previous": {"shape": ["n", 6, "4h", "4w"], "channels": list(HR_CHANNELS),
                         "meaning": "previous output warped to this frame by the bilinearly upsampled LR flow "
                                    "(isosr_addon.sr.warp_previous); zeros on a first frame"},
        },
        "outputs": {"hr": {"shape": ["n", 6, "4h", "4w"], "channels": list(HR_CHANNELS),
                           "meaning": "final encoding (clamped, normals unit): feed it back warped as `previous`"}},
        "encodings": {
            "mask": "2 * coverage - 1, in [-1, 1] (isosr_addon.passes.mask_from_coverage)",
            "view_normal": "outward unit normal in camera space (x right, y up, z towards the eye); 0 on background",
            "depth": "view-axis depth normalized to [0, 1] over the bounding sphere's depth span along the whole "
                     "camera path, background 1 (isosr_addon.passes.depth_range / normalize_depth)",
            "ao": "1 open .. 0 occluded; " + AO_DEFINITION,
        },
        "ao_radius": f"{AO_RADIUS_FRACTION} x the diagonal of the volume's active bounding box (isosr_addon.ao)",
        "training": {
            "volumes": ck["datasets"],
            "sequences": train_seqs,
            "frames_per_sequence": dc["frames"],
            "lr_crop": dc["crop"], "hr_crop": dc["crop"] * nets.FACTOR,
            "lr_samples_per_pixel": 1,
            "hr_samples_per_pixel": dc["ssaa"] ** 2,
            "hr_ao_rays": dc["ao_samples"],
            "dataset_config": dc,
            "train_config": tc,
            "steps": ck["step"],
            "epochs": round(ck["step"] * tc["batch"] / max(train_seqs, 1), 2),
            "wall_time_s": round(ck["seconds"]),
            "hardware": ck["hardware"] if ck["device"] != "cpu" else f"{cpu_name()} ({ck['hardware']})",
            "note": note,
            "final_loss": ck["history"][-1] if ck["history"] else None,
        },
        "code_commit": git_commit(),
        "exported": datetime.date.today().isoformat(),
        "onnx_vs_torch_max_abs_diff": max_diff,
        "graph_passes": [PASS_NAME],
    }


def add_flops(card: dict, onnx_path: str) -> dict:
    card["flops_per_lr_pixel"] = round(conv_flops(onnx_path) / (64 * 64))
    card["flops_note"] = "2 x multiply-adds of the Conv nodes per LR pixel (ONNX shape inference at 64x64 LR)"
    return card


def export(checkpoint: str, out_dir: str, cache: str, log=print, note: str | None = None) -> str:
    net, ck = load_checkpoint(checkpoint)
    name = f"isosr_{ck['net_config']['arch']}_x{nets.FACTOR}.onnx"
    path = os.path.join(out_dir, name)
    os.makedirs(out_dir, exist_ok=True)
    export_onnx(net, path)
    fold_file(path, path)
    diff = parity(net, path, *parity_inputs(cache))
    if not diff <= PARITY_TOLERANCE:
        raise IsoSRError(f"onnxruntime and torch disagree by {diff:.3g} (> {PARITY_TOLERANCE}) for {path}")
    card_path = path[:-5] + ".json"
    card = add_flops(model_card(ck, name, diff, note), path)
    if os.path.exists(card_path):  # keep the validation section of an earlier evaluation of the same weights
        old = json.load(open(card_path))
        if old.get("training", {}).get("steps") == card["training"]["steps"] and "validation" in old:
            card["validation"] = old["validation"]
    write_json_atomic(card_path, card)
    log(f"wrote {path} and {card_path} (onnx vs torch max diff {diff:.2e})")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training export", description=__doc__.split("\n")[0])
    ap.add_argument("arch", choices=list(nets.ARCHS))
    ap.add_argument("--checkpoint", help="default: ~/.cache/isosr/runs/ARCH/final.pt")
    ap.add_argument("--out", default=MODELS_DIR)
    ap.add_argument("--cache", default=default_cache_dir())
    ap.add_argument("--note", help="a line for the card's training section (how the run was done)")
    a = ap.parse_args(argv)
    ckpt = a.checkpoint or os.path.join(default_run_dir(a.arch), "final.pt")
    try:
        if not os.path.exists(ckpt):
            raise IsoSRError(f"no checkpoint {ckpt}: train first (python -m isosr_addon.training train --arch {a.arch})")
        export(ckpt, a.out, a.cache, note=a.note)
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    return 0
