"""Full-resolution geometry with super-resolved AO (`--sr ao`) against its baselines, on whole frames of the
held-out (validation) volumes, a slow orbit, scored against the reference (ray-caster, 2x2 spp, 256 AO rays,
seeded apart from every row it scores: bench.reference_gbuffer).

Every pipeline method renders all frames in order (the accumulation and the networks carry their state); the
reference and the full-resolution ray-casts (no state) render only the scored frames. All methods render in
lockstep, frame by frame, so the machine's drift in speed reaches every row alike. Seconds per frame: the
median over the frames rendered, each a shaded frame (the ray-casts' times include the shading that the
pipeline's frames include). Scores: frame_metrics (metrics.py) averaged over the scored frames, split into
frames before the 16-phase jitter cycle completes and frames 17+; flicker (metrics.flicker) at the --flicker
frames against the frame before, warped by the exact geometry's motion (flicker_mapping).

    python scripts/bench_ao.py [--size 1920x1080] [--frames 32] [--volumes engine,tooth,...] --out bench/ao_sr_1080.json
    python scripts/bench_ao.py --table bench/ao_sr_1080.json --readme README.md   # README tables from the JSON
"""
import argparse
import dataclasses
import functools
import json
import os
import platform
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon import aosr  # noqa: E402
from isosr_addon.atomic import atomic_write, write_json_atomic  # noqa: E402
from isosr_addon.bench import REFERENCE_SEED, pareto, raycast_gbuffer, reference_gbuffer  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.heap import keep_frame_memory  # noqa: E402
from isosr_addon.flow import flow_targets, flow_towards, warp  # noqa: E402
from isosr_addon.metrics import colour, flicker, frame_metrics  # noqa: E402
from isosr_addon.passes import depth_range, network_channels  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.training.dataset import VALIDATION_VOLUMES  # noqa: E402
from isosr_addon.volume import PAD, load_volume, volume_from_array  # noqa: E402

SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
DEFAULT_AO = "HR + AO bilateral, temporal (16 rays)"   # the default of --sr ao
NETWORK_ROW = "HR + AO network"   # the AO networks' rows: f"{NETWORK_ROW} (arch), temporal (N rays)"
PIPELINE = {
    "HR + AO bilinear (LR AO 16)": SRSettings(sr="ao", ao_upscale="bilinear", ao_rays=16),
    "HR + AO bilateral, one frame (16 rays)": SRSettings(sr="ao", ao_rays=16, temporal=False),
    DEFAULT_AO: SRSettings(sr="ao", ao_rays=16),
    "HR + AO bilateral, temporal (16 rays), no edge AA": SRSettings(sr="ao", ao_rays=16, edge_ssaa=0),
    "HR + AO bilateral, temporal (16 rays), mean, no normal fit": SRSettings(
        sr="ao", ao_rays=16, ao_filter=aosr.FilterSettings(normal_fit=None)),
    "HR + AO bilateral, temporal (16 rays), sigma 0.8": SRSettings(
        sr="ao", ao_rays=16, ao_filter=aosr.FilterSettings(sigma=0.8)),
    "HR + AO bilateral, temporal (16 rays), no refinement": SRSettings(
        sr="ao", ao_rays=16, ao_filter=aosr.FilterSettings(refine_spread=0.0)),
    "HR + AO bilateral, temporal (8 rays)": SRSettings(sr="ao", ao_rays=8),
    "HR + AO bilateral, temporal (1/2 size, 8 rays)": SRSettings(sr="ao", ao_rays=8, factor=2),
    "LR + bilinear (LR AO 64)": SRSettings(upscale="bilinear"),
    "LR + bilinear (LR AO 16)": SRSettings(upscale="bilinear", lr_ao_samples=16),
    "LR + bicubic (LR AO 16)": SRSettings(upscale="bicubic", lr_ao_samples=16),
    # the network rows below take the network's geometry as it is ("network"), except the default's
    "LR + fast network": SRSettings(model="fast", network_ao="inferred", network_geometry="network"),
    "LR + fast network, LR AO 16": SRSettings(model="fast", network_ao="rays", ao_rays=16, network_geometry="network"),
    "LR + fast network, accumulated AO 16": SRSettings(model="fast", network_ao="accumulated", ao_rays=16,
                                                       network_geometry="network"),
    "LR + fast network, accumulated geometry and AO 16": SRSettings(model="fast", ao_rays=16),   # the default
    # (whose resolved geometry's edge pixels are cast again 2x2, Accumulation; the classical one's too)
    "LR + fast network, accumulated geometry and AO 16, no edge AA": SRSettings(model="fast", ao_rays=16,
                                                                                edge_ssaa=0),
    "LR + bilinear, accumulated AO 16": SRSettings(upscale="bilinear", classical_ao="accumulated", ao_rays=16),
    "LR + bilinear, accumulated geometry and AO 16": SRSettings(
        upscale="bilinear", classical_ao="accumulated", classical_geometry="accumulated", ao_rays=16),
}
# the geometry network rows with measured AO, against the classical upscalers given the same LR AO rays
AGAINST_CLASSICAL = {"LR + fast network, LR AO 16": ("LR + bilinear (LR AO 16)", "LR + bicubic (LR AO 16)")}
# the accumulated AO (16 rays a block a frame, the same rays): against those and the bilinear upscaler given it
AGAINST_CLASSICAL["LR + fast network, accumulated AO 16"] = (
    "LR + bilinear (LR AO 16)", "LR + bicubic (LR AO 16)", "LR + bilinear, accumulated AO 16")
