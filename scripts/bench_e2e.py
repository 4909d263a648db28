"""Frame time as a user waits for it: whole processes (`python -m isosr_addon ...`), files written, warm numba
caches. Per method, a still (a 1-camera path: process start to files) and one more frame of an animation (a
12-frame path 1 degree apart: (12-frame run - still) / 11), with the peak RSS of the animation's process; every
method in one run, ratios against the reference (2x2 samples, 256 AO rays) of that run. Writes JSON; with --readme
the table goes into README.md's <!-- bench_e2e --> block.

    python scripts/bench_e2e.py --out bench/e2e_1080.json --readme README.md
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.camera import orbit_path, save_camera_path  # noqa: E402

SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
METHODS = {   # name -> command after `python -m isosr_addon` (volume, iso, camera and out added)
    "reference (2x2 spp, 256 AO rays)": ["gbuffer", "--ssaa", "2", "--ao-samples", "256", "--preview"],
    "full-res ray-cast, no AO": ["gbuffer", "--ao-samples", "0", "--preview"],
    "full-res ray-cast, 64 AO rays": ["gbuffer", "--ao-samples", "64", "--preview"],
    # its AO: 16 rays at LR pixels since 0f3e9b6, at jittered HR pixels accumulated over frames since a212265;
    # those samples' hits resolved into its geometry since this row's next one was added
    "fast network": ["render", "--model", "fast"],
    "fast network, network geometry": ["render", "--model", "fast", "--network-geometry", "network"],
    "fast network, no edge AA": ["render", "--model", "fast", "--edge-ssaa", "0"],
    "fast network, LR AO upsampled": ["render", "--model", "fast", "--network-ao", "rays"],
    "fast network, inferred AO": ["render", "--model", "fast", "--network-ao", "inferred"],
    "fast network, EXR zip": ["render", "--model", "fast", "--exr-codec", "zip"],
    "fast network 8-bit": ["render", "--model", "fast_int8"],
    "LR + bilinear (LR AO 64)": ["render", "--upscale", "bilinear"],
    "LR + bilinear, accumulated": ["render", "--upscale", "bilinear", "--upscale-accumulated"],
    "full-res geometry, AO bilateral (8 rays)": ["render", "--sr", "ao", "--ao-rays", "8"],
    "full-res geometry, AO bilateral (16 rays)": ["render", "--sr", "ao"],
    # the IsoSR engine in Blender (`blender -b scene.blend -a`, Blender's own EXR writer: half, the codec named)
    "Blender -b -a, fast network": ["blender", "FAST", "ZIP"],
    "Blender -b -a, fast network, Output > Codec RLE": ["blender", "FAST", "RLE"],
    # the same without rendering frame N+1 while Blender writes N (engine.RENDER_AHEAD off)
    "Blender -b -a, fast network, no render-ahead": ["blender", "FAST", "ZIP", {"ISOSR_RENDER_AHEAD": "0"}],
}
BLENDER = os.path.join(ROOT, "scripts", "blender_anim.py")


def run_blender(tmp: str, name: str, volume: str, iso: float, camera: str, frames: int, tag: str) -> tuple:
    """(still seconds, animation seconds, peak RSS MiB, command) of METHODS[name] through blender_anim.py: the
    .blend built once, a first still to warm the caches, then the timed still and animation processes."""
    blend = os.path.join(tmp, f"{tag}.blend")
    out = os.path.join(tmp, tag)

    env = METHODS[name][3] if len(METHODS[name]) > 3 else None

    def py(*args):
        return run(list(args), script=BLENDER, env=env)
    py("build", "--volume", volume, "--iso", str(iso), "--camera", camera, "--blend", blend, "--out", out,
       "--model", METHODS[name][1], "--codec", METHODS[name][2])
    py("render", "--blend", blend, "--frames", "1")
    still, _ = py("render", "--blend", blend, "--frames", "1")
    anim, rss = py("render", "--blend", blend)
    prefix = "".join(f"{k}={v} " for k, v in (env or {}).items())
    return still, anim, rss, f"{prefix}python scripts/blender_anim.py render --blend scene.blend (built with " \
                             f"--model {METHODS[name][1]} --codec {METHODS[name][2]})"


def run(cmd: list[str], script: str | None = None, env: dict | None = None) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB) of one whole process: `python -m isosr_addon CMD` or `python SCRIPT CMD`
    (env: variables added to this process's)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, *([script] if script else ["-m", "isosr_addon"]), *cmd], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, **(env or {})})
    _, status, usage = os.wait4(proc.pid, 0)
    secs = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{proc.stderr.read().decode()[-2000:]}")
    return secs, usage.ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default="engine", help="a name in ../shared/volumes/manifest.json or a .vdb path")
    ap.add_argument("--iso", type=float, help="default: the manifest's Otsu isovalue")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--methods", default=";".join(METHODS), help="semicolon-separated names of METHODS")
    ap.add_argument("--out")
    ap.add_argument("--readme")
    ap.add_argument("--tag", default="bench_e2e", help="the README block (<!-- TAG:begin/end -->) of the table")
    ap.add_argument("--table", metavar="JSON", help="only regenerate the --readme table from this run's JSON")
    args = ap.parse_args()
    if not (args.table or args.out):
        ap.error("--out is required (or --table JSON --readme README.md)")
    if args.table:
        from readme_block import replace_block
        replace_block(args.readme, args.tag, table(json.load(open(args.table))))
        return 0
    if args.volume.endswith(".vdb"):
        path, iso = args.volume, args.iso
    else:
        entry = {m["name"]: m for m in json.load(open(os.path.join(SHARED, "manifest.json")))}[args.volume]
        path, iso = os.path.join(SHARED, entry["file"]), args.iso or float(entry["otsu_isovalue"])
    w, h = (int(x) for x in args.size.split("x"))
    from isosr_addon.volume import load_volume

    vol = load_volume(path)
    n = args.frames
    cams = orbit_path(*vol.bounding_sphere(), n, w, h, azimuth_start=30, azimuth_end=30 + n)   # 1 degree a frame
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        still_cam, anim_cam = os.path.join(tmp, "still.json"), os.path.join(tmp, "anim.json")
        save_camera_path(still_cam, cams[:1])
        save_camera_path(anim_cam, cams)
        for name in args.methods.split(";"):
            base = METHODS[name]
            if base[0] == "blender":
                still, anim, rss, command = run_blender(tmp, name, path, iso, anim_cam, n, f"blender{len(rows)}")
            else:
                cmd = [base[0], path, "--iso", str(iso), *base[1:]]
                run([*cmd, "--camera", still_cam, "--size", "64x36", "--out", os.path.join(tmp, "warm")] +
                    (["--overwrite"] if rows else []))   # numba's cache warm, the file system's too
                still, _ = run([*cmd, "--camera", still_cam, "--out", os.path.join(tmp, f"still{len(rows)}")])
                anim, rss = run([*cmd, "--camera", anim_cam, "--out", os.path.join(tmp, f"anim{len(rows)}")])
                command = " ".join(["python -m isosr_addon", *cmd])
            rows.append(dict(method=name, command=command, still_seconds=round(still, 2),
                             animation_seconds=round(anim, 2), frame_seconds=round((anim - still) / (n - 1), 3),
                             peak_rss_mib=round(rss)))
            print(rows[-1], flush=True)
    ref = rows[0]
    for r in rows:
        r["still_speedup"] = round(ref["still_seconds"] / r["still_seconds"], 2)
        r["frame_speedup"] = round(ref["frame_seconds"] / r["frame_seconds"], 2)
    from isosr_addon.exr import DEFAULT_CODEC

    doc = dict(command=" ".join(sys.argv), volume=os.path.basename(path), iso=iso, size=[w, h], frames=n,
               default_codec=DEFAULT_CODEC,
               coverage=None, cores=os.cpu_count(), rows=rows)
    write_json_atomic(args.out, doc)
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, args.tag, table(doc))
    return 0


def table(doc: dict) -> str:
    lines = [f"{doc['volume']} (iso {doc['iso']}) at {doc['size'][0]}x{doc['size'][1]}, {doc['cores']} cores, "
             f"whole processes with files written (EXR, {doc.get('default_codec', 'zip')} unless the row names "
             f"another codec, + PNG), warm caches; one more frame = ({doc['frames']}-frame "
             f"run - still) / {doc['frames'] - 1}" +
             (". The Blender rows are the IsoSR engine in `blender -b -a`, Blender writing the EXR itself (half "
              "float, at the scene's Output > Codec, ZIP unless the row names another; no PNG):"
              if any(r["method"].startswith("Blender") for r in doc["rows"]) else ":"), "",
             "| method | still s | vs reference | one more frame s | vs reference | peak RSS MiB |",
             "|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['method']} | {r['still_seconds']:.2f} | {r['still_speedup']:.1f}x | "
                     f"{r['frame_seconds']:.2f} | {r['frame_speedup']:.1f}x | {r['peak_rss_mib']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
