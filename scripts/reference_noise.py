"""How noisy is the bench's reference? On ao_floor's frames (bench_ao's volumes, orbit and encoding), the PSNR of a
second reference (the same 2x2 samples and 256 AO rays a pixel, other seeds) against the reference: the
noise that every score against the reference carries twice over here, once in a single score. Both frames are
cached as ao_floor caches them, so a later ao_floor or bench_ao run reuses them. Writes JSON; with --readme the
table goes into README.md's <!-- reference_noise --> block.

    python scripts/reference_noise.py --out bench/reference_noise_1080.json --readme README.md
"""
import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_ao  # noqa: E402
from ao_floor import add_frame_args, psnrs, run_volumes, second_reference  # noqa: E402
from readme_block import add_table_args, emit_table  # noqa: E402


def evaluate(name: str, size, frames: int, scored: list[int], log) -> dict:
    vol, iso = bench_ao.shared_volume(name)
    cams, enc = bench_ao.orbit(vol, size, frames, 1.0)
    per = []
    for i in scored:
        ao, colour = psnrs(second_reference(vol, name, iso, cams[i], i, enc),
                           bench_ao.reference(vol, name, iso, cams[i], i, enc))
        per.append(dict(frame=i + 1, ao=ao, colour=colour))
        log(f"{name} frame {i + 1}: AO {ao:.2f} dB, colour {colour:.2f} dB")
    return dict(volume=name, iso=iso, per_frame=per, ao=round(float(np.mean([p["ao"] for p in per])), 2),
                colour=round(float(np.mean([p["colour"] for p in per])), 2))


def table(doc: dict) -> str:
    lines = [f"{doc['size'][0]}x{doc['size'][1]}, bench_ao's orbit, frames {', '.join(map(str, doc['frames']))} "
             f"(mean): a second reference (other AO seeds) against the reference, PSNR in dB (AO over the covered "
             f"pixels, colour over the frame); code {doc['engine_digest']} (bench_ao.engine_digest).", "",
             "| volume | AO | colour |", "|---|---|---|"]
    lines += [f"| {v['volume']} | {v['ao']:.2f} | {v['colour']:.2f} |" for v in doc["volumes"]]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_frame_args(ap)
    add_table_args(ap, "reference_noise")
    args = ap.parse_args()
    doc = json.load(open(args.table)) if args.table else run_volumes(
        args, evaluate, engine_digest=bench_ao.engine_digest(), command=" ".join(["python"] + sys.argv))
    emit_table(args, table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