# and with the same ray-cast's hits resolved into the geometry: against the bilinear upscaler given both too
AGAINST_CLASSICAL["LR + fast network, accumulated geometry and AO 16"] = (
    "LR + bilinear (LR AO 16)", "LR + bicubic (LR AO 16)", "LR + bilinear, accumulated AO 16",
    "LR + bilinear, accumulated geometry and AO 16")
# stills: frame 1's camera alone, 1 and 16 jittered sub-frames (`--accumulate`)
STILLS = {"HR + AO bilateral": SRSettings(sr="ao"), "LR + fast network": SRSettings(model="fast")}
# the upscaled-geometry rows that get a `reference AO on:` row (their passes, the reference's AO)
BOUND_ON = ("LR + fast network, LR AO 16", "LR + bilinear (LR AO 16)", "LR + bicubic (LR AO 16)")
RAYCAST_AO = (8, 16, 64)
EDGE_SSAA = SRSettings().edge_ssaa   # the ray-cast rows with and without it: the AO modes' geometry has it
SHADING = SRSettings().shading
KEYS = ("normal_psnr", "ao_psnr", "colour_psnr", "colour_ssim")
FLICKER = ("mean |colour(t) - colour(t-1) warped to t| over the pixels seen in both frames (warped by the exact "
           "geometry's motion; the light follows the camera, so shading changes too), over the reference's")


def shared_volume(name: str):
    """(Volume, Otsu isovalue) of a volume of ../shared/volumes by its manifest name."""
    entry = {m["name"]: m for m in json.load(open(os.path.join(SHARED, "manifest.json")))}[name]
    return load_volume(os.path.join(SHARED, entry["file"])), float(entry["otsu_isovalue"])


# the modules a cached frame's pixels depend on: a change to any of them (a kernel's refinement, a seed) renders
# the frames again instead of scoring against those of older code
ENGINE_MODULES = ("ao", "bench", "camera", "kernels", "passes", "raycast", "scene", "volume")


def code_digest(paths) -> str:
    """Hash of the code of Python files without their docstrings and comments (their syntax trees): a docstring
    or comment edit keeps a cached frame, any change to the code renders it again. The tree's dump differs
    between Python versions, so each version keeps its own cache."""
    import ast
    import hashlib

    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            tree = ast.parse(f.read())
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body and \
                    isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and \
                    isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
        h.update(ast.dump(tree).encode())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)   # read once a run: the source does not change under a running bench
def engine_digest() -> str:
    """code_digest of ENGINE_MODULES (isosr_addon/*.py)."""
    return code_digest([os.path.join(ROOT, "isosr_addon", f"{name}.py") for name in ENGINE_MODULES])


def cached_frame(key: list, render) -> np.ndarray:
    """render() (a deterministic encoded frame), cached outside the work tree under a hash of the JSON key and of
    the engine's source (engine_digest)."""
    import hashlib

    digest = hashlib.sha256(json.dumps([engine_digest()] + list(key)).encode()).hexdigest()[:20]
    path = os.path.join(os.environ.get("ISOSR_CACHE", os.path.expanduser("~/.cache/isosr")), "bench-ref",
                        f"{digest}.npy")
    if os.path.exists(path):
        return np.load(path)
    frame = render()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_write(path, ".npy") as tmp:
        np.save(tmp, frame)
    return frame


