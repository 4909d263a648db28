"""First-use (numba compile) and steady times of the ray-caster's two compiled versions: a one-surface scene and a
padded multi-surface scene (scene.MAX_VOLUMES / MAX_SURFACES), on engine.vdb.

    .venv/bin/python scripts/compile_times.py          # compiles into a fresh cache folder (yours is not touched)
"""
import os
import sys
import tempfile
import time

os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="isosr-numba-"))   # before numba is imported
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.scene import Scene, Surface  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def main():
    vol = load_volume(os.path.join(ROOT, "..", "shared", "volumes", "engine.vdb"))
    c, r = vol.bounding_sphere()
    cams = {s: orbit_path(c, r, 1, *s, azimuth_start=30.0, elevation=25.0)[0] for s in ((64, 48), (1920, 1080),
                                                                                         (480, 270))}
    scenes = {"one surface": Scene([Surface(vol, 72.93)]),
              "two surfaces": Scene([Surface(vol, 72.93), Surface(vol, 150.0)])}
    print(f"numba cache: {os.environ['NUMBA_CACHE_DIR']}")
    for name, scene in scenes.items():
        t = time.perf_counter()
        render_gbuffer(scene, cams[(64, 48)], ao_samples=4)
        print(f"{name}: first use (compile) {time.perf_counter() - t:.1f} s")
    for name, scene in scenes.items():
        prim, ao = [], []
        for _ in range(3):
            t = time.perf_counter()
            render_gbuffer(scene, cams[(1920, 1080)])
            prim.append(time.perf_counter() - t)
            t = time.perf_counter()
            render_gbuffer(scene, cams[(480, 270)], ao_samples=64)
            ao.append(time.perf_counter() - t)
        print(f"{name}: 1920x1080 primary rays {sorted(prim)[1]:.3f} s, 480x270 with 64 AO rays {sorted(ao)[1]:.3f} s "
              f"(median of 3)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
