"""The speed/accuracy trade: every way of getting the passes, timed on the same frames and scored against the
highest-quality reference (`python -m isosr_addon bench`, see cli.py).

Methods, each rendering all frames of the path in order (networks carry their recurrence):
- `reference`: ray-caster at full size, 2x2 samples per pixel, the largest AO ray count (scored: itself);
- `raycast AO k`: ray-caster at full size, 1 sample per pixel, k AO rays; `raycast no AO`: without AO; `..., edge
  AA`: the same with 2x2 samples at the edge pixels (`--edge-ssaa`, the geometry of the `HR + AO` rows);
- `LR + nearest|bilinear|bicubic`: pipeline with classical upscaling (AO rendered at LR with 64 rays);
- `LR + fast`: pipeline with the network (LR passes + flow + warp + inference + shading);
- `HR + AO ...` (`--sr ao`): geometry ray-cast at full size, AO at 1/4 size upscaled (bilinear, or jittered,
  accumulated and joint-bilateral filtered; aosr.py), 8 AO rays per sample;
- `Cycles k spp`: Cycles on the Volume-to-Mesh isosurface, AO pass with the same distance.
Timing: median over frames and runs of the seconds per frame (a method's runs stop early once it has spent
`slow_seconds`). Accuracy: frame_metrics (metrics.py) against the reference. Cycles' AO has no distance falloff,
so its AO and colour are also scored against the reference rendered without falloff (`vs_no_falloff`): that is
the AO error the network's is matched with.
"""
from __future__ import annotations

import os
import platform
import time

import numpy as np

from .ao import default_radius
from .atomic import atomic_write, write_json_atomic, write_text_atomic
from .metrics import frame_metrics
from .passes import depth_range, network_channels
from .pipeline import SRRenderer, SRSettings
from .raycast import render_gbuffer

# AO seed of the reference's frame 0 (frame i: + i), apart from every seed a scored row uses (the ray-cast rows:
# the frame index; --sr ao: the sub-frame index, and REFINE_SEED + it). A row with the reference's seed shares
# its per-pixel stratification, so its sample noise, and scores too high: 64 rays on vtk_neghip read 3.13 dB AO
# and 1.47 dB colour higher against a same-seed reference (bench/ao_sr_1080.json, this run and the one before).
REFERENCE_SEED = 1 << 28


def reference_gbuffer(scene, camera, iso=None, frame: int = 0, ao_samples: int = 256, **kw):
    """The reference passes of a bench frame: 2x2 spp, `ao_samples` AO rays, seeded apart from every scored row."""
    return render_gbuffer(scene, camera, iso, ssaa=2, ao_samples=ao_samples, seed=REFERENCE_SEED + frame, **kw)


def raycast_gbuffer(scene, camera, iso=None, frame: int = 0, ao_samples: int = 0, edge_ssaa: int = 0, **kw):
    """A bench's full-size ray-cast row of a frame (`raycast AO k`, `..., edge AA`): AO seeded by the frame index."""
    return render_gbuffer(scene, camera, iso, ao_samples=ao_samples, seed=frame, edge_ssaa=edge_ssaa, **kw)


def _median_time(fn, frames: int, runs: int, slow_seconds: float) -> tuple[float, list]:
    """Median seconds per frame of fn(i) over runs (stops early once slow_seconds are spent); last outputs."""
    times, outs, spent = [], [], 0.0
    for _ in range(runs):
        outs = []
        for i in range(frames):
            t0 = time.perf_counter()
            outs.append(fn(i))
            dt = time.perf_counter() - t0
            times.append(dt)
            spent += dt
        if spent > slow_seconds:
            break
    return float(np.median(times)), outs, len(times)


