"""Every real volume in ../shared/volumes loads and renders a 64x64 frame with hits (skipped when absent)."""
import os

import numpy as np
import pytest

from conftest import SHARED
from isosr_addon.camera import orbit_path
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume, suggest_isovalue

ENTRIES = []
if os.path.exists(os.path.join(SHARED, "manifest.json")):
    import json

    with open(os.path.join(SHARED, "manifest.json")) as f:
        ENTRIES = json.load(f)


@pytest.mark.skipif(not ENTRIES, reason="../shared/volumes is absent")
@pytest.mark.parametrize("entry", ENTRIES, ids=[e["file"] for e in ENTRIES])
def test_renders_with_hits(entry):
    vol = load_volume(os.path.join(SHARED, entry["file"]), entry.get("grid"))
    assert vol.grid_name == entry["grid"]
    lo, hi = vol.value_range()
    # the manifest's range is over active voxels; ours also holds inactive values (background, level-set interior)
    assert lo <= entry["value_min"] + 1e-6
    assert np.isclose(lo, entry["value_min"], atol=1e-6) or abs(lo) == abs(vol.background)
    assert hi >= entry["value_max"] - 1e-6
    assert np.isclose(hi, entry["value_max"], rtol=1e-5, atol=1e-6) or abs(hi) == abs(vol.background)
    assert np.allclose(vol.voxel_size, entry["voxel_size"], rtol=1e-3)
    if entry.get("otsu_isovalue") is not None:
        iso = entry["otsu_isovalue"]
        # the manifest's Otsu threshold was computed independently: the Suggest value agrees with it
        assert abs(suggest_isovalue(vol) - iso) < 0.01 * (entry["value_max"] - entry["value_min"])
    elif vol.grid_class == "level set":
        iso = 0.0
    else:
        iso = suggest_isovalue(vol)
    c, r = vol.bounding_sphere()
    cam = orbit_path(c, r, 1, 64, 64, azimuth_start=35.0, elevation=25.0)[0]
    g = render_gbuffer(vol, cam, iso, ao_samples=4)
    assert g.hit.sum() > 20, f"{entry['file']} at iso {iso}: {g.hit.sum()} pixels hit"
    n = g.normal[g.coverage == 1]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-3)
    for a in (g.depth, g.position, g.ao):
        assert np.all(np.isfinite(a))
