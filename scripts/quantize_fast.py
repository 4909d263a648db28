"""Static int8 (QDQ) quantization of the fast network with onnxruntime's tools, and what it gives.

Calibration: the (lr, previous) inputs the fast network sees in orbits of training volumes (never the
validation ones). Evaluation: whole frames of orbits of the four validation volumes, frames 2+ (the network fed
its warped history), both models scored against the ray-caster at 2x2 samples; and inference time at the 1080p
LR size (480x270), fp32 and int8 alternated in one process.

    python scripts/quantize_fast.py --out bench/int8_fast.json [--model-dir DIR]
"""
import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon import sr  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.bench import reference_gbuffer  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.metrics import frame_metrics  # noqa: E402
from isosr_addon.passes import network_channels  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.training.dataset import VALIDATION_VOLUMES  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402

SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
SHIPPED = "int8 tail fp32"   # the variant --ship installs (see the docstring of main)
CALIBRATION = ("aneurism", "vtk_bolt", "vtk_carotid", "niivue_ct_head", "vtk_vase", "heptane_dehazed")


def manifest() -> dict:
    return {m["name"]: m for m in json.load(open(os.path.join(SHARED, "manifest.json")))}


def recorded_inputs(model: str, names, size, frames: int, distance=None) -> list:
    """(lr, previous) pairs the network `model` is fed along orbits of the named volumes."""
    man, feeds = manifest(), []
    for name in names:
        vol = load_volume(os.path.join(SHARED, man[name]["file"]))
        c, r = vol.bounding_sphere()
        cams = orbit_path(c, r, frames, *size, azimuth_start=30.0, azimuth_end=30.0 + 4 * frames,
                          elevation=25.0, distance=distance)
        ren = SRRenderer(vol, man[name]["otsu_isovalue"], cams, SRSettings(model=model, ao=False))
        run = ren.model.run
        ren.model.run = lambda lr, prev: (feeds.append((lr.copy(), prev.copy())), run(lr, prev))[1]
        for i in range(frames):
            ren._step(i)
        ren.model.run = run
    return feeds


