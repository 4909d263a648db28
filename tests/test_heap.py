"""heap.py: the C heap of a process that renders frame after frame."""
import subprocess
import sys

from conftest import ROOT


def test_heap_keeps_a_frames_memory_for_the_next():
    """heap.keep_frame_memory: a frame-sized array allocated and freed again and again faults its pages in once,
    not at every allocation (glibc maps it freshly each time by default). In a fresh process: the setting is
    the process's."""
    probe = (
        "import platform, resource, sys, numpy as np\n"
        "from isosr_addon.heap import keep_frame_memory\n"
        "kept = keep_frame_memory() if sys.argv[1] == '1' else None\n"
        "def faults():\n"
        "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "a = np.ones(40 << 20, np.uint8); del a\n"   # above glibc's largest dynamic threshold (32 MB)
        "f0 = faults()\n"
        "for _ in range(10):\n"
        "    a = np.ones(40 << 20, np.uint8); del a\n"
        "print(kept, faults() - f0, platform.libc_ver()[0])\n")
    out = {}
    for keep in ("0", "1"):
        res = subprocess.run([sys.executable, "-c", probe, keep], capture_output=True, text=True, cwd=ROOT,
                             check=True)
        kept, n, libc = res.stdout.split()
        out[keep] = (kept, int(n), libc)
    assert out["1"][2] == "glibc", "CI runs on glibc, where the setting applies"
    assert out["1"][0] == "True"
    # (numpy asks for huge pages for large arrays: a fault maps 2 MB or 4 KB, so count faults, not pages)
    assert out["0"][1] >= 10                 # glibc's default: every allocation faults its memory in afresh
    assert out["1"][1] * 20 < out["0"][1]    # kept: it stays mapped from one allocation to the next