def reference(vol, name: str, iso: float, cam, i: int, enc) -> np.ndarray:
    """The reference frame (bench.reference_gbuffer) in the network encoding, cached (same volume, camera and seed
    give the same frame)."""
    return cached_frame([name, iso, cam.to_dict(), i, "seed", REFERENCE_SEED + i],
                        lambda: enc(reference_gbuffer(vol, cam, iso, i)))


def floor(vol, name: str, iso: float, cam, i: int, rays: int, enc, edge_ssaa: int = 0,
          second: bool = False) -> np.ndarray:
    """The floor frame of 1-spp geometry (edge-supersampled with edge_ssaa > 1), `rays` AO rays a pixel: the exact
    AO of the pixels an upscaler of that geometry fills; encoded, cached. second: the same with other AO seeds
    (the floor's own noise is half their difference's MSE)."""
    key = ["floor", name, iso, cam.to_dict(), i, rays] + ([edge_ssaa] if edge_ssaa > 1 else []) + \
        (["second"] if second else [])
    return cached_frame(key, lambda: enc(render_gbuffer(vol, cam, iso, ao_samples=rays, edge_ssaa=edge_ssaa,
                                                        seed=(3000 if second else 2000) + i)))


def orbit(vol, size, frames: int, degrees: float):
    """The bench's camera path around vol (`frames` cameras `degrees` apart) and its encoding of a GBuffer into
    the network encoding that frame_metrics scores (depth normalized over the path's range)."""
    c, r = vol.bounding_sphere()
    cams = orbit_path(c, r, frames, *size, azimuth_start=30.0, azimuth_end=30.0 + degrees * (frames - 1),
                      elevation=25.0)
    near, far = depth_range(c, r, cams)
    return cams, lambda g: network_channels(g, near, far, with_ao=True)


def flicker_mapping(vol, iso: float, cam, prev_cam, t: int) -> tuple[np.ndarray, np.ndarray]:
    """How frame t's pixels move to frame t-1, from the exact geometry (1-spp ray-casts of both frames): flow
    (H, W, 2) towards t-1 (flow.py) and valid (H, W) bool, the fully covered pixels of t whose surface point is
    seen at t-1 (the warp's four taps there fully covered, their depth warped to t the point's within 1%). One
    mapping for every row: flicker is measured against the true motion, not a method's own."""
    g, gp = (raycast_gbuffer(vol, c, iso, k) for c, k in ((cam, t), (prev_cam, t - 1)))
    full = g.coverage >= 1.0
    flow = flow_towards(g.position.astype(np.float64), prev_cam)
    col, row, inside = flow_targets(flow, *g.shape)
    seen = full & inside
    for dr in (0, 1):   # the warp's 2x2 bilinear taps at t-1, all on the surface
        for dc in (0, 1):
            r = np.clip(np.floor(row).astype(np.int64) + dr, 0, g.shape[0] - 1)
            c = np.clip(np.floor(col).astype(np.int64) + dc, 0, g.shape[1] - 1)
            seen &= gp.coverage[r, c] >= 1.0
    z = prev_cam.project(g.position)[1]   # and the same surface: not occluded at t-1
    return flow, seen & (np.abs(warp(gp.depth, flow) - z) <= 0.01 * np.abs(z))


def upsample(vol, k: int):
    """The volume resampled k times finer per axis by trilinear interpolation (same world extent and surface)."""
    v = vol.values[PAD:-PAD, PAD:-PAD, PAD:-PAD]
    for axis in range(3):
        n = v.shape[axis]
        x = np.clip((np.arange(n * k) + 0.5) / k - 0.5, 0, n - 1)
        i0 = np.minimum(np.floor(x).astype(np.int64), n - 2)
        w = (x - i0).astype(np.float32).reshape([-1 if a == axis else 1 for a in range(3)])
        v = np.take(v, i0, axis) * (1 - w) + np.take(v, i0 + 1, axis) * w
    m = vol.index_to_world.copy()
    m[:3, :3] /= k
    m[:3, 3] += m[:3, :3] @ np.full(3, 0.5 * (1 - k)) + m[:3, :3] @ (k * (vol.index_origin + PAD))
    return volume_from_array(v, m, background=vol.background, grid_class=vol.grid_class, inside=vol.inside,
                             path=vol.path)