def peak_conv_gflops(threads: int | None = None, repeats: int = 5) -> float | None:
    """onnxruntime GFLOP/s of one large 3x3 convolution (64 -> 64 channels, 512 x 512): the machine's practical
    peak for the networks' main operation. None when the onnx package is missing."""
    try:
        from onnx import TensorProto, helper
    except ImportError:
        return None
    import onnxruntime as ort

    c, s = 64, 512
    w = helper.make_tensor("w", TensorProto.FLOAT, [c, c, 3, 3], np.random.default_rng(0).normal(
        size=c * c * 9).astype(np.float32) * 0.05)
    node = helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])
    graph = helper.make_graph([node], "conv", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, c, s, s])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, c, s, s])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or os.cpu_count() or 1
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).random((1, c, s, s), dtype=np.float32)
    sess.run(None, {"x": x})
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, {"x": x})
        ts.append(time.perf_counter() - t0)
    return 2 * c * c * 9 * s * s / float(np.median(ts)) / 1e9


AO_SR_METHODS = {   # --sr ao at equal rays: the classical baseline and the accumulating joint bilateral
    "HR + AO bilinear (LR AO 8)": SRSettings(sr="ao", ao_upscale="bilinear", ao_rays=8),
    "HR + AO bilateral (8 rays, temporal)": SRSettings(sr="ao", ao_upscale="bilateral", ao_rays=8),
}


def pipeline_methods(classical=("nearest", "bilinear", "bicubic"), networks=("fast",),
                     ao_sr=tuple(AO_SR_METHODS)) -> list[tuple[str, str, SRSettings]]:
    """(method name, kind, settings) of every pipeline method the bench runs."""
    return ([(f"LR + {m}", "classical", SRSettings(upscale=m)) for m in classical] +
            [(f"LR + {m}", "network", SRSettings(model=m)) for m in networks] +
            [(m, "ao-sr", AO_SR_METHODS[m]) for m in ao_sr])


def run_bench(volume, iso: float, cameras, ao_counts=(16, 64, 256), networks=("fast",),
              classical=("nearest", "bilinear", "bicubic"), cycles_samples=(1, 4, 16, 64), runs: int = 3,
              slow_seconds: float = 120.0, log=print, ao_sr=tuple(AO_SR_METHODS)) -> dict:
    N = len(cameras)
    centre, radius = volume.bounding_sphere()
    near, far = depth_range(centre, radius, cameras)
    enc = lambda g: network_channels(g, near, far, with_ao=True)   # no AO pass: AO 1 (unshadowed)
    rows = []

    def add(name, kind, secs, outs, n_timed, extra=None):
        rows.append(dict(method=name, kind=kind, seconds_per_frame=secs, timed_frames=n_timed,
                         frames=outs, **(extra or {})))
        log(f"{name}: {secs:.3f} s/frame ({n_timed} timed frames)")

    top = max(ao_counts)
    secs, ref, n = _median_time(lambda i: reference_gbuffer(volume, cameras[i], iso, i, top), N, runs,
                                slow_seconds)
    add(f"reference (2x2 spp, AO {top})", "reference", secs, [enc(g) for g in ref], n)
    for edge, tag in ((0, ""), (SRSettings().edge_ssaa, ", edge AA")):
        for k in sorted(ao_counts) + [0]:
            secs, outs, n = _median_time(lambda i: raycast_gbuffer(volume, cameras[i], iso, i, k, edge), N, runs,
                                         slow_seconds)
            add(f"raycast AO {k}{tag}" if k else f"raycast no AO{tag}", "raycast", secs, [enc(g) for g in outs], n)

    flops = {}
    for label, kind, settings in pipeline_methods(classical, networks, ao_sr):
        rend = SRRenderer(volume, iso, cameras, settings)
        if rend.model is not None:
            flops[label] = rend.model.card.get("flops_per_lr_pixel")
        stage_log, pixel_log = [], []

        def frame(i, rend=rend, stage_log=stage_log, pixel_log=pixel_log):
            f = rend.render(i, vector=False)
            stage_log.append(f.timings)
            pixel_log.append(rend.network_pixels)
            return f.gbuffer
        # a fresh recurrence per run: render(0) resets the state, frames follow in order
        secs, outs, n = _median_time(frame, N, runs, slow_seconds)
        pixels = float(np.median(pixel_log))
        stages = {k: float(np.median([t[k] for t in stage_log if k in t])) for k in stage_log[-1]}
        extra = {"stages": stages}
        if rend.model is not None and flops[label]:   # the network runs on its region only (pipeline.py)
            lr = rend.lr_cameras[0]
            extra["network_region_fraction"] = pixels / (lr.width * lr.height)
            extra["gflops_per_frame"] = flops[label] * pixels / 1e9
            extra["achieved_gflops_per_s"] = extra["gflops_per_frame"] / stages["inference"]
        add(label, kind, secs, [enc(g) for g in outs], n, extra)

    if cycles_samples:
        try:
            from . import cycles_ref
            scene = cycles_ref.build_scene(volume.path, volume.grid_name, iso, default_radius(volume))
        except ImportError:
            scene = None
            log("Cycles: bpy is not available, skipped")
        if scene is not None:
            # Cycles' AO has no distance falloff: its AO is also scored against our reference without falloff
            no_falloff = [enc(reference_gbuffer(volume, cameras[i], iso, i, top, ao_falloff=False))
                          for i in range(N)]
            cycles_ref.render(scene, cameras[0].with_size(8, 8), 1)   # Volume to Mesh once, outside the timing
            for k in sorted(cycles_samples):
                secs, outs, n = _median_time(lambda i: cycles_ref.render(scene, cameras[i], k)[0], N, runs,
                                             slow_seconds)
                add(f"Cycles {k} spp", "cycles", secs, [enc(g) for g in outs], n)
            cycles_ref.remove_scene(scene)

    reference = rows[0]["frames"]
    ref_secs = rows[0]["seconds_per_frame"]
    for r in rows:
        per = [frame_metrics(p, g) for p, g in zip(r["frames"], reference)]
        r["metrics"] = {k: round(float(np.mean([m[k] for m in per])), 3) for k in per[0]}
        if r["kind"] == "cycles":
            own = [frame_metrics(p, g, ssim=False) for p, g in zip(r["frames"], no_falloff)]
            r["vs_no_falloff"] = {k: round(float(np.mean([m[k] for m in own])), 3) for k in ("ao_psnr", "colour_psnr")}
        r["speedup_vs_reference"] = ref_secs / r["seconds_per_frame"]
        r.pop("frames")
    return dict(rows=rows, peak_conv_gflops_per_s=peak_conv_gflops(),
                machine=f"{platform.machine()}, {os.cpu_count()} cores",
                size=[cameras[0].width, cameras[0].height], frames=N, runs=runs, iso=iso, volume=volume.path)


