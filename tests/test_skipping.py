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


def test_brick_ranges_equal_the_cell_corner_definition_in_a_fraction_of_the_memory():
    import tracemalloc

    from isosr_addon.volume import _brick_minmax

    def by_corners(v, b):   # the definition: min/max over the 8 corners of every cell, then over b^3 cells
        corners = [v[i:i + v.shape[0] - 1, j:j + v.shape[1] - 1, k:k + v.shape[2] - 1]
                   for i in (0, 1) for j in (0, 1) for k in (0, 1)]
        cmin, cmax = np.minimum.reduce(corners), np.maximum.reduce(corners)
        nb = [-(-n // b) for n in cmin.shape]
        pad = [(0, nb[a] * b - cmin.shape[a]) for a in range(3)]
        shape = (nb[0], b, nb[1], b, nb[2], b)
        return (np.pad(cmin, pad, constant_values=np.inf).reshape(shape).min(axis=(1, 3, 5)),
                np.pad(cmax, pad, constant_values=-np.inf).reshape(shape).max(axis=(1, 3, 5)))

    rng = np.random.default_rng(0)
    for shape in [(3, 3, 3), (9, 9, 9), (10, 17, 33), (64, 40, 25)]:
        v = rng.random(shape, dtype=np.float32)
        for got, want in zip(_brick_minmax(v, 8), by_corners(v, 8)):
            np.testing.assert_array_equal(got, want)
    v = rng.random((130, 130, 66), dtype=np.float32)
    tracemalloc.start()
    _brick_minmax(v, 8)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.5 * v.nbytes    # the 8-corner version peaks near 10x the volume