def evaluate(name: str, size, frames: int, degrees: float, scored: list[int], log, resample: int = 1,
             references_only: bool = False, ssaa: int = 1, raycast_ao=RAYCAST_AO, flicker_at=()) -> dict:
    vol, iso = shared_volume(name)
    if resample > 1:
        vol = upsample(vol, resample)
        name = f"{name} x{resample}"
    cams, enc = orbit(vol, size, frames, degrees)
    pairs = [t for t in flicker_at if 0 < t < frames]   # flicker between frames t-1 and t
    ref = {i: reference(vol, name, iso, cams[i], i, enc) for i in sorted({*scored, *pairs, *(t - 1 for t in pairs)})}
    if references_only:
        return {}
    rows = []
    mapping = {t: flicker_mapping(vol, iso, cams[t], cams[t - 1], t) for t in pairs}

    def mean_flicker(outs):
        return round(float(np.mean([flicker(colour(outs[t]), colour(outs[t - 1]), *mapping[t]) for t in pairs])),
                     5) if pairs else None

    def with_reference_ao(outs):   # a row's passes with the reference's AO
        return {i: np.concatenate([o[:5], ref[i][5:6]]) for i, o in outs.items()}

    def add(method, kind, secs, outs):
        per = {i: frame_metrics(outs[i], ref[i]) for i in scored}
        score = lambda idx: {k: round(float(np.mean([per[i][k] for i in idx])), 3) for k in KEYS} if idx else {}
        rows.append(dict(method=method, kind=kind, seconds_per_frame=round(secs, 4),
                         metrics=score(scored), metrics_before_17=score([i for i in scored if i < 16]),
                         metrics_17_on=score([i for i in scored if i >= 16]), flicker=mean_flicker(outs)))
        log(f"{name} {method}: {secs:.3f} s/frame, AO {rows[-1]['metrics']['ao_psnr']:.2f} dB, "
            f"colour {rows[-1]['metrics']['colour_psnr']:.2f} dB")

    spp = f"{ssaa}x{ssaa}-spp" if ssaa > 1 else "1-spp"
    raycasts = {}   # method -> (AO rays, edge_ssaa)
    for k in (0,) + tuple(raycast_ao):
        label = f"raycast AO {k}" if k else "raycast no AO"
        raycasts[label] = (k, 0)
        if EDGE_SSAA > ssaa:
            raycasts[f"{label}, edge AA"] = (k, EDGE_SSAA)
    pipelines = {}
    for method, settings in PIPELINE.items():
        if settings.sr == "ao" and ssaa > 1:   # the AO modes on the same supersampled geometry as the bound
            settings, method = dataclasses.replace(settings, ssaa=ssaa), f"{method}, {spp} geometry"
        pipelines[method] = SRRenderer(vol, iso, cams, settings)
    outs = {m: {} for m in (*raycasts, *pipelines)}
    ts = {m: [] for m in outs}
    # Lockstep: frame by frame, every method renders its frame i before any renders i + 1, so a drift of the
    # machine's speed (up to 1.5x within a run here) reaches every row alike and the ratios hold.
    for i in range(frames):
        if i in ref:
            for method, (k, edge) in raycasts.items():
                t0 = time.perf_counter()
                g = raycast_gbuffer(vol, cams[i], iso, i, k, edge, ssaa=ssaa)
                SHADING.frame(g, cams[i])   # timed as the pipeline's frames are: passes and the shaded Combined
                ts[method].append(time.perf_counter() - t0)
                outs[method][i] = enc(g)
        for method, rend in pipelines.items():
            t0 = time.perf_counter()
            g = rend.render(i, vector=False).gbuffer
            ts[method].append(time.perf_counter() - t0)
            if i in ref:
                outs[method][i] = enc(g)
    for method in raycasts:
        add(method, "raycast", float(np.median(ts[method])), outs[method])
        if raycasts[method][0] == 0:   # the bound of any AO upscaler on this geometry: its passes, ref AO
            geometry = f"{spp}, edge AA" if raycasts[method][1] else spp
            add(f"bound: {geometry} geometry + reference AO", "bound", float(np.median(ts[method])),
                with_reference_ao(outs[method]))
    for method, rend in pipelines.items():
        add(method, "ao-sr" if rend.settings.sr == "ao" else "geometry-sr", float(np.median(ts[method])),
            outs[method])
        if method in BOUND_ON:   # what exact AO would change on that row's upscaled geometry
            geometry = method.split(" (LR AO")[0].split(", LR AO")[0]
            add(f"reference AO on: {geometry} geometry", "bound", float(np.median(ts[method])),
                with_reference_ao(outs[method]))
    if 0 in ref:   # a still: `--accumulate 16` jittered sub-frames of frame 1's camera
        for label, settings in STILLS.items():
            if settings.geometry_network and not any(rend.settings.geometry_network for rend in pipelines.values()):
                continue   # (the network's stills with the network's rows)
            for acc in (1, 16):
                t0 = time.perf_counter()
                g = SRRenderer(vol, iso, [cams[0]], dataclasses.replace(settings, accumulate=acc)).render(
                    0, vector=False).gbuffer
                secs = time.perf_counter() - t0
                m = frame_metrics(enc(g), ref[0])
                m = {k: round(float(m[k]), 3) for k in KEYS}
                rows.append(dict(method=f"still: {label}, accumulate {acc}", kind="still",
                                 seconds_per_frame=round(secs, 4), metrics=m, metrics_before_17={}, metrics_17_on=m))
                log(f"{name} still {label} accumulate {acc}: {secs:.3f} s, colour {m['colour_psnr']:.2f} dB")
    front = pareto([r for r in rows if r["kind"] not in ("still", "bound")])
    return dict(volume=name, iso=iso, rows=rows, pareto_colour_psnr=front, voxels=list(vol.values.shape),
                flicker_frames=[t + 1 for t in pairs], reference_flicker=mean_flicker(ref),
                covered_fraction=round(float(np.mean([(ref[i][0] > -1).mean() for i in scored])), 4))


