"""How close a chunk that starts mid-sequence comes to a render from the start, per warm-up length:
frame 20 of a 36-frame orbit (160x120, fast network) rendered after K warm-up frames vs in order.

    python scripts/warmup_check.py
"""
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.pipeline import SRRenderer, SRSettings  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def main():
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cams = orbit_path(c, r, 36, 160, 120, azimuth_end=120.0)
    full = SRRenderer(vol, 135.44, cams)
    in_order = [full.render(i) for i in range(20)][19]
    for k in (0, 2, 4, 8):
        chunk = SRRenderer(vol, 135.44, cams, SRSettings(warmup=k)).render(19)
        d = np.abs(chunk.combined - in_order.combined)
        print(f"warm-up {k}: Combined max |diff| {d.max():.4f}, mean {d.mean():.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
