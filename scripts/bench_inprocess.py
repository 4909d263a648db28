"""The speed/accuracy trade at 1080p, in process: `python -m isosr_addon bench` on engine.vdb (every method on the
same 3 frames of an orbit, scored against the reference), its bench.json kept as --out and its table put into
README.md's <!-- bench_inprocess --> block. The figure (bench.png) stays in the run's folder.

    python scripts/bench_inprocess.py --out bench/inprocess_1080.json --readme README.md
    python scripts/bench_inprocess.py --table bench/inprocess_1080.json --readme README.md   # the table only
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.bench import report_md  # noqa: E402

SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
BENCH_ARGS = ["--size", "1920x1080", "--frames", "3", "--runs", "3", "--slow-seconds", "60"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volume", default=os.path.join(SHARED, "engine.vdb"))
    ap.add_argument("--iso", type=float, default=72.93)
    ap.add_argument("--out", help="where the run's bench.json goes")
    ap.add_argument("--readme")
    ap.add_argument("--table", metavar="JSON", help="only regenerate the --readme block from this JSON")
    args = ap.parse_args()
    if args.table:
        doc = json.load(open(args.table))
    else:
        if not args.out:
            ap.error("--out is required for a run")
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "isosr_addon", "bench", args.volume, "--iso", str(args.iso), *BENCH_ARGS,
                   "--out", tmp, "--overwrite"]
            subprocess.run(cmd, cwd=ROOT, check=True)
            doc = json.load(open(os.path.join(tmp, "bench.json")))
            doc["command"] = " ".join(["python -m isosr_addon bench", os.path.relpath(args.volume, ROOT),
                                       "--iso", str(args.iso), *BENCH_ARGS])
            from isosr_addon.atomic import write_json_atomic
            write_json_atomic(args.out, doc)
            if os.path.exists(os.path.join(tmp, "bench.png")):   # renders are not committed: out/ is ignored
                os.makedirs(os.path.join(ROOT, "out"), exist_ok=True)
                shutil.copy(os.path.join(tmp, "bench.png"), os.path.join(ROOT, "out", "bench_inprocess_1080.png"))
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "bench_inprocess", f"`{doc.get('command', '')}`:\n\n" + report_md(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