def table(doc: dict) -> str:
    """Markdown: per volume, seconds per frame and the frames-17+ scores of every method."""
    flickers = any(v.get("reference_flicker") for v in doc["volumes"])
    pairs = sorted({t for v in doc["volumes"] for t in v.get("flicker_frames", [])})
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, {doc['frames']}-frame orbit {doc['degrees_per_frame']} degrees "
             f"apart, scored frames {', '.join(str(i + 1) for i in doc['scored_frames'])} (17+: "
             f"{', '.join(str(i + 1) for i in doc['scored_frames'] if i >= 16)}); {doc['machine']}. "
             "`*`: on the time-vs-colour front of its volume. `still:` rows render frame 1 alone (scored on it). "
             "`bound:` no method, the best any AO upscaler can do on that geometry (its time is the geometry's). "
             "`reference AO on:` no method either, that row's upscaled geometry shaded with the reference's AO: what "
             "exact AO would change there (not a bound: on geometry that is off, another AO can score higher). "
             "`edge AA`: the pixels at silhouettes, depth steps and creases cast again with 2x2 samples "
             "(`--edge-ssaa 2`); the `HR + AO` rows have it, and the `accumulated geometry` rows (their resolved "
             "geometry's edge pixels, after the resolve), unless they say `no edge AA`." +
             (f" Flicker (t = {', '.join(map(str, pairs))}): {FLICKER} (the network issue asks <= 1.2)."
              if flickers else ""),
             "",
             "| volume | method | s/frame | normal PSNR | AO PSNR (17+) | colour PSNR (17+) | colour SSIM (17+) | "
             "AO PSNR (1-16) |" + (" flicker / reference's |" if flickers else ""), "|---" * (8 + flickers) + "|"]
    for v in doc["volumes"]:
        for r in v["rows"]:
            m, e = r["metrics_17_on"], r["metrics_before_17"]
            star = " *" if r["method"] in v["pareto_colour_psnr"] else ""
            early = f"{e['ao_psnr']:.2f}" if e else "-"
            fl = f" {r['flicker'] / v['reference_flicker']:.2f} |" if r.get("flicker") is not None and \
                v.get("reference_flicker") else " - |"
            lines.append(f"| {v['volume']} | {r['method']}{star} | {r['seconds_per_frame']:.3f} | "
                         f"{m['normal_psnr']:.2f} | {m['ao_psnr']:.2f} | {m['colour_psnr']:.2f} | "
                         f"{m['colour_ssim']:.4f} | {early} |" + (fl if flickers else ""))
    return "\n".join(lines)


def choice(doc: dict) -> str:
    """Markdown: per volume, the time-vs-colour front in order of time (what to pick for a time budget)."""
    lines = ["| volume | covered | fastest first: the methods no other beats on both time and colour PSNR |",
             "|---|---|---|"]
    for v in doc["volumes"]:
        rows = sorted((r for r in v["rows"] if r["method"] in v["pareto_colour_psnr"]),
                      key=lambda r: r["seconds_per_frame"])
        front = "; ".join(f"{r['method']} ({r['seconds_per_frame']:.2f} s, {r['metrics']['colour_psnr']:.1f} dB)"
                          for r in rows)
        lines.append(f"| {v['volume']} | {100 * v['covered_fraction']:.0f}% | {front} |")
    versus = "".join(f"\n\n{t}" for t in (against_filter(doc), against_classical(doc), against_raycast(doc)) if t)
    return "\n".join(lines) + "\n\n" + against_64(doc) + versus


