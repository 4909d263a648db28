"""The first F12 after installing, measured: numba's cache empty (NUMBA_CACHE_DIR in a new folder, as a fresh
install has it), the extension enabled as the UI enables it (its warm-up thread starts: operators/warmup.py), and
F12 at once on the e2e bench's scene (1080p, fast network). Then a second F12 in a new process, a later Blender
session with the same cache. Records the engine's status lines with their times and both F12 times.

    python scripts/first_render.py --out bench/first_render.json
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
SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))


def session(blend: str, start_warm_up: bool) -> dict:
    """One Blender session (this process): enable, then F12 of frame 1; status lines and seconds."""
    import bpy

    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from conftest import import_addon

    t0 = time.perf_counter()
    addon = import_addon()
    addon.register()
    ops = addon.operators
    compiled = ops.bridge.kernels_compiled()
    started = start_warm_up and not compiled and ops.warmup.start()   # what register() does outside -b
    lines = []
    # recorded as well as shown (background mode has no status bar to show them in)
    status = ops.engine.IsoSREngine.status
    ops.engine.IsoSREngine.status = lambda self, info: (lines.append([round(time.perf_counter() - t0, 2), info]),
                                                        status(self, info))
    bpy.ops.wm.open_mainfile(filepath=blend)
    t1 = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return dict(cache_had_kernels=compiled, warm_up_started=bool(started), f12_seconds=round(time.perf_counter() - t1, 2),
                enable_to_done_seconds=round(time.perf_counter() - t0, 2), status=lines,
                cache_has_kernels_after=ops.bridge.kernels_compiled())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out")
    ap.add_argument("--session", help=argparse.SUPPRESS)   # internal: run one session on this .blend
    a = ap.parse_args()
    if a.session:
        print(json.dumps(session(a.session, start_warm_up=True)))
        return 0
    from isosr_addon.atomic import write_json_atomic
    from isosr_addon.camera import orbit_path, save_camera_path
    from isosr_addon.volume import load_volume

    vol = load_volume(os.path.join(SHARED, "engine.vdb"))
    with tempfile.TemporaryDirectory() as tmp:
        cam = os.path.join(tmp, "cam.json")
        save_camera_path(cam, orbit_path(*vol.bounding_sphere(), 2, 1920, 1080, azimuth_start=30, azimuth_end=32))
        blend = os.path.join(tmp, "scene.blend")
        env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, "numba"))
        def py(*args):
            p = subprocess.run([sys.executable, *args], env=env, cwd=ROOT, capture_output=True, text=True)
            if p.returncode:
                raise SystemExit(f"failed: {' '.join(args)}\n{p.stderr[-3000:]}")
            return p.stdout
        py("scripts/blender_anim.py", "build", "--volume", os.path.join(SHARED, "engine.vdb"), "--iso", "72.93",
           "--camera", cam, "--blend", blend, "--out", os.path.join(tmp, "frames"))
        runs = [json.loads(py(__file__, "--session", blend).strip().splitlines()[-1]) for _ in range(2)]
    doc = dict(command="python scripts/first_render.py" + (f" --out {a.out}" if a.out else ""),
               scene="engine.vdb, iso 72.93, 1920x1080, fast network, frame 1", cores=os.cpu_count(),
               first_session=runs[0], second_session=runs[1])
    print(json.dumps(doc, indent=1))
    if a.out:
        write_json_atomic(a.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