def targets(rows) -> dict:
    """Per network: speed-up over the reference, and over the cheapest Cycles sample count whose AO error (against
    the reference without falloff, Cycles' definition) is at most the network's (against the reference); None
    when no count matches."""
    out = {}
    cycles = sorted((r for r in rows if r["kind"] == "cycles" and "vs_no_falloff" in r),
                    key=lambda r: r["seconds_per_frame"])
    for r in rows:
        if r["kind"] != "network":
            continue
        match = next((c for c in cycles if c["vs_no_falloff"]["ao_psnr"] >= r["metrics"]["ao_psnr"]), None)
        out[r["method"]] = {
            "speedup_vs_reference": round(r["speedup_vs_reference"], 2),
            "matching_cycles": match["method"] if match else None,
            "speedup_vs_matching_cycles": round(match["seconds_per_frame"] / r["seconds_per_frame"], 2)
            if match else None,
        }
    return out


def pareto(rows, key="colour_psnr") -> list[str]:
    """Methods not beaten by another that is both faster and at least as accurate."""
    front = []
    for r in rows:
        if r["kind"] == "reference":
            continue
        beaten = any(o is not r and o["kind"] != "reference" and o["seconds_per_frame"] <= r["seconds_per_frame"]
                     and o["metrics"][key] >= r["metrics"][key] and
                     (o["seconds_per_frame"] < r["seconds_per_frame"] or o["metrics"][key] > r["metrics"][key])
                     for o in rows)
        if not beaten:
            front.append(r["method"])
    return front


