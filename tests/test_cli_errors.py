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
    (["gbuffer", NUT, "--iso", "1", "--size", "8x8", "--edge-ssaa", "17"], "edge supersampling must be an integer"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--edge-ssaa", "-1"], "edge supersampling must be an integer"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--upscale", "bilinear", "--edge-ssaa", "3"],
     "--edge-ssaa: with --sr ao, or a geometry network whose geometry is accumulated"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--model", "fast", "--network-geometry", "network",
      "--edge-ssaa", "0"], "--edge-ssaa: with --sr ao, or a geometry network whose geometry is accumulated"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--model", "fast", "--ssaa", "2"], "--ssaa: only with --sr ao"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--upscale", "bilinear", "--accumulate", "4"],
     "--accumulate: with --sr ao, or a geometry network"),
    (["render", NUT, "--iso", "1", "--size", "8x8", "--model", "fast", "--network-ao", "rays",
      "--network-geometry", "network", "--accumulate", "4"], "--accumulate: with --sr ao, or a geometry network"),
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


def _camera_file(tmp_path, **entry):
    import json

    doc = {"width": 32, "height": 24, "frames": [dict({"matrix_world": np.eye(4).tolist()}, **entry)]}
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(doc))
    return str(p)


@pytest.mark.parametrize("extra,msg", [
    (["--tile", "-1"], "tile size must be an integer of at least 16"),
    (["--tile", "0"], "tile size must be an integer of at least 16"),
    (["--factor", "0"], "upscaling factor must be an integer from 1 to 16"),
    (["--ambient", "nan"], "shading ambient must be a finite number"),
    (["--specular", "-1"], "shading specular must be a finite number >= 0"),
    (["--ao-strength", "2"], "ao_strength must be from 0 to 1"),
    (["--light", "0,0,0"], "light_dir must not be zero"),
    (["--sr", "ao", "--ao-rays", "0"], "AO rays per sample must be an integer from 1 to 256"),
    (["--sr", "ao", "--accumulate", "1000"], "sub-frames to accumulate must be an integer from 1 to 256"),
])
def test_render_numeric_options_are_checked(tmp_path, capsys, extra, msg):
    code = main(["render", NUT, "--iso", "135", "--size", "32x24", "--upscale", "bilinear", *extra,
                 "--out", str(tmp_path / "o")] if "--sr" not in extra else
                ["render", NUT, "--iso", "135", "--size", "32x24", *extra, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and msg in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists() or not [f for f in os.listdir(tmp_path / "o") if f.endswith(".exr")]


def test_resume_continues_only_with_the_method_the_frames_were_rendered_by(tmp_path, capsys):
    out = str(tmp_path / "o")
    args = ["render", NUT, "--iso", "135", "--size", "32x24", "--frames", "2", "--out", out]
    assert main([*args, "--upscale", "bilinear", "--end", "1"]) == 0
    capsys.readouterr()
    assert main([*args, "--resume"]) == 2   # the default is --sr ao now: frame 2 would be of another method
    err = capsys.readouterr().err
    assert "were rendered by bilinear, this run would render by ao:bilateral" in err and err.count("\n") == 1, err
    assert sorted(f for f in os.listdir(out) if f.endswith(".exr")) == ["0001.exr"]
    assert main([*args, "--resume", "--upscale", "bilinear"]) == 0
    assert sorted(f for f in os.listdir(out) if f.endswith(".exr")) == ["0001.exr", "0002.exr"]


@pytest.mark.parametrize("entry,msg", [
    ({"shift_x": float("nan")}, "shift_x must be a finite number"),
    ({"width": 10 ** 6, "height": 10 ** 6}, "image size must be from 1x1 to 16384x16384"),
])
def test_camera_file_values_are_checked(tmp_path, capsys, entry, msg):
    code = main(["render", NUT, "--iso", "135", "--camera", _camera_file(tmp_path, **entry), "--upscale",
                 "bilinear", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and msg in err and err.count("\n") == 1, err


def test_camera_file_entries_must_be_objects(tmp_path):
    from isosr_addon.camera import load_camera_path

    p = tmp_path / "c.json"
    p.write_text('{"width": 8, "height": 8, "frames": [1, 2]}')
    with pytest.raises(IsoSRError, match="frame entry 0: expected an object"):
        load_camera_path(str(p))


def test_an_unexpected_error_is_one_line_unless_debug(tmp_path, monkeypatch, capsys):
    import isosr_addon.cli as cli

    def boom(args):
        raise ZeroDivisionError("simulated bug")
    monkeypatch.setattr(cli, "cmd_info", boom)
    assert cli.main(["info", NUT]) == 1
    err = capsys.readouterr().err
    assert err == "isosr: error: unexpected ZeroDivisionError: simulated bug (run with --debug for the traceback)\n"
    with pytest.raises(ZeroDivisionError):
        cli.main(["info", NUT, "--debug"])


def test_a_full_disk_leaves_no_partial_frame(tmp_path, monkeypatch, capsys):
    import errno

    import isosr_addon.gbuffer as gb
    from isosr_addon.atomic import atomic_write

    original, calls = gb.write_exr, []

    def full(path, *a, **k):   # the second frame's write fills the disk half-way through its temporary file
        calls.append(path)
        if len(calls) == 2:
            with atomic_write(path, ".exr") as tmp:
                open(tmp, "wb").write(b"half a frame")
                raise OSError(errno.ENOSPC, "No space left on device", tmp)
        return original(path, *a, **k)
    monkeypatch.setattr(gb, "write_exr", full)
    out = tmp_path / "o"
    code = main(["render", NUT, "--iso", "135", "--size", "32x24", "--frames", "3", "--upscale", "bilinear",
                 "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("isosr: error: cannot write or read") and "No space left" in err[-1]
    # frame 1 whole, frame 2 absent (no temporary left either), frame 3 never started
    assert sorted(f for f in os.listdir(out) if not f.endswith(".json")) == ["0001.exr", "0001.png"]
