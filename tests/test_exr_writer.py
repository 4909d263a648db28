"""The EXR encoder for rle (exr.write_rle_exr) writes what OpenEXR's own writer writes, byte for
byte: OpenEXR is the independent path, and Blender reads these files as passes (test_exr_blender.py)."""
import io
import os

import numpy as np
import pytest

from conftest import SPHERE_C, camera_towards
from isosr_addon.errors import IsoSRError
from isosr_addon.exr import _planes, header_strings, read_exr, write_exr, write_rle_exr
from isosr_addon.gbuffer import render_frame
from isosr_addon.passes import exr_dtype
from isosr_addon.shading import shade

META = {"frame": 3}


def file_bytes(tmp_path, channels, openexr=False, codec="rle") -> bytes:
    """The file write_exr writes: rle encoded here, or with openexr by OpenEXR's own writer."""
    path = str(tmp_path / f"{codec}_{openexr}.exr")
    write_exr(path, channels, META, codec, openexr=openexr)
    return open(path, "rb").read()


def banded_bytes(channels, band) -> bytes:
    f = io.BytesIO()
    write_rle_exr(f, channels, header_strings(META), band)
    return f.getvalue()


def runs_and_noise(rng, shape, dtype):
    """Rows of constant runs of every length around RLE's limits (1-3, 127-129, 255-257 bytes) between noise."""
    H, W = shape
    out = np.empty(H * W, dtype)
    p = 0
    while p < out.size:
        n = int(rng.choice([1, 2, 3, 4, 7, 8, 9, 63, 64, 65, 127, 128, 129, 255, 256, 257]))
        if rng.random() < 0.5:
            out[p:p + n] = dtype(rng.integers(0, 4))
        else:
            out[p:p + n] = rng.standard_normal(len(out[p:p + n])).astype(dtype)
        p += n
    return out.reshape(H, W)


@pytest.mark.parametrize("shape", [(1, 1), (5, 3), (9, 301), (4, 1024)])
def test_encoder_writes_what_openexr_writes(tmp_path, shape):
    rng = np.random.default_rng(shape[1])
    channels = {"ViewLayer.Combined.R": runs_and_noise(rng, shape, np.float16),
                "ViewLayer.Combined.A": np.ones(shape, np.float16),
                "ViewLayer.Depth.Z": runs_and_noise(rng, shape, np.float32),
                "ViewLayer.Normal.X": np.full(shape, np.nan, np.float16),
                "ViewLayer.Vector.X": np.where(rng.random(shape) < 0.5, np.inf, -0.0).astype(np.float32)}
    expected = file_bytes(tmp_path, channels, openexr=True)
    assert file_bytes(tmp_path, channels) == expected
    for band in (1, 2):   # rows encoded and written a band at a time
        assert banded_bytes(channels, band) == expected


def test_encoder_on_a_rendered_frame_and_long_names(tmp_path, sphere):
    """A real frame's passes (background, surface, the float32 Depth that RLE cannot shrink), all-half and
    all-float channel sets, and a channel name past 31 bytes (the version field's long-names flag)."""
    cams = [camera_towards(SPHERE_C, (1, 0.2, 0.3), 10.0, width=96, height=61)] * 2
    g = render_frame(sphere, cams, 1, 0.0, ao_samples=4)
    channels = {k: np.asarray(v, exr_dtype(k.split(".")[1], "half"))
                for k, v in g.exr_channels(shade(g.view_normal, g.coverage, g.ao), "half").items()}
    assert 0.1 < g.coverage.mean() < 0.9
    halves = {k: v for k, v in channels.items() if v.dtype == np.float16}
    fulls = {k: v for k, v in channels.items() if v.dtype == np.float32}
    long = {"ViewLayer." + "L" * 40 + ".V": channels["ViewLayer.Mask.V"]}
    # exr_channels' planes are encoded where they lie, not stacked again
    for dtype, bits in ((np.float16, np.uint16), (np.float32, np.uint32)):
        arrays = [v for v in channels.values() if v.dtype == dtype]
        assert np.shares_memory(_planes(arrays, g.shape, bits)[0], arrays[0])
    for chans in (channels, halves, fulls, long):
        assert file_bytes(tmp_path, chans) == file_bytes(tmp_path, chans, openexr=True)
    # the background's runs shrink the file: RLE at work, not raw rows
    assert len(file_bytes(tmp_path, channels)) < 0.6 * len(file_bytes(tmp_path, channels, codec="none"))


def test_written_file_reads_back_exactly(tmp_path):
    rng = np.random.default_rng(2)
    channels = {"A.B.Z": rng.standard_normal((7, 11)).astype(np.float32),
                "A.B.Y": rng.standard_normal((7, 11)).astype(np.float16)}
    path = str(tmp_path / "f.exr")
    write_exr(path, channels, {"frame": 9})
    back, meta = read_exr(path)
    assert meta == {"frame": 9}
    for k, v in channels.items():
        assert np.array_equal(back[k], v.astype(np.float32))


def test_encoder_refuses_channels_of_different_sizes():
    with pytest.raises(IsoSRError, match="share one non-empty"):
        banded_bytes({"a": np.zeros((2, 3), np.float16), "b": np.zeros((3, 2), np.float16)}, 128)
    with pytest.raises(IsoSRError, match="at least one channel"):
        banded_bytes({}, 128)


def test_a_write_that_fails_half_way_leaves_no_file(tmp_path, monkeypatch):
    """A full disk in the middle of the encoder's bands: the error reaches the caller, and neither the file nor
    its temporary stays (write_exr writes through atomic_write)."""
    import errno

    import isosr_addon.exr as exr

    class FillsUp(io.FileIO):
        def write(self, b):
            if self.tell() > 1000:
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(b)

    monkeypatch.setattr(exr, "open", lambda path, mode: FillsUp(path, "w"), raising=False)
    rng = np.random.default_rng(3)
    channels = {"A.B.Y": rng.standard_normal((300, 40)).astype(np.float16)}
    with pytest.raises(OSError, match="No space"):
        write_exr(str(tmp_path / "f.exr"), channels, META)
    assert os.listdir(tmp_path) == []
