"""Whole-process A/B of a code change: the same `python -m isosr_addon ...` command run in two checkouts,
alternating (so the machine's drift falls on both), each run timed from start to exit with its files written.

    python scripts/ab_processes.py --before /tmp/old --pairs 3 --out bench/X.json -- render VOL --iso V --sr ao ...

Each run writes into a fresh temporary folder (`--out DIR` is appended to the command) that is removed after.
One unrecorded run per checkout first, so numba's compile (once per checkout) is not timed. Where the command
writes timings.json (render), each run also keeps its in-process stage times: the median over frames 2 on of
each stage (frame 1 has no history to carry). Each run's peak resident memory is its own (wait4's rusage).
"""
import argparse
import json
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


def stage_medians(out: str) -> dict:
    """{stage: median seconds over frames 2 on} of a render's timings.json, {} without one."""
    path = os.path.join(out, "timings.json")
    if not os.path.exists(path):
        return {}
    frames = json.load(open(path))["frames"][1:]
    stages = sorted({k for f in frames for k, v in f.items() if isinstance(v, float)})
    return {k: round(statistics.median(f.get(k, 0.0) for f in frames), 4) for k in stages}


def run(checkout: str, args: list) -> tuple[float, dict, float]:
    """(wall seconds, stage_medians, peak resident MiB) of one whole process."""
    out = tempfile.mkdtemp(prefix="isosr-ab-")
    try:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "isosr_addon", *args, "--out", out], cwd=checkout,
                                stdout=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)   # this child's own rusage (ru_maxrss: KiB on Linux)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, proc.args)
        return wall, stage_medians(out), usage.ru_maxrss / 1024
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
            wall, stages, rss = run(sides[side], args)
            runs.append(dict(side=side, wall_s=round(wall, 3), peak_rss_mib=round(rss, 1), stage_median_s=stages))
            print(runs[-1], flush=True)
    med = {s: statistics.median(r["wall_s"] for r in runs if r["side"] == s) for s in sides}
    stage_med = {s: {k: round(statistics.median(r["stage_median_s"][k] for r in runs if r["side"] == s
                                                 and k in r["stage_median_s"]), 4)
                     for k in sorted({k for r in runs if r["side"] == s for k in r["stage_median_s"]})}
                 for s in sides}
    write_json_atomic(a.out, dict(
        command=" ".join(["scripts/ab_processes.py", *sys.argv[1:]]), isosr_args=args,
        commits={s: commit(p) for s, p in sides.items()}, machine=f"{os.uname().machine}, {os.cpu_count()} cores",
        runs=runs, median_wall_s=med, speedup=round(med["before"] / med["after"], 3), median_stage_s=stage_med,
        median_peak_rss_mib={s: statistics.median(r["peak_rss_mib"] for r in runs if r["side"] == s) for s in sides}))
    print(f"median wall: before {med['before']:.2f} s, after {med['after']:.2f} s "
          f"({med['before'] / med['after']:.2f}x)")


if __name__ == "__main__":
    main()
