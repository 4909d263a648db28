"""The packaged extension: `make extension`'s linux zip installs into a fresh user folder and renders a frame in an
interpreter that has only bpy and numpy, i.e. with nothing but the wheels bundled in the zip."""
import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT

CACHE = os.path.join(os.path.expanduser("~/.cache/isosr"), "dist-test")


@pytest.fixture(scope="module")
def linux_zip():
    if not sys.platform.startswith("linux"):
        pytest.skip("the install check runs the linux zip")
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "extension.py"), CACHE], check=True,
                   stdout=subprocess.DEVNULL)
    return next(os.path.join(CACHE, z) for z in os.listdir(CACHE) if z.endswith("linux_x64.zip"))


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
    from isosr_addon.camera import orbit_path
    from isosr_addon.volume import load_volume

    vdb = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
    c, r = load_volume(vdb).bounding_sphere()
    cam = orbit_path(c, r, 1, 96, 64)[0]
    camera = json.dumps(dict(matrix_world=cam.matrix_world.tolist(), lens=cam.lens, clip_start=cam.clip_start,
                             clip_end=cam.clip_end))
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"), PYTHONPATH=isolated_site(tmp_path),
               PYTHONNOUSERSITE="1")
    proc = subprocess.run([sys.executable, "-S", os.path.join(ROOT, "tests", "extension_install_check.py"),
                           linux_zip, vdb, str(tmp_path), camera], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    user = str(tmp_path / "user")
    assert all(p.startswith(user) for p in result["modules"].values()), result["modules"]
    assert 0.02 < result["coverage_mean"] < 0.9
