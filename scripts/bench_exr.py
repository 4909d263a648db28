"""EXR codecs and precisions on real frames: write time, file size, whether the values come back exactly.
Frames: `render`'s default mode (all passes, as it writes them) on an orbit frame at --size. The codecs IsoSR
encodes itself (exr.OWN_CODECS) are also written by OpenEXR's own writer, for comparison. Writes JSON; with
--readme the table goes into README.md's <!-- exr_codecs --> block.

    python scripts/bench_exr.py --out bench/exr_codecs.json --readme README.md
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.exr import EXR_CODECS, LOSSY_CODECS, OWN_CODECS, read_exr, write_exr  # noqa: E402
from isosr_addon.passes import EXR_PRECISIONS  # noqa: E402
from isosr_addon.pipeline import SRRenderer  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default=os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    ap.add_argument("--iso", type=float, default=135.44)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", required=True)
    ap.add_argument("--readme")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    vol = load_volume(args.volume)
    cams = orbit_path(*vol.bounding_sphere(), 3, w, h, azimuth_start=30, azimuth_end=34)
    rend = SRRenderer(vol, args.iso, cams)
    frame = [rend.render(i) for i in range(3)][-1]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "f.exr")
        for precision in EXR_PRECISIONS:
            channels = frame.gbuffer.exr_channels(frame.combined, precision)
            for codec in EXR_CODECS:
                writers = (False, True) if codec in OWN_CODECS else (True,)
                secs = {w: [] for w in writers}
                for _ in range(args.runs):   # the writers alternate, so the disk's write-back falls on both
                    for openexr in writers:
                        t0 = time.perf_counter()
                        write_exr(path, channels, {"frame": 1}, codec=codec, openexr=openexr)
                        secs[openexr].append(time.perf_counter() - t0)
                for openexr in writers:
                    write_exr(path, channels, {"frame": 1}, codec=codec, openexr=openexr)
                    back, _ = read_exr(path)
                    exact = all(np.array_equal(back[k], np.asarray(v, np.float32)) for k, v in channels.items())
                    rows.append(dict(precision=precision, codec=codec, writer="OpenEXR" if openexr else "IsoSR",
                                     seconds=round(float(np.median(secs[openexr])), 4),
                                     mb=round(os.path.getsize(path) / 1e6, 2), exact=bool(exact),
                                     lossy=codec in LOSSY_CODECS))
                    print(rows[-1], flush=True)
    doc = dict(command=" ".join(sys.argv), volume=os.path.basename(args.volume), size=[w, h],
               coverage=round(float(frame.gbuffer.coverage.mean()), 4), passes=sorted({k.split(".")[1] for k in
                                                                                        channels}), rows=rows)
    write_json_atomic(args.out, doc)
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "exr_codecs", table(doc))
    return 0


def table(doc: dict) -> str:
    zip_half = next(r for r in doc["rows"] if r["codec"] == "zip" and r["precision"] == "half")
    own = [r for r in doc["rows"] if r["writer"] == "IsoSR"]
    lines = [f"One frame of {doc['volume']} at {doc['size'][0]}x{doc['size'][1]} ({100 * doc['coverage']:.0f}% covered), "
             f"every pass `render` writes ({', '.join(doc['passes'])}); median of the runs. Writer: who encodes "
             f"it ({', '.join(sorted({r['codec'] for r in own}))}: IsoSR, what `render` uses, and OpenEXR's own "
             "writer, the same bytes):", "",
             "| precision | codec | writer | write s | MB | values back exactly | vs zip, half (time, size) |",
             "|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['precision']} | {r['codec']}{' (lossy)' if r['lossy'] else ''} | {r['writer']} | "
                     f"{r['seconds']:.3f} | "
                     f"{r['mb']:.1f} | {'yes' if r['exact'] else 'no'} | {r['seconds'] / zip_half['seconds']:.2f}x, "
                     f"{r['mb'] / zip_half['mb']:.2f}x |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
