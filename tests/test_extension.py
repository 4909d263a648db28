"""The packaged extension: `make extension`'s linux zip installs into a fresh user folder and renders a 2-frame
animation with every pass in an interpreter that has only bpy and numpy, i.e. with nothing but the wheels bundled in
the zip (cp311 ones under Blender 5.0, cp313 ones under 5.3: make test runs this in both)."""
import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT

CACHE = os.path.join(os.path.expanduser("~/.cache/isosr"), "dist-test")


def _linux_zips(folder):
    return sorted(os.path.join(folder, z) for z in os.listdir(folder) if z.endswith("linux_x64.zip")) \
        if os.path.isdir(folder) else []


@pytest.fixture(scope="module")
def linux_zip():
    """The zip, built by scripts/extension.py. make test empties ISOSR_TEST_DIST and passes it to both of its runs:
    the first builds the zip there (with Blender 5.0's tool, as `make extension` does) and the second installs
    that same zip, the one users get. Without ISOSR_TEST_DIST every session builds its own."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the install check runs the linux zip")
    shared = os.environ.get("ISOSR_TEST_DIST")
    out = shared or CACHE
    if not (shared and _linux_zips(out)):
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "extension.py"), out], check=True,
                       stdout=subprocess.DEVNULL)
    zips = _linux_zips(out)
    assert len(zips) == 1, zips
    return zips[0]


def test_the_checkouts_manifest_lists_the_pinned_wheels(linux_zip):
    """The zip's manifest (synced to requirements.txt's pins in the staging copy) is the committed one: a pin changed
    without `make extension` (which rewrites the checkout's manifest) fails here, not in a user's Blender."""
    import zipfile

    with zipfile.ZipFile(linux_zip) as z:
        built = z.read("blender_manifest.toml").decode()
    wheels = lambda text: [ln.strip() for ln in text.splitlines() if ln.strip().startswith('"./wheels/')]  # noqa: E731
    committed = open(os.path.join(ROOT, "blender_manifest.toml")).read()
    assert wheels(built) == wheels(committed), "run `make extension` to update blender_manifest.toml"


def isolated_site(tmp_path):
    """A folder of links to bpy and numpy (and bpy's own runtime needs) only."""
    import bpy
    import numpy

    site = tmp_path / "site"
    site.mkdir()
    src = os.path.dirname(os.path.dirname(numpy.__file__))
    assert os.path.dirname(os.path.dirname(bpy.__file__)).startswith(src)
    for name in os.listdir(src):
        if name.split("-")[0].split(".")[0] in ("bpy", "numpy", "zstandard", "requests", "urllib3", "idna",
                                                  "certifi", "charset_normalizer"):
            os.symlink(os.path.join(src, name), site / name)
    return str(site)


def test_packaged_extension_installs_and_renders_with_its_own_wheels(tmp_path, linux_zip):
    import bpy
    import numpy

    from isosr_addon.camera import orbit_path
    from isosr_addon.volume import load_volume

    vdb = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
    c, r = load_volume(vdb).bounding_sphere()
    cameras = json.dumps([dict(matrix_world=cam.matrix_world.tolist(), lens=cam.lens, clip_start=cam.clip_start,
                               clip_end=cam.clip_end)
                          for cam in orbit_path(c, r, 2, 96, 64, azimuth_start=0, azimuth_end=30)])
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), PYTHONPATH=isolated_site(tmp_path),
               PYTHONNOUSERSITE="1")
    proc = subprocess.run([sys.executable, "-S", os.path.join(ROOT, "tests", "extension_install_check.py"),
                           linux_zip, vdb, str(tmp_path), cameras], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    user = str(tmp_path / "user")
    assert all(p.startswith(user) for p in result["modules"].values()), result["modules"]
    # this interpreter's Blender, Python and numpy (bpy 5.3 brings numpy 2), with the zip's own wheels for it
    assert (result["blender"], result["python"], result["numpy"]) == (
        bpy.app.version_string, "%d.%d" % sys.version_info[:2], numpy.__version__)
    # bundled wheels are installed under extensions/.local/lib/pythonX.Y: this Python's tag's wheels were used
    assert f"python{result['python']}" in result["modules"]["numba"], result["modules"]
    assert len(result["frames"]) == 2 and result["frames_differ"]
    for f in result["frames"]:
        assert {"Combined", "Depth", "Normal", "AO", "ViewNormal", "Coverage", "Mask"} <= set(f["passes"]), f
        assert 0.02 < f["coverage_mean"] < 0.9
