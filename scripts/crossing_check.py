"""How close the march's refined hits lie to the isovalue crossing: camera rays of the held-out volumes at 1080p
(bench_ao's orbit start, rays drawn from the tiles the proxy marches), refined with the shipped number of steps
(kernels.CROSSING_STEPS) and a few others, against the same bracket refined with 40 steps (converged to 1e-13
voxel); beside the bound of the 10 bisection steps used before (the bracket, step / 2^11).

    python scripts/crossing_check.py [--rays 3000] [--steps 3,4,5,6] [--out bench/crossing_1080.json]
"""
import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from bench_ao import orbit, shared_volume  # noqa: E402
from isosr_addon import kernels  # noqa: E402
from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.raycast import DEFAULT_STEP, proxy_tiles  # noqa: E402
from isosr_addon.scene import as_scene  # noqa: E402
from isosr_addon.training.dataset import VALIDATION_VOLUMES  # noqa: E402

TRUTH_STEPS = 40


def hits(scene, cam, rays: int, steps: list[int], seed: int = 1) -> dict:
    """{steps: (N, 5) float64 rows (depth, surface, normal xyz)} of `rays` camera rays through random pixels of the
    tiles the proxy marches, each traced by kernels.trace with that many refinement steps."""
    vols, bricks, cells, sp, clips, _ = scene.pack()
    lo, hi = proxy_tiles(scene.proxy(), sp, cam)
    tiled = np.argwhere(lo <= hi)
    rng = np.random.default_rng(seed)
    H, W = cam.height, cam.width
    dirs = cam.pixel_directions()   # as cast_kernel's camera rays: view-axis component 1
    out = {k: [] for k in steps}
    for _ in range(rays):
        tr, tc = tiled[rng.integers(len(tiled))]
        r = min(H - 1, tr * kernels.PROXY_TILE + rng.integers(kernels.PROXY_TILE))
        c = min(W - 1, tc * kernels.PROXY_TILE + rng.integers(kernels.PROXY_TILE))
        d = dirs[r, c]
        for k in steps:
            s, j, _, nx, ny, nz = kernels.trace(vols, bricks, cells, sp, clips, *cam.position, *d, cam.clip_start,
                                                min(cam.clip_end, hi[tr, tc]), lo[tr, tc], DEFAULT_STEP, k, True)
            out[k].append((s, j, nx, ny, nz))
    return {k: np.array(v) for k, v in out.items()}


def errors(rows: np.ndarray, truth: np.ndarray, voxel: float) -> dict:
    """View-depth error (voxels, as the Depth pass is off) percentiles and the largest normal error (degrees) at
    the rays that hit."""
    hit = truth[:, 1] >= 0
    assert np.array_equal(rows[:, 1] >= 0, hit), "the refinement never changes whether a ray hits"
    err = np.abs(rows[hit, 0] - truth[hit, 0]) / voxel
    cos = np.clip((rows[hit, 2:5] * truth[hit, 2:5]).sum(1), -1.0, 1.0)
    return dict(hits=int(hit.sum()), depth_p99=float(np.percentile(err, 99)),
                depth_p999=float(np.percentile(err, 99.9)), depth_max=float(err.max()),
                normal_max_degrees=float(np.degrees(np.arccos(cos)).max()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=3000)
    ap.add_argument("--steps", default="3,4,5,6")
    ap.add_argument("--volumes", default=",".join(VALIDATION_VOLUMES))
    ap.add_argument("--out")
    args = ap.parse_args()
    steps = sorted({int(x) for x in args.steps.split(",")} | {kernels.CROSSING_STEPS})
    doc = dict(command="python scripts/crossing_check.py " + " ".join(sys.argv[1:]), shipped=kernels.CROSSING_STEPS,
               bisection_10_bound_voxels=DEFAULT_STEP / 2 ** 11, volumes={})
    for name in args.volumes.split(","):
        vol, iso = shared_volume(name)
        cam = orbit(vol, (1920, 1080), 1, 1.0)[0][0]
        res = hits(as_scene(vol, iso), cam, args.rays, steps + [TRUTH_STEPS])
        voxel = float(vol.voxel_size.min())
        doc["volumes"][name] = {str(k): errors(res[k], res[TRUTH_STEPS], voxel) for k in steps}
        for k in steps:
            e = doc["volumes"][name][str(k)]
            print(f"{name} {k} steps: depth p99.9 {e['depth_p999']:.1e} max {e['depth_max']:.1e} voxel, normal max "
                  f"{e['normal_max_degrees']:.1e} deg ({e['hits']} hits)", flush=True)
    if args.out:
        write_json_atomic(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