def against_64(doc: dict) -> str:
    """Markdown: each AO-upscaling row against ray-casting 64 AO rays per pixel on the same geometry (with edge
    supersampling unless the row says `no edge AA`; colour, frames 17+; time), the `--sr ao` issue's target being
    within 1 dB at <= 1/8 of its time."""
    lines = ["| volume | method | against | colour vs it (17+) | time vs it | within 1 dB at <= 1/8 |",
             "|---|---|---|---|---|---|"]
    per_method = {}
    for v in doc["volumes"]:
        rows = {r["method"]: r for r in v["rows"]}
        for r in v["rows"]:
            name = "raycast AO 64" if "no edge AA" in r["method"] else "raycast AO 64, edge AA"
            ref = rows.get(name) or rows.get("raycast AO 64")
            if r["kind"] != "ao-sr" or ref is None:
                continue
            dc = r["metrics_17_on"]["colour_psnr"] - ref["metrics_17_on"]["colour_psnr"]
            ratio = r["seconds_per_frame"] / ref["seconds_per_frame"]
            ok = dc >= -1 and ratio <= 1 / 8
            per_method.setdefault(r["method"], []).append((dc, ratio, ok))
            lines.append(f"| {v['volume']} | {r['method']} | {ref['method']} | {dc:+.2f} dB | {ratio:.2f}x | "
                         f"{'yes' if ok else 'no'} |")
    lines.append("")
    for method, got in per_method.items():   # the summary the README's prose refers to
        dcs, ratios = [g[0] for g in got], [g[1] for g in got]
        lines.append(f"- {method}: {min(dcs):+.2f} to {max(dcs):+.2f} dB colour at {min(ratios):.2f}-"
                     f"{max(ratios):.2f}x the time; within 1 dB at <= 1/8 on {sum(g[2] for g in got)} of "
                     f"{len(got)} volumes.")
    return "\n".join(lines)


