"""Bad inputs give one clear line and a non-zero exit; the CLI end to end; no overwriting unless asked."""
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from isosr_addon.cli import main
from isosr_addon.errors import IsoSRError
from isosr_addon.exr import read_exr
from isosr_addon.volume import import_openvdb, load_volume, save_vdb

NUT = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "isosr_addon", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def odd_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    vdb = import_openvdb()
    (d / "text.vdb").write_text("not a volume")
    vec = vdb.Vec3SGrid()
    vec.name = "velocity"
    vec.copyFromArray(np.ones((3, 3, 3, 3), np.float32))
    dens = vdb.FloatGrid()
    dens.name = "density"
    dens.copyFromArray(np.ones((3, 3, 3), np.float32))
    vdb.write(str(d / "vec.vdb"), grids=[vec, dens])
    empty = vdb.FloatGrid()
    empty.name = "nothing"
    vdb.write(str(d / "empty.vdb"), grids=[empty])
    return d


def test_load_errors(odd_files):
    with pytest.raises(IsoSRError, match="not found"):
        load_volume(str(odd_files / "missing.vdb"))
    with pytest.raises(IsoSRError, match="not an OpenVDB file"):
        load_volume(str(odd_files / "text.vdb"))
    with pytest.raises(IsoSRError, match=r"no grid named 'temp'; its grids are: ") as exc:
        load_volume(str(odd_files / "vec.vdb"), "temp")
    assert "velocity (Vec3SGrid)" in str(exc.value) and "density (FloatGrid)" in str(exc.value)
    with pytest.raises(IsoSRError, match="not a scalar grid; choose a scalar grid: density"):
        load_volume(str(odd_files / "vec.vdb"), "velocity")
    with pytest.raises(IsoSRError, match="empty"):
        load_volume(str(odd_files / "empty.vdb"))
    v = load_volume(str(odd_files / "vec.vdb"))  # default: the first float grid
    assert v.grid_name == "density"


def test_anisotropic_rotated_transform_is_kept(tmp_path):
    m = np.array([[0.0, -0.02, 0.0, 1.5], [0.01, 0.0, 0.0, -2.0], [0.0, 0.0, 0.03, 0.25], [0, 0, 0, 1.0]])
    path = str(tmp_path / "aniso.vdb")
    save_vdb(path, np.ones((4, 5, 6), np.float32), m, index_origin=(-3, 7, 2))
    v = load_volume(path)
    assert np.allclose(v.index_to_world, m) and v.active_bbox == ((-3, 7, 2), (0, 11, 7))
    assert np.allclose(v.voxel_size, (0.01, 0.02, 0.03))
    # world position of the array's [1, 1, 1] (pad included) is VDB voxel (-3, 7, 2)
    assert np.allclose(v.local_to_world @ (1, 1, 1, 1), m @ (-3, 7, 2, 1))


@pytest.mark.parametrize("args,msg", [
    (["gbuffer", "missing.vdb", "--iso", "1", "--size", "8x8"], "volume file not found"),
    (["gbuffer", NUT, "--iso", "1", "--size", "8x8", "--grid", "nope"], "no grid named 'nope'"),
    (["gbuffer", NUT, "--iso", "1"], "--size"),
    (["gbuffer", NUT, "--iso", "1", "--size", "8x8", "--frames", "0"], "--frames must be at least 1"),
    (["gbuffer", NUT, "--iso", "1", "--size", "8x8", "--ssaa", "0"], "supersampling"),
    (["gbuffer", NUT, "--iso", "1", "--size", "8x8", "--camera", "missing.json"], "camera file not found"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, args, msg):
    code = main(args + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and msg in err and err.startswith("isosr: error:") and "Traceback" not in err
    written = os.listdir(tmp_path / "o") if (tmp_path / "o").exists() else []
    assert not [f for f in written if f.endswith(".exr")]


def test_cli_bad_size_is_an_argparse_error(tmp_path):
    r = run_cli("gbuffer", NUT, "--iso", "1", "--size", "big", "--out", str(tmp_path))
    assert r.returncode == 2 and "size must look like 1920x1080" in r.stderr and "Traceback" not in r.stderr


def test_cli_end_to_end_and_no_overwrite(tmp_path):
    out = str(tmp_path / "seq")
    args = ["gbuffer", NUT, "--iso", "135.44", "--size", "40x30", "--frames", "3", "--ao-samples", "8",
            "--preview", "--out", out]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    names = sorted(os.listdir(out))
    assert names == ["0001.exr", "0001.png", "0002.exr", "0002.png", "0003.exr", "0003.png", "camera.json"]
    ch, meta = read_exr(os.path.join(out, "0002.exr"))
    for name in ["Combined.R", "Combined.A", "Depth.Z", "Normal.X", "ViewNormal.Z", "Ambient Occlusion.G",
                 "Mask.V", "Vector.W"]:
        assert f"ViewLayer.{name}" in ch
    assert meta["iso"] == 135.44 and meta["ao_samples"] == 8 and meta["frame"] == 2 and "ao_radius" in meta
    cov = 0.5 * ch["ViewLayer.Mask.V"] + 0.5
    assert np.allclose(ch["ViewLayer.Combined.A"], cov) and cov.max() == 1
    assert np.all(ch["ViewLayer.Depth.Z"][cov == 0] == 1e10)
    first, _ = read_exr(os.path.join(out, "0001.exr"))
    assert np.all(first["ViewLayer.Vector.X"] == 0) and np.abs(ch["ViewLayer.Vector.X"]).max() > 0
    before = os.path.getmtime(os.path.join(out, "0001.exr"))
    r2 = run_cli(*args)
    assert r2.returncode == 2 and "--overwrite" in r2.stderr
    assert os.path.getmtime(os.path.join(out, "0001.exr")) == before
    # the written cameras reproduce the frames
    out2 = str(tmp_path / "again")
    r3 = run_cli("gbuffer", NUT, "--iso", "135.44", "--camera", os.path.join(out, "camera.json"),
                 "--ao-samples", "8", "--out", out2)
    assert r3.returncode == 0, r3.stderr
    again, _ = read_exr(os.path.join(out2, "0002.exr"))
    for k in ch:
        assert np.array_equal(ch[k], again[k]), k


def test_help_teaches():
    r = run_cli("gbuffer", "--help")
    assert r.returncode == 0 and "examples:" in r.stdout and "--ao-samples" in r.stdout
