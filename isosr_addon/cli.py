"""Command line: `python -m isosr_addon gbuffer|info ...` (run with --help for the details)."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from .ao import DEFAULT_AO_SAMPLES
from .cancel import GracefulStop, sigint_deferred
from .errors import IsoSRError
from .exr import DEFAULT_CODEC, EXR_CODECS, LOSSY_CODECS
from .heap import keep_frame_memory
from .passes import EXR_PASSES, EXR_PRECISIONS
from .scene import COLOR_MAPS, parse_sun, parse_surface
from .shading import Shading

EXAMPLES = """
examples:
  # 8-frame orbit of the shipped sample at 480x270, with AO (128 rays) and PNG previews
  python -m isosr_addon gbuffer demo_data/vtk_nut.vdb --iso 135 --size 480x270 --frames 8 \\
      --preview --out out/nut
  # the same cameras again at 4x the size, antialiased (camera.json is written by every run)
  python -m isosr_addon gbuffer demo_data/vtk_nut.vdb --iso 135 --size 1920x1080 --ssaa 3 \\
      --camera out/nut/camera.json --out out/nut_hr
  # which grids a file has, their value range and a starting isovalue
  python -m isosr_addon info demo_data/vtk_nut.vdb

outputs: DIR/0001.exr ... (multilayer, layer ViewLayer: Combined, Depth, Normal, ViewNormal, Mask,
Ambient Occlusion unless --ao-samples 0, Vector for sequences), DIR/camera.json, DIR/0001.png with --preview.
Existing frames are never replaced unless --overwrite is given.
"""


RENDER_EXAMPLES = """
examples:
  # 24-frame orbit at 960x540: exact geometry at full size, AO sampled at 1/4 size (16 rays, jittered) and
  # upscaled over frames (the default, --sr ao), PNG + EXR + timings.json
  python -m isosr_addon render demo_data/vtk_nut.vdb --iso 135 --size 960x540 --frames 24 --out out/ao
  # the same cameras through the fast network (LR 240x135: every pass super-resolved, --sr geometry)
  python -m isosr_addon render demo_data/vtk_nut.vdb --iso 135 --camera out/ao/camera.json --model fast \\
      --out out/sr
  # the bilinear baseline of the LR ray-cast on the same cameras
  python -m isosr_addon render demo_data/vtk_nut.vdb --iso 135 --camera out/ao/camera.json \\
      --upscale bilinear --out out/bilinear
  # frames 13..24 only (a chunk of a distributed render), with 4 warm-up frames before 13
  python -m isosr_addon render demo_data/vtk_nut.vdb --iso 135 --camera out/ao/camera.json \\
      --start 13 --warmup 4 --out out/chunk

outputs: DIR/NNNN.exr (Combined, Depth, Normal, ViewNormal, Ambient Occlusion, Mask, Vector, or --passes),
DIR/NNNN.png (shaded), DIR/camera.json, DIR/timings.json (seconds per stage per frame).
"""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 1920x1080, got {text!r}") from None
    if w < 1 or h < 1 or w * h > 16384 * 16384:
        raise argparse.ArgumentTypeError(f"size must be at least 1x1 and at most 16384x16384, got {text!r}")
    return w, h


def _rgb(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected three numbers like 0.8,0.8,0.8, got {text!r}")
    return v


def _ints(text: str) -> tuple[int, ...]:
    try:
        v = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 16,64,256, got {text!r}") from None
    if any(x < 0 for x in v):
        raise argparse.ArgumentTypeError(f"counts must not be negative, got {text!r}")
    return tuple(x for x in v if x > 0)


def _add_volume_args(p) -> None:
    p.add_argument("volume", help="path of a .vdb file")
    p.add_argument("--iso", type=float, required=True,
                   help="isovalue in the grid's own units (see `info` for the value range and a suggestion)")
    p.add_argument("--grid", help="grid name (default: the first float grid)")
    p.add_argument("--inside", choices=("above", "below"),
                   help="inside is value >= iso (above, default for fog volumes) or <= iso (below, level sets)")
    p.add_argument("--size", type=_size, help="output size WxH (default with --camera: the file's)")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--overwrite", action="store_true", help="replace frames that already exist")
    p.add_argument("--exr-depth", choices=EXR_PRECISIONS, default="half",
                   help="EXR channel precision: half (default: 16-bit colour, normals, AO, mask; Depth and Vector "
                        "stay 32-bit) or full (every pass 32-bit), as Blender's Float (Half) / Float (Full)")
    p.add_argument("--exr-codec", choices=tuple(EXR_CODECS), default=DEFAULT_CODEC,
                   help=f"EXR compression (default {DEFAULT_CODEC}; {', '.join(LOSSY_CODECS)} are lossy)")


def _arg(parse):
    """An argparse type from a parser that raises IsoSRError: argparse's own one-line usage error instead."""
    def convert(text):
        try:
            return parse(text)
        except IsoSRError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    convert.__name__ = parse.__name__
    return convert