def against_filter(doc: dict) -> str:
    """Markdown: each AO network row against the default bilateral filter (AO and colour, frames 17+; time), the
    `--sr ao` issue's target being >= +1.5 dB AO and >= +1 dB colour at < 1.3x its time; '' without such rows."""
    lines = ["| volume | method | AO vs the filter (17+) | colour vs it (17+) | time vs it | target met |",
             "|---|---|---|---|---|---|"]
    for v in doc["volumes"]:
        ref = next((r for r in v["rows"] if r["method"] == DEFAULT_AO), None)
        for r in v["rows"] if ref is not None else ():
            if not r["method"].startswith(NETWORK_ROW):
                continue
            da = r["metrics_17_on"]["ao_psnr"] - ref["metrics_17_on"]["ao_psnr"]
            dc = r["metrics_17_on"]["colour_psnr"] - ref["metrics_17_on"]["colour_psnr"]
            ratio = r["seconds_per_frame"] / ref["seconds_per_frame"]
            ok = da >= 1.5 and dc >= 1 and ratio < 1.3
            lines.append(f"| {v['volume']} | {r['method']} | {da:+.2f} dB | {dc:+.2f} dB | {ratio:.2f}x | "
                         f"{'yes' if ok else 'no'} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def against_classical(doc: dict) -> str:
    """Markdown: each geometry network row of AGAINST_CLASSICAL against bilinear and bicubic upscaling given the
    same LR AO rays (normal, AO, colour PSNR and colour SSIM, frames 17+; time), the network issue's target being
    >= +2 dB on all three passes and a higher SSIM; '' without such rows."""
    keys = (("normal_psnr", "normal"), ("ao_psnr", "AO"), ("colour_psnr", "colour"))
    lines = ["| volume | method | against | " + " | ".join(f"{k} vs it (17+)" for _, k in keys) +
             " | colour SSIM vs it | time vs it | target met |", "|---" * 9 + "|"]
    for v in doc["volumes"]:
        rows = {r["method"]: r for r in v["rows"]}
        for method, baselines in AGAINST_CLASSICAL.items():
            for base in baselines:
                if method not in rows or base not in rows:
                    continue
                a, b = rows[method]["metrics_17_on"], rows[base]["metrics_17_on"]
                d = [a[k] - b[k] for k, _ in keys]
                ds = a["colour_ssim"] - b["colour_ssim"]
                ratio = rows[method]["seconds_per_frame"] / rows[base]["seconds_per_frame"]
                ok = min(d) >= 2 and ds > 0
                lines.append(f"| {v['volume']} | {method} | {base} | " + " | ".join(f"{x:+.2f} dB" for x in d) +
                             f" | {ds:+.4f} | {ratio:.2f}x | {'yes' if ok else 'no'} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def against_raycast(doc: dict) -> str:
    """Markdown: each geometry network row of AGAINST_CLASSICAL against the full-size ray-cast rows (every AO ray
    count, with and without edge supersampling): those at most as slow with at least its colour PSNR (frames
    17+; the two fastest named), the network issue's target being none; '' without such rows."""
    lines = ["| volume | method | s/frame | colour (17+) | ray-casts at least as fast and as good | target met |",
             "|---|---|---|---|---|---|"]
    for v in doc["volumes"]:
        rows = {r["method"]: r for r in v["rows"]}
        for method in (m for m in AGAINST_CLASSICAL if m in rows):
            secs, col = rows[method]["seconds_per_frame"], rows[method]["metrics_17_on"]["colour_psnr"]
            beat = [r for r in v["rows"] if r["kind"] == "raycast" and r["seconds_per_frame"] <= secs and
                    r["metrics_17_on"]["colour_psnr"] >= col]
            beat.sort(key=lambda r: r["seconds_per_frame"])
            named = "; ".join(f"{r['method']} ({r['seconds_per_frame']:.3f} s, {r['metrics_17_on']['colour_psnr']:.2f}"
                              f" dB)" for r in beat[:2]) + (f"; {len(beat) - 2} more" if len(beat) > 2 else "")
            lines.append(f"| {v['volume']} | {method} | {secs:.3f} | {col:.2f} | {named or 'none'} | "
                         f"{'no' if beat else 'yes'} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def flicker_table(doc: dict) -> str:
    """Markdown: every row's flicker against the reference's (bench_ao's flicker frames), the network issue's
    target being <= 1.2x; '' for a run without flicker."""
    vols = [v for v in doc["volumes"] if v.get("reference_flicker")]
    if not vols:
        return ""
    methods = list(dict.fromkeys(r["method"] for v in vols for r in v["rows"]
                                 if r.get("flicker") is not None and r["kind"] != "bound"))
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, flicker at frames "
             f"{', '.join(map(str, sorted({t for v in vols for t in v['flicker_frames']})))} against frame t-1: "
             f"{FLICKER} (first row, absolute); the network issue asks <= 1.2.", "",
             "| method | " + " | ".join(v["volume"] for v in vols) + " |", "|---" * (len(vols) + 1) + "|",
             "| reference (absolute) | " + " | ".join(f"{v['reference_flicker']:.4f}" for v in vols) + " |"]
    for m in methods:
        cells = []
        for v in vols:
            r = next((r for r in v["rows"] if r["method"] == m), None)
            cells.append("-" if r is None or r.get("flicker") is None else f"{r['flicker'] / v['reference_flicker']:.2f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(doc: dict, path: str) -> None:
    """Time vs colour PSNR (frames 17+), one panel per volume; the front drawn dashed."""
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vols = doc["volumes"]
    fig, axes = plt.subplots(1, len(vols), figsize=(4.2 * len(vols), 5.2), squeeze=False)
    marks = {"raycast": "o", "ao-sr": "P", "geometry-sr": "D", "still": "x"}
    methods = list(dict.fromkeys(r["method"] for v in vols for r in v["rows"] if r["kind"] not in ("still", "bound")))
    colours = {m: plt.get_cmap("tab10" if len(methods) <= 10 else "tab20")(i) for i, m in enumerate(methods)}
    for ax, v in zip(axes[0], vols):   # one colour per method in every panel, named once in the legend
        for r in v["rows"]:
            if r["kind"] in ("still", "bound"):
                continue
            ax.scatter(r["seconds_per_frame"], r["metrics_17_on"]["colour_psnr"], marker=marks[r["kind"]], s=45,
                       color=colours[r["method"]], label=r["method"], zorder=3,
                       edgecolors="black" if r["method"] in v["pareto_colour_psnr"] else "none")
        front = sorted((r for r in v["rows"] if r["method"] in v["pareto_colour_psnr"]),
                       key=lambda r: r["seconds_per_frame"])
        ax.plot([r["seconds_per_frame"] for r in front], [r["metrics_17_on"]["colour_psnr"] for r in front], "k--",
                lw=0.7)
        ax.set(xscale="log", title=v["volume"], xlabel="s/frame (log)", ylabel="colour PSNR, frames 17+ (dB)")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())   # unlabelled minor ticks: no overlap
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7, frameon=False,
               title="black edge: on the front of its volume (dashed)", title_fontsize=7)
    fig.suptitle(f"{doc['size'][0]}x{doc['size'][1]}: time vs colour error, held-out volumes")
    fig.tight_layout(rect=(0, 0.17, 1, 1))
    with atomic_write(path, ".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--degrees", type=float, default=1.0, help="orbit degrees per frame (default 1)")
    ap.add_argument("--volumes", default=",".join(VALIDATION_VOLUMES))
    ap.add_argument("--scored", default="1,9,17,21,25,29,32", help="frame numbers scored (1-based)")
    ap.add_argument("--resample", default="1", help="comma-separated factors: each volume also resampled k times "
                                                    "finer per axis (default 1: as stored)")
    ap.add_argument("--ssaa", type=int, default=1, help="geometry samples per axis of the ray-cast rows, the bound "
                                                        "and the AO modes (default 1)")
    ap.add_argument("--raycast-ao", default=",".join(map(str, RAYCAST_AO)),
                    help="AO rays of the full-size ray-cast rows besides 0 (default %(default)s; '' for none)")
    ap.add_argument("--flicker", default="21,29", help="frame numbers t (1-based) whose flicker against t-1 is "
                                                        "measured (default %(default)s; '' for none)")
    ap.add_argument("--methods", help="semicolon-separated subset of the pipeline methods (default all)")
    ap.add_argument("--references-only", action="store_true",
                    help="only render (and cache) the reference frames, e.g. ahead of a timing run on a quiet machine")
    ap.add_argument("--ao-model", help="comma-separated AO networks' .onnx, a row each (default: the shipped one, "
                                       "if any)")
    ap.add_argument("--out")
    ap.add_argument("--table", help="print the markdown tables of a JSON this script wrote")
    ap.add_argument("--readme", help="with --table: write them into this file's <!-- TAG:begin/end --> block")
    ap.add_argument("--tag", default="bench_ao")
    ap.add_argument("--plot", help="with --table: the time-vs-colour figure (PNG)")
    ap.add_argument("--flicker-table", action="store_true", help="with --table: only the flicker table")
    args = ap.parse_args()
    if args.table:
        doc = json.load(open(args.table))
        text = flicker_table(doc) if args.flicker_table else f"{table(doc)}\n\n{choice(doc)}"
        if args.readme:
            from readme_block import replace_block
            replace_block(args.readme, args.tag, text)
        if args.plot:
            plot(doc, args.plot)
        print(text)
        return 0
    keep_frame_memory()   # the CLI's process setting, for every row alike (heap.py)
    size = tuple(int(x) for x in args.size.split("x"))
    scored = [int(x) - 1 for x in args.scored.split(",") if 0 < int(x) <= args.frames]
    log = lambda m: print(m, file=sys.stderr, flush=True)
    doc = dict(size=list(size), frames=args.frames, degrees_per_frame=args.degrees, scored_frames=scored,
               machine=f"{platform.machine()}, {os.cpu_count()} cores", command=" ".join(sys.argv), volumes=[])
    # AO networks: ones that are not (yet) shipped (e.g. fresh `training ao export --out DIR`), or the shipped one;
    # each at the AO rays it was trained with (its card's)
    models = [os.path.abspath(m) for m in args.ao_model.split(",")] if args.ao_model else \
        [os.path.join(ROOT, "models", "isosr_ao_x4.onnx")]
    for model in models:
        if not os.path.exists(model):
            log(f"no AO network ({model}): its row is left out")
            continue
        card = json.load(open(os.path.splitext(model)[0] + ".json"))
        rays = card["data_config"]["ao_rays"]
        PIPELINE[f"{NETWORK_ROW} ({card.get('arch', 'unet')}), temporal ({rays} rays)"] = SRSettings(
            sr="ao", ao_rays=rays, ao_upscale="network", ao_model=model)
    if args.methods:
        for m in set(PIPELINE) - {m.strip() for m in args.methods.split(";")}:
            del PIPELINE[m]
    for name in args.volumes.split(","):
        for k in (int(x) for x in args.resample.split(",")):
            v = evaluate(name, size, args.frames, args.degrees, scored, log, k, args.references_only, args.ssaa,
                         [int(x) for x in args.raycast_ao.split(",") if x.strip()],
                         [int(x) - 1 for x in args.flicker.split(",") if x.strip()])
            if args.references_only:
                continue
            doc["volumes"].append(v)
        if args.out:   # after each volume: a stopped run keeps what it finished
            write_json_atomic(args.out, doc)
    if not args.references_only:
        print(table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
