"""Whole-process A/B of a code change: the same `python -m isosr_addon ...` command run in two checkouts,
alternating (so the machine's drift falls on both), each run timed from start to exit with its files written.

    python scripts/ab_processes.py --before /tmp/old --pairs 3 --out bench/X.json -- render VOL --iso V --sr ao ...

Each run writes into a fresh temporary folder (`--out DIR` is appended to the command) that is removed after.
One unrecorded run per checkout first, so numba's compile (once per checkout) is not timed.
"""
import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402


def commit(path: str) -> str:
    return subprocess.run(["git", "-C", path, "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()


def run(checkout: str, args: list) -> float:
    out = tempfile.mkdtemp(prefix="isosr-ab-")
    try:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "isosr_addon", *args, "--out", out], cwd=checkout, check=True,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, help="checkout of the code before the change")
    ap.add_argument("--after", default=ROOT, help="checkout of the code after it (default: this one)")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--out", required=True)
    ap.add_argument("args", nargs=argparse.REMAINDER, help="after --: the isosr_addon command line")
    a = ap.parse_args()
    args = a.args[1:] if a.args[:1] == ["--"] else a.args
    sides = {"before": a.before, "after": a.after}
    for path in sides.values():
        run(path, args)
    runs = []
    for i in range(a.pairs):
        for side in (("before", "after") if i % 2 == 0 else ("after", "before")):
            runs.append(dict(side=side, wall_s=round(run(sides[side], args), 3)))
            print(runs[-1], flush=True)
    med = {s: statistics.median(r["wall_s"] for r in runs if r["side"] == s) for s in sides}
    write_json_atomic(a.out, dict(
        command=" ".join(["scripts/ab_processes.py", *sys.argv[1:]]), isosr_args=args,
        commits={s: commit(p) for s, p in sides.items()}, machine=f"{os.uname().machine}, {os.cpu_count()} cores",
        runs=runs, median_wall_s=med, speedup=round(med["before"] / med["after"], 3)))
    print(f"median wall: before {med['before']:.2f} s, after {med['after']:.2f} s "
          f"({med['before'] / med['after']:.2f}x)")


if __name__ == "__main__":
    main()
