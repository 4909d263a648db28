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


def corner_uniform(v, sign, iso):
    """The definition in numpy: a trilinear cell whose 8 corners all satisfy sign * (v - iso) > 0, or none do."""
    g = sign * (v.astype(np.float64) - iso) > 0
    above = sum(g[i:i + v.shape[0] - 1, j:j + v.shape[1] - 1, k:k + v.shape[2] - 1].astype(np.int8)
                for i in (0, 1) for j in (0, 1) for k in (0, 1))
    return (above == 0) | (above == 8)


@pytest.mark.parametrize("shape", [(3, 3, 3), (5, 7, 9), (12, 10, 17), (9, 4, 33)])
def test_uniform_cell_bits_equal_the_corner_definition(shape):
    from isosr_addon.volume import volume_from_array

    rng = np.random.default_rng(sum(shape))
    v = np.cumsum(rng.normal(size=shape), axis=2).astype(np.float32)   # smooth along z: runs of uniform cells
    vol = volume_from_array(v, padded=True)
    for inside, iso in (("above", 0.3), ("below", -0.7), ("above", float(v.max()) + 1)):
        vol.inside = inside
        bits = vol.uniform_cells(iso)
        nz = shape[2] - 1
        assert bits.shape == (shape[0] - 1, shape[1] - 1, -(-nz // 8)) and bits.dtype == np.uint8
        unpacked = np.unpackbits(bits, axis=2, bitorder="little")
        want = corner_uniform(v, vol.sign, iso)
        np.testing.assert_array_equal(unpacked[..., :nz].astype(bool), want)
        assert not unpacked[..., nz:].any()   # the padding bits never mark a cell that does not exist
        if iso > v.max():
            assert want.all()
        elif min(shape) > 3:
            assert 0 < want.mean() < 1


@pytest.mark.parametrize("iso,elev", [(135.44, 25.0), (60.0, -40.0)])
def test_cell_skipping_alone_matches_plain_march(monkeypatch, iso, elev):
    """With no brick skippable, only the uniform-cell walk skips: the same hits as a march of every sample."""
    from isosr_addon.volume import Volume

    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 120, 90, azimuth_start=20.0, elevation=elev, distance=1.6)[0]
    plain = render_gbuffer(vol, cam, iso, step=0.5, skip_empty=False)
    monkeypatch.setattr(Volume, "brick_state", lambda self, iso: np.zeros(self.bricks()[0].shape, np.int8))
    cells = render_gbuffer(vol, cam, iso, step=0.5)
    assert corner_uniform(vol.values, vol.sign, iso).mean() > 0.8   # the cells skip most of the box
    assert np.array_equal(cells.hit, plain.hit) and cells.hit.sum() > 100
    assert np.abs(cells.depth - plain.depth).max() < 0.5 / 1024 * vol.voxel_size.max()
    assert np.abs(cells.normal - plain.normal).max() < 1e-2
    # the march reads the bits: with every cell marked uniform, rays walk through the surface
    real = Volume.uniform_cells
    monkeypatch.setattr(Volume, "uniform_cells", lambda self, iso: np.full_like(real(self, iso), 255))
    wrong = render_gbuffer(vol, cam, iso, step=0.5)
    assert wrong.hit.sum() < 0.5 * plain.hit.sum()
