"""Empty-space skipping changes the cost of a march, never its result: same hits as a plain march."""
import os

import numpy as np
import pytest

from conftest import ROOT
from isosr_addon.camera import orbit_path
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume


@pytest.mark.parametrize("iso,elev", [(135.44, 25.0), (60.0, -40.0), (220.0, 80.0)])
def test_skipping_matches_plain_march(iso, elev):
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 120, 90, azimuth_start=20.0, elevation=elev, distance=1.6)[0]
    fast = render_gbuffer(vol, cam, iso, step=0.5)
    state = vol.brick_state(iso)
    assert (state != 0).mean() > 0.2  # skipping really happens here
    plain = render_gbuffer(vol, cam, iso, step=0.5, skip_empty=False)
    assert np.array_equal(fast.hit, plain.hit) and fast.hit.sum() > 100
    # only the bisection bracket differs: depth within a step / 2^10
    assert np.abs(fast.depth - plain.depth).max() < 0.5 / 1024 * vol.voxel_size.max()
    assert np.abs(fast.normal - plain.normal).max() < 1e-2
