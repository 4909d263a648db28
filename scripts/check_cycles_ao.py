"""Which of our AO definitions Cycles' AO pass matches: engine.vdb at 96x64, Cycles 64 spp vs the ray-caster at
2x2 samples with 256 rays, with and without the distance falloff, on pixels both cover fully.

    python scripts/check_cycles_ao.py
"""
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon import cycles_ref  # noqa: E402
from isosr_addon.ao import default_radius  # noqa: E402
from isosr_addon.camera import orbit_path  # noqa: E402
from isosr_addon.raycast import render_gbuffer  # noqa: E402
from isosr_addon.volume import load_volume  # noqa: E402


def main():
    vol = load_volume(os.path.join(ROOT, "..", "shared", "volumes", "engine.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 96, 64)[0]
    scene = cycles_ref.build_scene(vol.path, "density", 72.93, default_radius(vol))
    cyc, _ = cycles_ref.render(scene, cam, 64)
    cycles_ref.remove_scene(scene)
    ours = {f: render_gbuffer(vol, cam, 72.93, ssaa=2, ao_samples=256, ao_falloff=f) for f in (False, True)}
    both = (cyc.coverage > 0.99) & (ours[False].coverage > 0.99)
    print(f"Cycles mean AO {cyc.ao[both].mean():.3f}")
    for f, g in ours.items():
        print(f"ours falloff={f}: mean {g.ao[both].mean():.3f}, mean |diff| to Cycles "
              f"{np.abs(g.ao - cyc.ao)[both].mean():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
