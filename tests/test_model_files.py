"""Model files that are not what they claim: a broken card, another network's graph, non-finite outputs.
Builds small ONNX graphs with the onnx package (the training extra, part of make test)."""
import os
import shutil

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from isosr_addon.camera import orbit_path
from isosr_addon.errors import IsoSRError
from isosr_addon.pipeline import SRRenderer, SRSettings
from isosr_addon.sr import SRModel, model_path
from isosr_addon.volume import load_volume

from conftest import ROOT

NUT = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")


def graph_model(path, nodes, inputs, output="hr"):
    ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["n", c, "h", "w"]) for n, c in inputs]
    out = helper.make_tensor_value_info(output, TensorProto.FLOAT, None)
    m = helper.make_model(helper.make_graph(nodes, "g", ins, [out]), opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return str(path)


def test_a_card_that_is_not_json_is_a_clear_error(tmp_path):
    onnx_path = tmp_path / "net.onnx"
    shutil.copy(model_path("fast"), onnx_path)
    (tmp_path / "net.json").write_text("{ not json")
    with pytest.raises(IsoSRError, match="model card .*net.json is not valid JSON"):
        SRModel(str(onnx_path))


def test_another_graph_is_refused_with_what_it_takes(tmp_path):
    path = graph_model(tmp_path / "other.onnx", [helper.make_node("Identity", ["x"], ["y"])], [("x", 3)], "y")
    with pytest.raises(IsoSRError, match=r"not an IsoSR super-resolution network \(it takes x"):
        SRModel(path)


def test_a_non_finite_output_never_enters_the_recurrence(tmp_path):
    # hr = log(previous + 1): finite from an empty history, -inf where the warped mask is -1 (from outside)
    one = helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])
    path = graph_model(tmp_path / "log.onnx", [helper.make_node("Add", ["previous", "one"], ["p1"]),
                                               helper.make_node("Log", ["p1"], ["hr"]),
                                               helper.make_node("Identity", ["lr"], ["unused"])],
                       [("lr", 5), ("previous", 6)])
    m = onnx.load(path)
    m.graph.initializer.append(one)
    onnx.save(m, path)
    vol = load_volume(NUT)
    cams = orbit_path(*vol.bounding_sphere(), 3, 32, 24, azimuth_start=0, azimuth_end=10)
    rend = SRRenderer(vol, 135.44, cams, SRSettings(model=path, upscale=None))
    frames = [rend.render(i) for i in range(3)]
    assert "nonfinite_rerun" not in frames[0].timings and not frames[1].cut
    assert all("nonfinite_rerun" in f.timings for f in frames[1:])
    assert np.isfinite(rend._state[1]).all() and all(np.isfinite(f.combined).all() for f in frames)
    # a network that is non-finite even from zeros stops the render with a clear message
    path = graph_model(tmp_path / "log0.onnx", [helper.make_node("Log", ["previous"], ["hr"]),
                                                helper.make_node("Identity", ["lr"], ["unused"])],
                       [("lr", 5), ("previous", 6)])
    with pytest.raises(IsoSRError, match="non-finite values on frame 0 even from an empty history"):
        SRRenderer(vol, 135.44, cams, SRSettings(model=path, upscale=None)).render(0)
