"""Peak memory of preparing a volume (load + brick table + one small render), per volume size, each in a fresh
process: peak RSS (VmHWM) above the process's RSS after the imports, in multiples of the dense float32 volume, and
beyond the fixed cost that the smallest volume measures.

    python scripts/memory_table.py [--sizes 64,128,256,512] --out bench/memory.json
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

CHILD = r"""
import json, sys, time
sys.path.insert(0, {root!r})
import numpy as np
from isosr_addon.camera import orbit_path
from isosr_addon.errors import IsoSRError
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume
def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith(key)) * 1024
def rss():
    return status("VmRSS")
base = rss()
t0 = time.perf_counter()
try:
    vol = load_volume({path!r})
except IsoSRError as exc:
    print(json.dumps(dict(refused=str(exc)))); sys.exit(0)
t_load = time.perf_counter() - t0
cam = orbit_path(*vol.bounding_sphere(), 1, 64, 36)[0]
render_gbuffer(vol, cam, 0.5)
# VmHWM, the high-water mark of this process image; not ru_maxrss, which Linux carries over exec from the
# forked parent (a parent that has just written a 512^3 volume would be counted)
peak = status("VmHWM")
print(json.dumps(dict(base=base, peak=peak, load_seconds=t_load, seconds=time.perf_counter() - t0)))
"""


def write_volume(path: str, n: int) -> None:
    """An n^3 fog volume (a soft ball) as a VDB, every voxel active: the dense case."""
    from isosr_addon.volume import save_vdb
    import numpy as np

    x = (np.arange(n, dtype=np.float32) + 0.5) / n - 0.5
    r2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
    save_vdb(path, np.clip(1.0 - 4.0 * r2, 0.0, 1.0) + 1e-3, np.diag([1.0 / n] * 3 + [1.0]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="8,64,128,256,512,1024",
                    help="the first (smallest) measures the fixed cost: kernels and buffers of any render")
    ap.add_argument("--out", required=True)
    ap.add_argument("--readme", help="write the table into this file's <!-- memory:begin/end --> block")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(s) for s in args.sizes.split(",")):
            path = os.path.join(tmp, f"ball{n}.vdb")
            if n ** 3 <= 600 * 1024 ** 2:
                write_volume(path, n)
            else:   # too large to write densely here: a file whose bounding box alone is n^3 is enough to be refused
                from isosr_addon.volume import import_openvdb
                vdb = import_openvdb()
                g = vdb.FloatGrid()
                g.name = "density"
                acc = g.getAccessor()
                acc.setValueOn((0, 0, 0), 1.0)
                acc.setValueOn((n - 1, n - 1, n - 1), 1.0)
                vdb.write(path, grids=[g])
            out = subprocess.run([sys.executable, "-c", CHILD.format(root=ROOT, path=path)], capture_output=True,
                                 text=True, check=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            dense = 4 * n ** 3
            row = dict(size=n, dense_mib=round(dense / 2 ** 20, 1))
            if "refused" in r:
                row["refused"] = r["refused"]
            else:
                row.update(peak_above_imports_mib=round((r["peak"] - r["base"]) / 2 ** 20, 1),
                           peak_over_dense=round((r["peak"] - r["base"]) / dense, 2),
                           load_seconds=round(r["load_seconds"], 2))
            rows.append(row)
            print(json.dumps(row), flush=True)
            os.remove(path)
    fixed = rows[0]["peak_above_imports_mib"]
    for r in rows[1:]:
        if "refused" not in r:
            r["beyond_fixed_over_dense"] = round((r["peak_above_imports_mib"] - fixed) / r["dense_mib"], 2)
    from isosr_addon.atomic import write_json_atomic
    doc = dict(command=" ".join(sys.argv), rows=rows,
               note="peak RSS of load_volume + brick table + a 64x36 render, in a fresh process, above its RSS "
                    "after the imports")
    write_json_atomic(args.out, doc)
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "memory", table(doc))
    return 0


def table(doc: dict) -> str:
    first = doc["rows"][0]
    lines = [f"Peak RSS (VmHWM) above the process's RSS after the imports. The fixed cost of any render (ray-caster "
             f"kernels loaded from numba's cache, frame buffers) is the {first['size']}^3 row's "
             f"{first['peak_above_imports_mib']:.0f} MiB; the last column is what is left, per dense copy.", "",
             "| volume | dense float32 | peak above imports | / dense | beyond the fixed cost / dense | load s |",
             "|---|---|---|---|---|---|"]
    for r in doc["rows"][1:]:
        if "refused" in r:
            lines.append(f"| {r['size']}^3 | {r['dense_mib']:.0f} MiB | refused: `{r['refused']}` | | | |")
        else:
            lines.append(f"| {r['size']}^3 | {r['dense_mib']:.0f} MiB | {r['peak_above_imports_mib']:.0f} MiB | "
                         f"{r['peak_over_dense']:.2f}x | {r['beyond_fixed_over_dense']:.2f}x | "
                         f"{r['load_seconds']:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
