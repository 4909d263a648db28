"""The shipped networks: each card matches its ONNX graph, onnxruntime agrees with PyTorch on real passes, and on
the held-out demo volume the network beats bilinear upscaling."""
import glob
import json
import os

import numpy as np
import pytest

from isosr_addon import sr
from isosr_addon.camera import orbit_path
from isosr_addon.flow import screen_flow
from isosr_addon.gbuffer import centre_depth
from isosr_addon.passes import HR_CHANNELS, LR_CHANNELS, depth_range, network_channels
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume

from conftest import ROOT

# the trained geometry networks (the AO network of --sr ao has its own tests in test_aosr.py; the 8-bit
# quantization of the fast one is checked against it below)
CARDS = sorted(c for c in glob.glob(os.path.join(ROOT, "models", "isosr_*_x4.json"))
               if not c.endswith(("isosr_ao_x4.json", "_int8_x4.json")))
INT8 = os.path.join(ROOT, "models", "isosr_fast_int8_x4.onnx")
DEMO = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")
DEMO_ISO = 135.44


def test_the_fast_models_are_shipped_and_the_quality_one_is_refused_in_one_line(tmp_path, capsys):
    """The quality network was dropped (README, "Models"): `--model quality` says so and what to do."""
    names = {os.path.basename(c) for c in glob.glob(os.path.join(ROOT, "models", "isosr_*_x4.json"))}
    assert {"isosr_fast_x4.json", "isosr_fast_int8_x4.json"} <= names and "isosr_quality_x4.json" not in names
    for c in CARDS:
        assert os.path.exists(c[:-5] + ".onnx")
    from isosr_addon.cli import main

    assert main(["render", DEMO, "--iso", str(DEMO_ISO), "--size", "32x24", "--model", "quality",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no longer shipped" in err and "make train-quality" in err and "\n" not in err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.fixture(scope="module")
def demo_frames():
    """Two consecutive real frames of the demo volume (held out of training): LR passes, flow, and the HR
    reference (4 spp, 128 AO rays) of the second."""
    vol = load_volume(DEMO)
    centre, radius = vol.bounding_sphere()
    cams = orbit_path(centre, radius, 24, 56, 40, elevation=35.0)[:2]   # 56x40 LR: not a multiple of 8
    near, far = depth_range(centre, radius, orbit_path(centre, radius, 24, 56, 40, elevation=35.0))
    lrs = [render_gbuffer(vol, c, DEMO_ISO, ao_samples=128) for c in cams]
    flow = screen_flow(lrs[1].position, lrs[1].coverage, cams[1], cams[0], centre_depth(vol, cams[1]))
    hr_cam = cams[1].crop(0, 0, 56, 40, scale=4)
    hr = render_gbuffer(vol, hr_cam, DEMO_ISO, ssaa=2, ao_samples=128)
    return dict(lr=[network_channels(g, near, far) for g in lrs], lr_ao=[g.ao for g in lrs],
                flow=np.moveaxis(flow, -1, 0), hr=network_channels(hr, near, far, with_ao=True))


@pytest.mark.parametrize("card_path", CARDS, ids=lambda p: os.path.basename(p)[:-5])
def test_card_matches_its_graph(card_path):
    import onnx
    card = json.load(open(card_path))
    model = onnx.load(card_path[:-5] + ".onnx")
    assert model.opset_import[0].version >= 17 and card["opset"] == model.opset_import[0].version
    ins = {i.name: i for i in model.graph.input}
    assert set(ins) == {"lr", "previous"} == set(card["inputs"])
    assert [o.name for o in model.graph.output] == ["hr"] == list(card["outputs"])
    dims = lambda v: [d.dim_value or d.dim_param for d in v.type.tensor_type.shape.dim]
    lr_dims, prev_dims, hr_dims = dims(ins["lr"]), dims(ins["previous"]), dims(model.graph.output[0])
    assert lr_dims[1] == len(card["inputs"]["lr"]["channels"]) == len(LR_CHANNELS)
    assert prev_dims[1] == hr_dims[1] == len(card["outputs"]["hr"]["channels"]) == len(HR_CHANNELS)
    assert all(isinstance(d, str) for d in lr_dims[2:] + hr_dims[2:]), "height and width must be dynamic"
    weights = sum(int(np.prod(t.dims)) for t in model.graph.initializer if len(t.dims) >= 1 and
                  t.name.endswith(("weight", "bias")))
    assert weights == card["parameters"]
    assert card["factor"] == 4 and card["training"]["steps"] > 0 and "validation" in card


def _torch_from_onnx(card, path):
    """The card's architecture in PyTorch with the ONNX file's weights (an independent path to the outputs)."""
    import onnx
    import torch
    from isosr_addon.training import nets
    from isosr_addon.training.graph import training_weights
    arch = {k: card["architecture"][k] for k in ("arch", "ch", "blocks")}
    net = nets.build(arch).eval()
    init = training_weights(onnx.load(path))
    state = {k: torch.from_numpy(init[k].copy()) for k in net.state_dict()}
    net.load_state_dict(state)
    return net, torch


@pytest.mark.train   # torch: Python 3.11 only
@pytest.mark.parametrize("card_path", CARDS, ids=lambda p: os.path.basename(p)[:-5])
def test_onnxruntime_agrees_with_pytorch_on_real_passes(card_path, demo_frames):
    card = json.load(open(card_path))
    net, torch = _torch_from_onnx(card, card_path[:-5] + ".onnx")
    model = sr.SRModel(card_path[:-5] + ".onnx", threads=1)
    f = demo_frames
    prev = np.zeros((6, 160, 224), np.float32)
    for t in range(2):   # the recurrence: frame 1 gets frame 0's output warped
        ort_out = model.run(f["lr"][t], prev)
        with torch.no_grad():
            ref = net(torch.from_numpy(f["lr"][t])[None], torch.from_numpy(prev)[None])[0].numpy()
        assert ort_out.shape == (6, 160, 224)
        assert np.abs(ort_out - ref).max() <= 1e-4
        prev = sr.warp_previous(ort_out, sr.upsample_flow(f["flow"], 4))


def test_the_int8_model_is_the_fast_one_quantized(demo_frames):
    """fast_int8: int8 weights (QuantizeLinear/DequantizeLinear around its convs), the fast card's architecture,
    and on the held-out demo volume through the recurrence its colour within 40 dB PSNR of the float model's
    (its card records what it gives on the validation volumes)."""
    import onnx

    from isosr_addon.metrics import colour, masked_psnr

    card = json.load(open(INT8[:-5] + ".json"))
    fast = json.load(open(os.path.join(ROOT, "models", "isosr_fast_x4.json")))
    assert card["architecture"] == fast["architecture"] and card["quantization"]["format"] == "QDQ"
    graph = onnx.load(INT8).graph
    assert {"QuantizeLinear", "DequantizeLinear"} <= {n.op_type for n in graph.node}
    assert any(t.data_type == onnx.TensorProto.INT8 for t in graph.initializer)
    f = demo_frames
    outs = []
    for path in (INT8, sr.model_path("fast")):
        model = sr.SRModel(path, threads=1)
        out = model.run(f["lr"][0], np.zeros((6, 160, 224), np.float32))
        outs.append(model.run(f["lr"][1], sr.warp_previous(out, sr.upsample_flow(f["flow"], 4))))
    assert np.isfinite(outs[0]).all()
    assert masked_psnr(colour(outs[0]), colour(outs[1]), np.ones((160, 224), bool)) > 40.0


@pytest.mark.parametrize("card_path", CARDS + [INT8[:-5] + ".json"], ids=lambda p: os.path.basename(p)[:-5])
def test_network_beats_bilinear_at_silhouettes_on_the_held_out_demo_volume(card_path, demo_frames):
    """On a whole frame of the held-out demo volume the networks' coverage edges (antialiased from 1-spp input)
    and depth (no blending with the background at silhouettes) beat bilinear upscaling. Normals and AO on whole
    frames are not claimed: see models/README.md for where they are worse."""
    model = sr.SRModel(card_path[:-5] + ".onnx", threads=1)
    f = demo_frames
    out0 = model.run(f["lr"][0], np.zeros((6, 160, 224), np.float32))
    out = model.run(f["lr"][1], sr.warp_previous(out0, sr.upsample_flow(f["flow"], 4)))
    bil = sr.upscale_passes(f["lr"][1], f["lr_ao"][1], 4, "bilinear")
    gt = f["hr"]
    covered = gt[0] > -1
    assert np.isfinite(out).all() and np.abs(out[0]).max() <= 1 and 0 <= out[4:].min() and out[4:].max() <= 1
    assert np.abs(out[0] - gt[0]).mean() < 0.9 * np.abs(bil[0] - gt[0]).mean()         # coverage edges
    assert np.abs(out[4] - gt[4])[covered].mean() < 0.5 * np.abs(bil[4] - gt[4])[covered].mean()   # depth


@pytest.mark.parametrize("name,reach", [("fast", 8)])
def test_receptive_field_in_lr_pixels(name, reach):
    """One LR pixel changed: the HR outputs that move reach at most +-reach LR pixels from it, in rows or columns
    (models/README.md)."""
    from isosr_addon.sr import SRModel

    m = SRModel.shared(name)
    lr = np.zeros((5, 48, 48), np.float32)
    lr[0] = -1.0
    prev = np.zeros((6, 192, 192), np.float32)
    bumped = lr.copy()
    bumped[:, 24, 24] = 1.0
    moved = np.abs(m.run(bumped, prev) - m.run(lr, prev)).max(0) > 1e-6
    rows, cols = np.where(moved.any(1))[0] // 4 - 24, np.where(moved.any(0))[0] // 4 - 24
    assert max(-rows.min(), rows.max(), -cols.min(), cols.max()) == reach