def quantize(src: str, dst: str, feeds: list, exclude_tail: bool) -> None:
    """Conv nodes to int8 (QDQ); exclude_tail keeps the last conv (the residual the output adds) in float."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(feeds)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"lr": x[0][None], "previous": x[1][None]}

    here = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)   # onnxruntime's tools leave temporary files in the working folder
        try:
            pre = os.path.join(tmp, "pre.onnx")
            quant_pre_process(src, pre, skip_symbolic_shape=True)
            convs = [n.name for n in onnx.load(pre).graph.node if n.op_type == "Conv"]
            quantize_static(pre, os.path.join(tmp, "q.onnx"), Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["Conv"], nodes_to_exclude=convs[-1:] if exclude_tail else [])
            shutil.move(os.path.join(tmp, "q.onnx"), dst)
        finally:
            os.chdir(here)


def evaluate(models: dict, size, frames: int) -> dict:
    """Per validation volume: mean PSNRs of frames 2.. against the ray-caster at 2x2 samples (64 AO rays)."""
    man, out = manifest(), {}
    for name in VALIDATION_VOLUMES:
        vol, iso = load_volume(os.path.join(SHARED, man[name]["file"])), man[name]["otsu_isovalue"]
        c, r = vol.bounding_sphere()
        cams = orbit_path(c, r, frames, *size, azimuth_start=0.0, azimuth_end=2.0 * frames, elevation=25.0)
        rens = {m: SRRenderer(vol, iso, cams, SRSettings(model=p, network_ao="inferred")) for m, p in models.items()}
        scores = {m: [] for m in models}
        for i in range(frames):
            hr = {m: ren._step(i)[0] for m, ren in rens.items()}
            if i == 0:
                continue
            ren = next(iter(rens.values()))
            gt = network_channels(reference_gbuffer(vol, cams[i], iso, i, 64),
                                  ren.near, ren.far, with_ao=True)
            for m in models:
                scores[m].append(frame_metrics(hr[m][:, :size[1], :size[0]], gt, ssim=False))
        out[name] = {m: {k: float(np.mean([s[k] for s in v])) for k in v[0]} for m, v in scores.items()}
        print(name, json.dumps(out[name]), flush=True)
    return out


def timing(models: dict, runs: int) -> dict:
    """Median seconds of one inference at the 1080p LR size (480x270), the models alternated."""
    rng = np.random.default_rng(0)
    lr = rng.uniform(-1, 1, (5, 270, 480)).astype(np.float32)
    prev = rng.uniform(-1, 1, (6, 1080, 1920)).astype(np.float32)
    nets = {m: sr.SRModel(p) for m, p in models.items()}
    times = {m: [] for m in models}
    for net in nets.values():
        net.run(lr, prev)
    for _ in range(runs):
        for m, net in nets.items():
            t0 = time.perf_counter()
            net.run(lr, prev)
            times[m].append(time.perf_counter() - t0)
    return {m: float(np.median(t)) for m, t in times.items()}


def table(doc: dict, path: str) -> str:
    """Markdown: inference time and the PSNR change against the float model per validation volume."""
    t = doc["inference_1080p_s"]
    lines = [f"`{doc['command']}` ({path}): one inference at the 1080p LR size (480x270) on "
             f"{os.cpu_count()} cores, median of alternated runs, and the change of each pass's PSNR against the "
             f"float model on whole {doc['size'][0]}x{doc['size'][1]} frames 2-{doc['frames']} of an orbit "
             f"({doc['reference']}):", "",
             "| model | inference s | " + " | ".join(f"{v} colour / depth / AO dB" for v in VALIDATION_VOLUMES) + " |",
             "|---|---|" + "---|" * len(VALIDATION_VOLUMES)]
    for m, secs in t.items():
        ch = doc["change_vs_fp32_db"].get(m)
        cells = ["0 (itself)"] * len(VALIDATION_VOLUMES) if ch is None else [
            f"{ch['colour_psnr'][v]:+.2f} / {ch['depth_psnr'][v]:+.2f} / {ch['ao_psnr'][v]:+.2f}"
            for v in VALIDATION_VOLUMES]
        name = {"fp32": "fast (float)", SHIPPED: f"fast_int8 (shipped: {SHIPPED})"}.get(m, m)
        lines.append(f"| {name} | {secs:.3f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    """Both variants quantize every Conv (weights int8 per channel, activations uint8); the shipped one keeps the
    last conv in float, since the residual it produces is what depth and AO add to the upsampled LR values."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--model-dir", default=os.path.join(os.path.expanduser("~/.cache/isosr"), "int8"))
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--readme", help="write the table into this file's <!-- int8 --> block")
    ap.add_argument("--table", metavar="JSON", help="only regenerate the --readme table from this run's JSON")
    ap.add_argument("--ship", action="store_true", help=f"copy the {SHIPPED!r} variant and its card (with the "
                    "figures of this run) to models/isosr_fast_int8_x4.onnx")
    a = ap.parse_args()
    if a.table:
        if a.readme:
            from readme_block import replace_block

            replace_block(a.readme, "int8", table(json.load(open(a.table)), a.table))
        return 0
    size = tuple(int(v) for v in a.size.split("x"))
    os.makedirs(a.model_dir, exist_ok=True)
    src = sr.model_path("fast")
    t0 = time.perf_counter()
    feeds = recorded_inputs("fast", CALIBRATION, size, 4) + recorded_inputs("fast", CALIBRATION[:3], size, 2, 1.6)
    models = {"fp32": src}
    for variant, tail in (("int8", False), ("int8 tail fp32", True)):
        dst = os.path.join(a.model_dir, "isosr_fast_int8%s_x4.onnx" % ("_tailfp32" if tail else ""))
        quantize(src, dst, feeds, exclude_tail=tail)
        card = json.load(open(os.path.splitext(src)[0] + ".json"))
        card.update(name=os.path.basename(dst)[:-5], file=os.path.basename(dst),
                    quantization={"format": "QDQ", "weights": "int8 per channel", "activations": "uint8",
                                  "float_nodes": "the last conv" if tail else "none",
                                  "calibration": f"{len(feeds)} frames of orbits of {', '.join(CALIBRATION)}",
                                  "command": "python scripts/quantize_fast.py --out " + a.out})
        write_json_atomic(os.path.splitext(dst)[0] + ".json", card)
        models[variant] = dst
    print(f"quantized in {time.perf_counter() - t0:.1f} s from {len(feeds)} calibration frames", flush=True)
    result = {"command": "python scripts/quantize_fast.py " + " ".join(sys.argv[1:]),
              "inference_1080p_s": timing(models, a.runs), "size": list(size), "frames": a.frames,
              "reference": "ray-caster, 2x2 samples, 64 AO rays; frames 2+ scored",
              "sizes_bytes": {m: os.path.getsize(p) for m, p in models.items()}}
    print(json.dumps(result["inference_1080p_s"]), flush=True)
    result["volumes"] = evaluate(models, size, a.frames)
    result["change_vs_fp32_db"] = {
        m: {k: {v: result["volumes"][v][m][k] - result["volumes"][v]["fp32"][k] for v in VALIDATION_VOLUMES}
            for k in ("colour_psnr", "depth_psnr", "normal_psnr", "ao_psnr")} for m in models if m != "fp32"}
    write_json_atomic(a.out, result)
    print(json.dumps(result["change_vs_fp32_db"], indent=1))
    if a.ship:
        dst = os.path.join(sr.MODELS_DIR, "isosr_fast_int8_x4.onnx")
        shutil.copyfile(models[SHIPPED], dst)
        card = json.load(open(os.path.splitext(models[SHIPPED])[0] + ".json"))
        card.update(name="isosr_fast_int8_x4", file=os.path.basename(dst))
        card["quantization"].update(
            inference_1080p_s={"int8": result["inference_1080p_s"][SHIPPED], "fp32": result["inference_1080p_s"]["fp32"]},
            change_vs_fp32_db=result["change_vs_fp32_db"][SHIPPED], measured_in=a.out)
        write_json_atomic(os.path.splitext(dst)[0] + ".json", card)
        print(f"wrote {dst}")
    if a.readme:
        from readme_block import replace_block

        replace_block(a.readme, "int8", table(result, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