def _add_scene_args(p) -> None:

    sc = p.add_argument_group("scene: more isosurfaces, cut-aways, colour by another grid")
    sc.add_argument("--surface", action="append", type=_arg(parse_surface), default=[], metavar="ISO[:R,G,B]",
                    help="another isosurface of the grid, with its linear colour (repeatable; write --surface=-1 "
                         "for a negative value); the nearest wins")
    sc.add_argument("--clip", action="append", default=[], metavar="box:CX,CY,CZ,HX,HY,HZ|plane:PX,PY,PZ,NX,NY,NZ",
                    help="cut away a box (centre, half sizes) or the half-space a plane's normal points to, world "
                         "units (repeatable); the cut faces are drawn")
    sc.add_argument("--color-grid", metavar="GRID", help="colour the surfaces by this grid of the same file")
    sc.add_argument("--color-map", choices=tuple(COLOR_MAPS), default="viridis", help="(default viridis)")
    sc.add_argument("--color-range", type=_floats2, metavar="LO,HI",
                    help="values mapped onto the colour map's ends (default: the grid's value range)")


def _floats2(text: str) -> tuple[float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 2:
        raise argparse.ArgumentTypeError(f"expected LO,HI, got {text!r}")
    return v


def _scene(args, volume):
    """(SceneSpec, Scene) of the command line: the volume's --iso surface (colour --color) and the scene options."""
    from .scene import SceneSpec

    spec = SceneSpec(surfaces=tuple(args.surface), clips=tuple(args.clip), color_grid=args.color_grid,
                     color_map=args.color_map, color_range=args.color_range,
                     suns=tuple(getattr(args, "sun", None) or ()))
    return spec, spec.build(volume, args.iso, getattr(args, "color", Shading.color), args.volume)


def _add_camera_args(g) -> None:
    cam = g.add_argument_group("camera: an orbit around the volume's bounding sphere, or a camera file")
    cam.add_argument("--camera", help="JSON camera path (as written to DIR/camera.json by any run)")
    cam.add_argument("--frames", type=int, default=1, help="orbit frames (default 1: a still)")
    cam.add_argument("--azimuth-start", type=float, default=30.0, help="degrees around world +Z (default 30)")
    cam.add_argument("--azimuth-end", type=float, default=390.0, help="degrees (default 390: one full turn)")
    cam.add_argument("--elevation", type=float, default=20.0, help="degrees above the XY plane (default 20)")
    cam.add_argument("--distance", type=float,
                     help="distance from the centre in bounding radii (default: the sphere fills the frame)")
    cam.add_argument("--fov", type=float, default=40.0, help="field of view in degrees along the wider side")
    cam.add_argument("--start-frame", type=int, default=1, help="number of the first frame file (default 1)")


def build_parser() -> argparse.ArgumentParser:
    from .pipeline import NETWORK_AO, NETWORK_GEOMETRY, SRSettings

    S = SRSettings()   # the render options' defaults are the settings' own
    ap = argparse.ArgumentParser(prog="python -m isosr_addon",
                                 description="IsoSR: isosurface passes of OpenVDB volumes.")
    sub = ap.add_subparsers(dest="command", required=True)
    g = sub.add_parser("gbuffer", help="render isosurface passes (EXR) for a still or a camera path",
                       description="Ray-cast the isosurface of a VDB grid into Cycles-compatible EXR passes.",
                       epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_volume_args(g)
    _add_camera_args(g)
    _add_scene_args(g)
    q = g.add_argument_group("quality")
    q.add_argument("--step", type=float, default=S.step, help=f"march step in voxels (default {S.step})")
    q.add_argument("--ssaa", type=int, default=1, help="k: k x k sub-samples per pixel (default 1)")
    q.add_argument("--edge-ssaa", type=int, default=0, metavar="K",
                   help="K x K sub-samples at the pixels of silhouettes, depth steps and creases, where one sample "
                        "aliases (default 0: off; only above --ssaa)")
    q.add_argument("--ao-samples", type=int, default=DEFAULT_AO_SAMPLES,
                   help=f"AO rays per pixel (default {DEFAULT_AO_SAMPLES}; 0 leaves the AO pass out)")
    q.add_argument("--ao-radius", type=float,
                   help="AO distance in world units (default 0.1 x the volume's bounding-box diagonal)")
    q.add_argument("--no-ao-falloff", action="store_true", help="count every hit within the radius fully")
    q.add_argument("--seed", type=int, default=0, help="seed of the AO sample rotation (default 0)")
    q.add_argument("--preview", action="store_true", help="also write a shaded PNG per frame")
    r = sub.add_parser("render", help="super-resolved passes and shaded frames (network or classical upscaling)",
                       description="Ray-cast LR passes, upscale them with a trained network (temporal, "
                                   "AO inferred) or a classical filter, shade, write EXR + PNG + timings.json.",
                       epilog=RENDER_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_volume_args(r)
    _add_camera_args(r)
    _add_scene_args(r)
    m = r.add_argument_group("super-resolution")
    m.add_argument("--factor", type=int, default=S.factor,
                   help=f"upscaling factor (default {S.factor}; models exist for 4)")
    m.add_argument("--model",
                   help=f"--sr geometry: fast, fast_int8 (8-bit), or the path of an .onnx model "
                        f"(default {S.model}); naming one picks --sr geometry")
    m.add_argument("--upscale", choices=("nearest", "bilinear", "bicubic"),
                   help="--sr geometry: classical upscaling instead of a network (AO rendered at LR and "
                        "upscaled); picks --sr geometry")
    m.add_argument("--upscale-accumulated", action="store_true",
                   help="with --upscale: the upscaled passes get what a geometry network's get by default (the "
                        "jittered ray-cast's hits kept over frames and resolved in, their edges cast again, "
                        "--ao-rays AO rays accumulated and filtered) instead of the LR passes and 64 LR AO rays "
                        "interpolated (README: level with the fast network, in less time)")
    m.add_argument("--sr", choices=("geometry", "ao"),
                   help="what is super-resolved: ao (mask, normals, depth ray-cast at full size; only AO sampled "
                        "at 1/factor and upscaled: the default) or geometry (every pass from the LR ray-cast; the "
                        "default where --model, --upscale or --source cycles is given)")
    m.add_argument("--ao-upscale", choices=("bilateral", "network", "bilinear"), default=S.ao_upscale,
                   help="--sr ao: joint bilateral of jittered samples accumulated over frames (default), the "
                        "same plus an AO network's residual (--ao-model), or LR-ray-cast AO upsampled bilinearly")
    m.add_argument("--ao-model", default=S.ao_model,
                   help="--ao-upscale network: the AO network's .onnx (none is shipped)")
    m.add_argument("--network-ao", choices=NETWORK_AO, default=S.network_ao,
                   help="a geometry network's AO: accumulated (default): --ao-rays rays cast at one jittered "
                        "pixel per 4x4 block each frame, kept over frames and filtered on the network's geometry; "
                        "rays: the same rays at every LR pixel, upsampled bilinearly on the network's coverage (as "
                        "the classical upscalers get theirs; faster, noisier); or inferred by the network from the "
                        "geometry (the paper's mode, fastest, far less accurate)")
    m.add_argument("--network-geometry", choices=NETWORK_GEOMETRY, default=S.network_geometry,
                   help="a geometry network's geometry: accumulated (default): the exact hits of the same jittered "
                        "ray-cast, kept over frames, replace the network's normals, depth and coverage where they "
                        "land; network: the network's output as it is (faster)")
    m.add_argument("--ao-rays", type=int, default=S.ao_rays,
                   help=f"--sr ao and a geometry network's ray-cast AO: AO rays per sample (default {S.ao_rays})")
    m.add_argument("--ssaa", type=int, default=S.ssaa, help="--sr ao: k x k sub-samples per pixel of the geometry "
                                                       f"(default {S.ssaa})")
    m.add_argument("--edge-ssaa", type=int, default=S.edge_ssaa, metavar="K",
                   help=f"--sr ao and a geometry network's accumulated geometry: K x K sub-samples at the pixels of "
                        f"silhouettes, depth steps and creases, where one sample aliases (default {S.edge_ssaa}; 0: "
                        f"off)")
    m.add_argument("--accumulate", type=int, default=S.accumulate,
                   help=f"--sr ao and the geometry networks: jittered sub-frames per frame (default "
                        f"{S.accumulate}; 16 sample every pixel of a still, and then a geometry network's frame, "
                        f"whose output would weigh nothing, renders as --sr ao)")
    m.add_argument("--no-ao", action="store_true", help="leave AO out (passes and shading)")
    m.add_argument("--no-temporal", action="store_true", help="every frame from zeros (no warping)")
    m.add_argument("--start", type=int, help="first frame number to render (default: the path's first)")
    m.add_argument("--end", type=int, help="last frame number to render (default: the path's last)")
    m.add_argument("--warmup", type=int, default=S.warmup,
                   help=f"frames re-rendered before --start so the recurrence matches a full render "
                        f"(default {S.warmup})")
    m.add_argument("--restart-every", type=int, default=S.restart_every, metavar="R",
                   help="restart the recurrence every R frames of the path (default 0: never); chunks that start "
                        "on a restart then equal a sequential render exactly, at the cost of a cold frame every R")
    m.add_argument("--resume", action="store_true",
                   help="keep the frames already whole in --out and render only the missing ones")
    m.add_argument("--tile", type=int, default=S.tile, help=f"largest LR tile side before tiling (default {S.tile})")
    m.add_argument("--step", type=float, default=S.step, help=f"LR march step in voxels (default {S.step})")
    m.add_argument("--threads", type=int, help="onnxruntime threads (default: all cores)")
    m.add_argument("--source", choices=("raycast", "cycles"), default="raycast",
                   help="LR passes from the ray-caster (default) or from Cycles on a Volume to Mesh isosurface")
    sh = r.add_argument_group("shading (Phong x AO, screen space)")
    d = Shading()
    sh.add_argument("--color", type=_rgb, default=d.color,
                    help=f"material colour R,G,B (default {','.join(map(str, d.color))})")
    sh.add_argument("--ambient", type=float, default=d.ambient)
    sh.add_argument("--diffuse", type=float, default=d.diffuse)
    sh.add_argument("--specular", type=float, default=d.specular)
    sh.add_argument("--shininess", type=float, default=d.shininess)
    sh.add_argument("--ao-strength", type=float, default=d.ao_strength,
                    help=f"0 ignores AO, 1 full AO (default {d.ao_strength})")
    sh.add_argument("--light", type=_rgb, default=d.light_dir,
                    help="light direction x,y,z in camera space (default 0,0,1: a headlight)")
    sh.add_argument("--background", type=_rgb, help="opaque background R,G,B (default: transparent Combined)")
    sh.add_argument("--sun", action="append", type=_arg(parse_sun), metavar="X,Y,Z[:STRENGTH]",
                    help="a sun light in world space (the direction it travels; W/m^2, default 1), repeatable; "
                         "suns replace --light; write --sun=-1,0,0 for a negative first value")
    r.add_argument("--passes", type=lambda t: tuple(x.strip() for x in t.split(",")),
                   help="EXR passes to write, comma separated (default all: " + ",".join(EXR_PASSES) + ")")
    cl = r.add_argument_group("distributed (Dask, the optional cluster extra)")
    cl.add_argument("--cluster", metavar="local[:N]|tcp://HOST:PORT",
                    help="render chunks of frames as Dask tasks: N local worker processes (default one per core) "
                         "or a running scheduler whose workers see --out and the volume under the same paths")
    cl.add_argument("--chunk", type=int, metavar="K",
                    help="frames per chunk (default: a whole number of chunks per worker, each >= 4 x --warmup)")
    b = sub.add_parser("bench", help="the speed/accuracy trade: every method timed and scored on the same frames",
                       description="Time reference ray-casts (several AO ray counts), classical upscaling, the "
                                   "networks and Cycles on the same frames; score them against the reference. "
                                   "Writes DIR/bench.json, bench.md, bench.png.")
    _add_volume_args(b)
    _add_camera_args(b)
    b.set_defaults(frames=3, azimuth_end=None)
    b.add_argument("--runs", type=int, default=3, help="timing runs per method (default 3)")
    b.add_argument("--slow-seconds", type=float, default=120.0,
                   help="a method stops repeating runs once it has spent this long (default 120)")
    b.add_argument("--ao-counts", type=_ints, default=(16, 64, 256), help="reference AO rays (default 16,64,256)")
    b.add_argument("--cycles-samples", type=_ints, default=(1, 4, 16, 64),
                   help="Cycles samples per pixel (default 1,4,16,64; 0 skips Cycles)")
    b.add_argument("--networks", type=lambda t: tuple(x for x in t.split(",") if x), default=("fast",))
    i = sub.add_parser("info", help="grids, transform and value range of a .vdb file")
    i.add_argument("volume")
    i.add_argument("--grid")
    return ap


class Progress:
    """A one-line progress bar on stderr (one line per step when stderr is not a terminal)."""

    def __init__(self, total: int, label: str):
        self.total, self.label, self.t0 = total, label, time.perf_counter()
        self.tty = sys.stderr.isatty()

    def step(self, done: int):
        el = time.perf_counter() - self.t0
        eta = el / done * (self.total - done) if done else 0.0
        bar = "#" * int(30 * done / self.total)
        line = f"{self.label} [{bar:<30}] {done}/{self.total}  {el:.1f}s elapsed, {eta:.1f}s left"
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        if self.tty and done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _cameras(args, volume):
    from .camera import load_camera_path, orbit_path

    if args.camera:
        w, h = args.size if args.size else (None, None)
        return load_camera_path(args.camera, w, h)
    if not args.size:
        raise IsoSRError("give the output size with --size WxH")
    centre, radius = volume.bounding_sphere()
    return orbit_path(centre, radius, args.frames, args.size[0], args.size[1], args.azimuth_start,
                      args.azimuth_end, args.elevation, args.distance, args.fov)


def _stops_between_frames(command):
    """command(args, stop) under a GracefulStop: a first Ctrl-C ends the run after the frame in progress."""
    def run(args) -> int:
        with GracefulStop() as stop:
            return command(args, stop)
    return run


@_stops_between_frames
def cmd_gbuffer(args, stop) -> int:
    from .batch import FrameWriter, write_whole
    from .camera import save_camera_path
    from .gbuffer import frame_name, render_frame, write_frame
    from .volume import load_volume

    volume = load_volume(args.volume, args.grid, args.inside)
    if volume.nonfinite_count:
        print(f"isosr: note: {volume.nonfinite_count} NaN/Inf voxels were treated as background "
              f"({volume.background})", file=sys.stderr)
    _, scene = _scene(args, volume)
    cameras = _cameras(args, scene)
    frames = [args.start_frame + i for i in range(len(cameras))]
    _check_out(args.out, [frame_name(f, ext) for f in frames for ext in (("exr", "png") if args.preview else ("exr",))],
               args.overwrite)
    save_camera_path(os.path.join(args.out, "camera.json"), cameras, args.start_frame)
    progress = Progress(len(cameras), "gbuffer")
    written = []

    def write(n, g, waited):
        write_whole(args.out, n, lambda: write_frame(g, args.out, n, preview=args.preview, precision=args.exr_depth,
                                                     codec=args.exr_codec))

    writer = FrameWriter(write, lambda n, g: (written.append(n), progress.step(len(written))))
    try:   # frame N is written while N+1 renders, as in `render`
        for i, frame in enumerate(frames):
            if stop.requested:
                break
            writer.submit(frame, render_frame(scene, cameras, i, None, step=args.step, ssaa=args.ssaa,
                                              edge_ssaa=args.edge_ssaa,
                                              ao_samples=args.ao_samples, ao_radius=args.ao_radius,
                                              ao_falloff=not args.no_ao_falloff, seed=args.seed))
    finally:
        writer.finish()
    stop.check()
    return 0


def _check_out(out: str, names: list[str], overwrite: bool) -> None:
    """Create the output folder; refuse to replace existing outputs unless asked."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise IsoSRError(f"--out {out} exists and is not a folder")
    os.makedirs(out, exist_ok=True)
    existing = [n for n in names if os.path.exists(os.path.join(out, n))]
    if existing and not overwrite:
        raise IsoSRError(f"{len(existing)} output file(s) already exist in {out} (first: {existing[0]}); "
                         f"pass --overwrite to replace them")


@_stops_between_frames
def cmd_render(args, stop) -> int:
    from .batch import FRAME_FILES, RenderJobSpec, is_done, render_frames
    from .camera import save_camera_path
    from .gbuffer import frame_name
    from .pipeline import SRRenderer, SRSettings
    from .volume import load_volume

    if args.passes:
        unknown = [p for p in args.passes if p not in EXR_PASSES]
        if unknown:
            raise IsoSRError(f"unknown pass(es) {', '.join(unknown)}; choose from {', '.join(EXR_PASSES)}")
    volume = load_volume(args.volume, args.grid, args.inside)
    scene_spec, scene = _scene(args, volume)
    cameras = _cameras(args, scene)
    numbers = [args.start_frame + i for i in range(len(cameras))]
    start = numbers[0] if args.start is None else args.start
    end = numbers[-1] if args.end is None else args.end
    if not (numbers[0] <= start <= end <= numbers[-1]):
        raise IsoSRError(f"--start/--end must lie within the path's frames {numbers[0]}..{numbers[-1]}, "
                         f"got {start}..{end}")
    todo = [n for n in numbers if start <= n <= end]
    if args.chunk is not None and not args.cluster:
        raise IsoSRError("--chunk splits a --cluster render: give --cluster local[:N] or tcp://HOST:PORT too")
    if args.resume and args.overwrite:
        raise IsoSRError("--resume keeps the frames already written and --overwrite replaces them: pick one")
    if args.resume:
        _check_out(args.out, [], False)   # the folder exists and is one
        _check_same_path(args.out, cameras)
        kept = [n for n in todo if is_done(args.out, n)]
        todo = [n for n in todo if n not in kept]
    else:
        _check_out(args.out, [frame_name(n, e) for n in todo for e in FRAME_FILES], args.overwrite)
    if args.upscale_accumulated and not args.upscale:
        raise IsoSRError("--upscale-accumulated: with --upscale (a geometry network accumulates by default: "
                         "--network-geometry, --network-ao)")
    if args.sr == "geometry":
        if args.ssaa != 1:
            raise IsoSRError("--ssaa: only with --sr ao (the geometry networks run one LR frame per frame)")
        accumulated = args.upscale_accumulated if args.upscale else args.network_geometry == "accumulated"
        if args.edge_ssaa != SRSettings.edge_ssaa and not accumulated:
            raise IsoSRError("--edge-ssaa: with --sr ao, or a geometry network whose geometry is accumulated (its "
                             "edge pixels are cast again after the resolve; --upscale needs --upscale-accumulated)")
        if args.accumulate != 1 and not (accumulated or (not args.upscale and args.network_ao == "accumulated")):
            raise IsoSRError("--accumulate: with --sr ao, or a geometry network whose geometry or AO is "
                             "accumulated (--upscale needs --upscale-accumulated)")
        for flag, given in (("--network-ao", args.network_ao != SRSettings.network_ao),
                            ("--network-geometry", args.network_geometry != SRSettings.network_geometry)):
            if args.upscale and given:
                raise IsoSRError(f"{flag} is for the geometry networks: --upscale interpolates the LR ray-cast's "
                                 f"passes (--upscale-accumulated gives it their accumulated geometry and AO)")
    elif args.network_ao != SRSettings.network_ao or args.network_geometry != SRSettings.network_geometry:
        raise IsoSRError("--network-ao and --network-geometry are for the geometry networks: give --model with "
                         "them (--sr ao ray-casts the geometry at full size and samples its own AO)")
    elif args.source != "raycast" or args.upscale or args.model is not None:
        raise IsoSRError("--sr ao ray-casts the geometry at full size: leave out --source, --upscale and --model "
                         "(--ao-upscale picks the AO upscaler)")
    if args.cluster and args.source != "raycast":
        raise IsoSRError("--cluster renders with the ray-caster: leave out --source cycles")
    settings = SRSettings(factor=args.factor, model=args.model or SRSettings.model, upscale=args.upscale,
                          ao=not args.no_ao, temporal=not args.no_temporal, warmup=args.warmup,
                          restart_every=args.restart_every,
                          tile=args.tile, step=args.step, threads=args.threads, source=args.source, sr=args.sr,
                          ao_upscale=args.ao_upscale, ao_rays=args.ao_rays, ssaa=args.ssaa, edge_ssaa=args.edge_ssaa,
                          network_ao=args.network_ao, network_geometry=args.network_geometry,
                          **({"classical_ao": "accumulated", "classical_geometry": "accumulated"}
                             if args.upscale_accumulated else {}),
                          accumulate=args.accumulate, ao_model=args.ao_model,
                          shading=Shading(color=args.color, ambient=args.ambient, diffuse=args.diffuse,
                                          specular=args.specular, shininess=args.shininess,
                                          ao_strength=args.ao_strength, light_dir=args.light,
                                          background=args.background, lights=scene_spec.lights()))
    renderer = SRRenderer(scene, None, cameras, settings)   # checks settings and model here, not in a worker
    if args.resume:
        _check_same_method(args.out, renderer.method)
        print(f"isosr: --resume: {len(kept)} frame(s) already in {args.out} kept, {len(todo)} to render",
              file=sys.stderr)
    save_camera_path(os.path.join(args.out, "camera.json"), cameras, args.start_frame)
    spec = RenderJobSpec(volume=args.volume, grid=args.grid, inside=args.inside, iso=args.iso,
                         cameras=tuple(c.to_dict() for c in cameras), start_frame=args.start_frame,
                         settings=settings, out=args.out, passes=args.passes, skip_done=not args.overwrite,
                         precision=args.exr_depth, codec=args.exr_codec, scene=scene_spec)
    progress = Progress(len(todo), "render")
    timings = []
    on_frame = lambda t: (timings.append(t), progress.step(len(timings)))  # noqa: E731
    try:
        if args.cluster and todo:
            from .cluster import run_cluster

            stop.release()   # Dask's gather takes a Ctrl-C as it comes (cluster.run_cluster stops the chunks)
            run_cluster(spec, todo, args.cluster, chunk=args.chunk, recurrent=renderer.recurrent, on_frame=on_frame)
        else:
            render_frames(renderer, spec, todo, on_frame=on_frame, cancelled=lambda: stop.requested)
            stop.check()
    finally:   # also when cancelled: the finished frames' timings are kept with them
        renderer.close()
        if timings:
            _write_timings(args, renderer, cameras, sorted(timings, key=lambda t: t["frame"]))
    return 0


def _check_same_path(out: str, cameras) -> None:
    """--resume continues a render only along the camera path its frames were rendered with."""
    import numpy as np

    from .camera import load_camera_path

    path = os.path.join(out, "camera.json")
    if not os.path.exists(path):
        return
    old = load_camera_path(path)
    same = len(old) == len(cameras) and all(
        (a.width, a.height) == (b.width, b.height) and np.allclose(a.matrix_world, b.matrix_world, atol=1e-9)
        and math.isclose(a.focal_px, b.focal_px, rel_tol=1e-9) for a, b in zip(old, cameras))
    if not same:
        raise IsoSRError(f"--resume: the frames in {out} were rendered along another camera path "
                         f"({path}); render into a new folder or pass --overwrite")


def _check_same_method(out: str, method: str) -> None:
    """--resume continues a render only with the method (timings.json's) its frames were rendered with."""
    try:
        with open(os.path.join(out, "timings.json")) as f:
            old = json.load(f)["method"]
    except (OSError, ValueError, KeyError, TypeError):
        return   # no frames' record to compare with
    if old != method:
        raise IsoSRError(f"--resume: the frames in {out} were rendered by {old}, this run would render by "
                         f"{method}; give the options of that run (--sr, --model, --upscale, --ao-upscale) or "
                         f"render into a new folder")


def _write_timings(args, renderer, cameras, timings) -> None:
    import numpy as np

    from .atomic import write_json_atomic

    path = os.path.join(args.out, "timings.json")
    if args.resume and os.path.exists(path):   # the kept frames keep their timings
        try:
            with open(path) as f:
                rendered = {t["frame"] for t in timings}
                timings = sorted([t for t in json.load(f)["frames"] if t.get("frame") not in rendered] + timings,
                                 key=lambda t: t["frame"])
        except (OSError, ValueError, KeyError, TypeError):
            pass   # an unreadable old timings.json is replaced by this run's
    stages = sorted({s for t in timings for s in t if s not in ("frame", "camera_cut")})
    summary = {s: round(float(np.median([t[s] for t in timings if s in t])), 6) for s in stages}
    write_json_atomic(path,
                      dict(method=renderer.method, factor=args.factor, source=args.source,
                           size=[cameras[0].width, cameras[0].height], median_seconds=summary, frames=timings))


def cmd_bench(args) -> int:
    from .bench import run_bench, write_report
    from .volume import load_volume

    if args.azimuth_end is None:   # a short arc: consecutive frames a few degrees apart, like an animation
        args.azimuth_end = args.azimuth_start + 3.0 * args.frames
    volume = load_volume(args.volume, args.grid, args.inside)
    cameras = _cameras(args, volume)
    _check_out(args.out, ["bench.json", "bench.md", "bench.png"], args.overwrite)
    result = run_bench(volume, args.iso, cameras, ao_counts=args.ao_counts or (16, 64, 256),
                       networks=args.networks, cycles_samples=args.cycles_samples, runs=args.runs,
                       slow_seconds=args.slow_seconds, log=lambda m: print(m, file=sys.stderr, flush=True))
    write_report(result, args.out)
    print(open(os.path.join(args.out, "bench.md")).read())
    return 0


def cmd_info(args) -> int:
    from .volume import list_grids, load_volume, suggest_isovalue

    grids = list_grids(args.volume)
    for name, typ, cls in grids:
        print(f"grid {name!r}: {typ}, {cls}")
    v = load_volume(args.volume, args.grid)
    lo, hi = v.value_range()
    c, r = v.bounding_sphere()
    print(f"loaded {v.grid_name!r}: active bbox {v.active_bbox[0]}..{v.active_bbox[1]}, voxel size "
          f"{tuple(round(float(x), 6) for x in v.voxel_size)}, inside = value {'>=' if v.inside == 'above' else '<='} iso")
    print(f"values {lo:.6g} .. {hi:.6g}, background {v.background:.6g}, suggested iso {suggest_isovalue(v):.6g}")
    print(f"bounding sphere centre {tuple(round(float(x), 6) for x in c)} radius {r:.6g}")
    return 0


def _resolve_sr(args) -> None:
    """render's --sr where not given: geometry where a geometry upscaler is named (--model, --upscale, --source
    cycles), else ao, the mode that holds this CPU's time-vs-colour front (bench/ao_sr_1080.json)."""
    if args.command == "render" and args.sr is None:
        args.sr = "geometry" if args.model is not None or args.upscale or args.source != "raycast" else "ao"


def _uses_network(args) -> bool:
    if args.command != "render":
        return args.command == "bench"
    from .pipeline import SRSettings   # render imports it anyway

    return SRSettings(sr=args.sr, upscale=args.upscale, ao_upscale=args.ao_upscale).runs_network


def _load_libraries(args) -> None:
    """Import the native libraries the command loads later (OpenVDB and OpenEXR, ~40 ms; onnxruntime, 18 MiB and
    30 ms, only where a network runs), so that main() loads them with Ctrl-C held; one that is missing is left to
    report itself where it is used."""
    from .volume import import_openvdb

    try:
        import_openvdb()
    except IsoSRError:
        pass
    for name in ("OpenEXR",) + (("onnxruntime",) if _uses_network(args) else ()):
        try:
            __import__(name)
        except ImportError:
            pass


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv   # anywhere on the line: show the traceback of an unexpected error
    keep_frame_memory()   # this process renders frame after frame (heap.py)
    try:
        with sigint_deferred():   # a Ctrl-C while the libraries load is taken after (see cancel.py)
            args = build_parser().parse_args([a for a in argv if a != "--debug"])
            _resolve_sr(args)
            _load_libraries(args)
        return {"gbuffer": cmd_gbuffer, "render": cmd_render, "bench": cmd_bench, "info": cmd_info}[args.command](args)
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nisosr: cancelled; the frames already written are complete and kept", file=sys.stderr)
        return 130
    except OSError as exc:   # disk full, no permission, a folder where a file should be: nothing partial is left
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"isosr: error: cannot write or read{where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:   # a bug or an unforeseen input: one line, the traceback on request
        if debug:
            raise
        print(f"isosr: error: unexpected {type(exc).__name__}: {exc} (run with --debug for the traceback)",
              file=sys.stderr)
        return 1