def write_report(result: dict, out: str) -> None:
    """DIR/bench.json, bench.md (report_md) and bench.png of a run_bench result."""
    os.makedirs(out, exist_ok=True)
    result["pareto_colour_psnr"] = pareto(result["rows"])
    result["targets"] = targets(result["rows"])
    write_json_atomic(os.path.join(out, "bench.json"), result)
    write_text_atomic(os.path.join(out, "bench.md"), report_md(result))
    _plot(result, os.path.join(out, "bench.png"))


def report_md(result: dict) -> str:
    """The Markdown table and target lines of a bench.json (also README's generated block)."""
    cols = ["normal_psnr", "depth_psnr", "ao_psnr", "colour_psnr", "colour_ssim"]
    lines = [f"Bench: {os.path.basename(result['volume'])} iso {result['iso']}, {result['size'][0]}x"
             f"{result['size'][1]}, {result['frames']} frames, up to {result['runs']} runs, {result['machine']}.",
             "Scores against the reference (PSNR dB over covered pixels; colour over the frame).", "",
             "| method | s/frame | speed-up vs reference | " + " | ".join(cols) + " | GFLOP/s |",
             "|---" * (len(cols) + 4) + "|"]
    for r in result["rows"]:
        star = " *" if r["method"] in result["pareto_colour_psnr"] else ""
        g = r.get("achieved_gflops_per_s")
        scores = " | ".join(f"{r['metrics'][c]:.2f}" if "psnr" in c else f"{r['metrics'][c]:.3f}" for c in cols)
        lines.append(f"| {r['method']}{star} | {r['seconds_per_frame']:.3f} | {r['speedup_vs_reference']:.1f}x | "
                     f"{scores} | {f'{g:.1f}' if g else ''} |")
    if result.get("peak_conv_gflops_per_s"):
        lines += ["", f"Measured peak of onnxruntime on a 64->64 3x3 convolution at 512x512: "
                      f"{result['peak_conv_gflops_per_s']:.1f} GFLOP/s."]
    cyc = [r for r in result["rows"] if r["kind"] == "cycles" and "vs_no_falloff" in r]
    if cyc:
        lines += ["", "Cycles AO against the reference rendered without falloff (Cycles' AO definition): "
                  + ", ".join(f"{r['method']} {r['vs_no_falloff']['ao_psnr']:.2f} dB" for r in cyc) + "."]
    for name, t in result["targets"].items():
        cyc = (f"{t['speedup_vs_matching_cycles']:.1f}x faster than {t['matching_cycles']}, the cheapest Cycles "
               f"render whose AO is at least as accurate") if t["matching_cycles"] else \
            "no Cycles sample count in the run matches its AO error"
        lines.append(f"- {name}: {t['speedup_vs_reference']:.1f}x faster than the reference; {cyc}.")
    lines += ["", "`*`: on the Pareto front of time vs colour PSNR."]
    return "\n".join(lines) + "\n"


def _plot(result: dict, path: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    marks = {"reference": "*", "raycast": "o", "classical": "s", "network": "D", "cycles": "^", "ao-sr": "P"}
    for r in result["rows"]:
        if r["kind"] == "reference":
            continue
        ax.scatter(r["seconds_per_frame"], r["metrics"]["colour_psnr"], marker=marks[r["kind"]], s=50,
                   edgecolors="black" if r["method"] in result["pareto_colour_psnr"] else "none")
        ax.annotate(r["method"], (r["seconds_per_frame"], r["metrics"]["colour_psnr"]), fontsize=7,
                    xytext=(4, 3), textcoords="offset points")
    front = sorted((r for r in result["rows"] if r["method"] in result["pareto_colour_psnr"]),
                   key=lambda r: r["seconds_per_frame"])
    ax.plot([r["seconds_per_frame"] for r in front], [r["metrics"]["colour_psnr"] for r in front], "k--", lw=0.8,
            label="Pareto front")
    ax.set(xscale="log", xlabel="seconds per frame (log)", ylabel="colour PSNR vs reference (dB)",
           title=f"{result['size'][0]}x{result['size'][1]}: time vs error")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
