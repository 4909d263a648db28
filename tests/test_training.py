"""Training side: the dataset generator, and the torch twins of the pipeline's numpy functions."""
from dataclasses import replace

import numpy as np
import pytest

from isosr_addon.training.dataset import DatasetConfig, _covered_window, render_sequence

# The training side runs on Python 3.11 only (the local torch build): every test here is `train`, and make test's
# Python 3.13 run (-m "not train") does not import this module (conftest.pytest_ignore_collect looks for the line
# below). Elsewhere a missing torch is an error, not a skip.
pytestmark = pytest.mark.train
import torch  # noqa: E402
from isosr_addon import shading, sr  # noqa: E402
from isosr_addon.training import nets  # noqa: E402
from isosr_addon.training.train import TrainConfig, sequence_loss  # noqa: E402

SMALL = DatasetConfig(frames=3, crop=8, full=32, ao_samples=8, val_ao_samples=8, ssaa=2)


@pytest.fixture(scope="module")
def sequence(sphere):
    return render_sequence(sphere, SMALL, np.random.default_rng(5), validation=True)


def test_sequence_shapes_encodings_and_coverage(sequence):
    s = sequence
    assert s["lr"].shape == (3, 5, 8, 8) and s["hr"].shape == (3, 6, 32, 32) and s["flow"].shape == (3, 2, 8, 8)
    assert np.all(s["flow"][0] == 0) and np.abs(s["flow"][1:]).max() > 0
    assert (0.5 * s["hr"][0, 0].astype(np.float32) + 0.5).mean() >= SMALL.min_coverage - 0.1
    for x in (s["lr"], s["hr"].astype(np.float32)):
        assert np.isfinite(x).all() and x[:, 0].min() >= -1 and x[:, 0].max() <= 1 and x[:, 4].min() >= 0
    near, far = s["depth_range"]
    assert 0 < near < far
    # LR pixels fully covered at 1 spp are covered in the HR block they span (same surface, 4x finer)
    hr_cov = (0.5 * s["hr"][0, 0].astype(np.float32) + 0.5).reshape(8, 4, 8, 4).mean((1, 3))
    lr_hit = s["lr"][0, 0] > 0
    assert hr_cov[lr_hit].mean() > 0.9


def test_sequences_are_deterministic_for_a_seed(sphere, sequence):
    again = render_sequence(sphere, SMALL, np.random.default_rng(5), validation=True)
    for k in ("lr", "hr", "flow", "lr_ao"):
        np.testing.assert_array_equal(again[k], sequence[k])
    other = render_sequence(sphere, SMALL, np.random.default_rng(6), validation=True)
    assert not np.array_equal(other["lr"], sequence["lr"])


def test_covered_window_respects_the_threshold():
    cov = np.zeros((20, 20), np.float32)
    cov[10:, 12:] = 1.0
    x0, y0 = _covered_window(cov, 8, 0.5, np.random.default_rng(0))
    assert cov[y0:y0 + 8, x0:x0 + 8].mean() >= 0.5
    assert _covered_window(np.zeros((20, 20)), 8, 0.5, np.random.default_rng(0)) is None


def test_torch_twins_match_the_numpy_pipeline():
    rng = np.random.default_rng(2)
    x = rng.random((3, 6, 7)).astype(np.float32)
    for m in sr.UPSCALE_METHODS:
        kw = {} if m == "nearest" else {"align_corners": False}
        ref = torch.nn.functional.interpolate(torch.from_numpy(x)[None], scale_factor=4, mode=m, **kw)[0].numpy()
        np.testing.assert_allclose(sr.upscale(x, 4, m), ref, atol=1e-5)
    hr = np.concatenate([rng.uniform(-1, 1, (1, 24, 28)), rng.normal(size=(3, 24, 28)),
                         rng.random((2, 24, 28))]).astype(np.float32)
    flow = (rng.normal(size=(2, 6, 7)) * 2).astype(np.float32)
    a = sr.warp_previous(hr, sr.upsample_flow(flow, 4))
    b = nets.warp_previous(torch.from_numpy(hr)[None], nets.upsample_flow(torch.from_numpy(flow)[None]))[0]
    np.testing.assert_allclose(a, b.numpy(), atol=1e-5)
    fin = sr.finalize(hr)
    np.testing.assert_allclose(nets.finalize(torch.from_numpy(hr)[None])[0].numpy(), fin, atol=1e-6)
    grey = shading.shade(np.moveaxis(fin[1:4], 0, -1), 0.5 * fin[0] + 0.5, fin[5], color=(1, 1, 1))[..., 0]
    np.testing.assert_allclose(nets.shade(torch.from_numpy(fin)[None])[0, 0].numpy(), grey, atol=1e-6)


class Oracle(torch.nn.Module):
    """Returns the ground truth of the frame it is called on (what a perfect network would do)."""

    def __init__(self, hr):
        super().__init__()
        self.hr, self.t = hr, 0

    def forward(self, lr, previous):
        out = self.hr[self.t]
        self.t += 1
        return out


def test_spatial_losses_vanish_for_a_perfect_prediction(sequence):
    lr = torch.from_numpy(sequence["lr"])[:, None]
    hr = torch.from_numpy(sequence["hr"].astype(np.float32))[:, None]
    flow = torch.from_numpy(sequence["flow"])[:, None]
    cfg = TrainConfig(border=2)
    _, terms = sequence_loss(Oracle(hr), lr, hr, flow, cfg)
    assert terms["mask"] == terms["normal"] == terms["depth"] == terms["ao"] == 0.0
    _, bil = sequence_loss(lambda l, p: nets.finalize(torch.cat([nets.upsample(l), torch.ones_like(
        nets.upsample(l[:, :1]))], 1)), lr, hr, flow, cfg)
    assert min(bil["normal"], bil["mask"]) > 1e-4


def test_stored_flow_aligns_consecutive_ground_truth_frames():
    from conftest import block_volume
    from isosr_addon.metrics import colour
    from isosr_addon.flow import warp
    vol = block_volume((40, 40, 40), [((5, 5, 5), (35, 35, 12)), ((12, 8, 12), (20, 30, 30)),
                                      ((25, 20, 12), (33, 27, 22))])
    cfg = replace(SMALL, crop=12, full=48, frames=4)
    s = render_sequence(vol, cfg, np.random.default_rng(3), validation=False)
    hr = s["hr"].astype(np.float32)
    for t in range(1, 4):
        c0, c1 = colour(hr[t - 1]), colour(hr[t])
        fl = np.moveaxis(sr.upsample_flow(s["flow"][t], 4), 0, -1)
        inner = (slice(8, -8), slice(8, -8))
        warped = np.mean((c1 - warp(c0, fl))[inner] ** 2)
        assert warped < 0.5 * np.mean((c1 - c0)[inner] ** 2)


def test_networks_run_at_sizes_not_divisible_by_anything_and_finalize():
    for arch in nets.ARCHS:
        net = nets.build({"arch": arch}).eval()
        with torch.no_grad():
            out = net(torch.randn(2, 5, 7, 5), torch.zeros(2, 6, 28, 20))
        assert out.shape == (2, 6, 28, 20)
        assert out[:, 0].abs().max() <= 1 and out[:, 4:].min() >= 0 and out[:, 4:].max() <= 1
        np.testing.assert_allclose(out[:, 1:4].norm(dim=1).numpy(), 1.0, atol=1e-4)


def test_dataset_generation_training_and_resume_end_to_end(tmp_path, sphere_path):
    """The one-command path on a tiny manifest: shards are written once (cached on a rerun), training
    checkpoints, a rerun resumes instead of starting over, and a fresh run replays the same batches."""
    import json
    import shutil

    from isosr_addon.training.dataset import generate, load_split
    from isosr_addon.training.train import train

    vols = tmp_path / "volumes"
    vols.mkdir()
    shutil.copy(sphere_path, vols / "ball.vdb")
    shutil.copy(sphere_path, vols / "vtk_nut.vdb")        # a validation name
    (vols / "manifest.json").write_text(json.dumps([
        {"name": "ball", "file": "ball.vdb", "sha256": "x"}, {"name": "vtk_nut", "file": "vtk_nut.vdb"}]))
    cfg = replace(SMALL, train_sequences=3, val_sequences=1)
    logs = []
    generate(str(vols), str(tmp_path / "cache"), cfg, log=logs.append)
    generate(str(vols), str(tmp_path / "cache"), cfg, log=logs.append)
    assert logs == ["train ball: 3 sequences in " + logs[0].split(" in ")[1], "val vtk_nut: 1 sequences in "
                    + logs[1].split(" in ")[1], "train ball: cached", "val vtk_nut: cached"]
    data, metas = load_split(str(tmp_path / "cache"), "train")
    assert data["lr"].shape == (3, 3, 5, 8, 8) and metas[0]["volume"] == "ball"

    tc = TrainConfig(arch="fast", steps=4, batch=2, frames=3, checkpoint_every=2, border=4)
    run = str(tmp_path / "run")
    first = train(tc, str(tmp_path / "cache"), run, threads=1, log=lambda m: None)
    assert first["step"] == 4 and len(first["history"]) == 4
    msgs = []
    again = train(tc, str(tmp_path / "cache"), run, threads=1, log=msgs.append)
    assert any("resumed fast at step 4" in m for m in msgs) and again["history"] == first["history"]
    fresh = train(tc, str(tmp_path / "cache"), str(tmp_path / "run2"), threads=1, log=lambda m: None)
    assert [h["loss"] for h in fresh["history"]] == [h["loss"] for h in first["history"]]


def test_ao_network_mirror_and_zero_start():
    """The AO network's training mirror of folded features equals the features of the mirrored image, and an
    untrained network (zero-initialised output) returns the bilateral result exactly."""
    from isosr_addon import aosr
    from isosr_addon.passes import GBuffer
    from isosr_addon.pipeline import SRRenderer, SRSettings
    from isosr_addon.training import aonet

    from test_aosr import corner_scene

    vol, cam = corner_scene()
    cam = cam.with_size(64, 48)
    rend = SRRenderer(vol, 0.5, [cam], SRSettings(sr="ao"))
    g = rend.render(0, vector=False).gbuffer
    count = rend._ao._prev.count
    flip = np.array([-1, 1, 1], np.float32)
    m = GBuffer(coverage=g.coverage[:, ::-1], position=g.position[:, ::-1], normal=g.normal[:, ::-1],
                view_normal=g.view_normal[:, ::-1] * flip, depth=g.depth[:, ::-1])
    f = aosr.net_features(g, cam, g.ao, count, 4)
    fm = aosr.net_features(m, cam, g.ao[:, ::-1], count[:, ::-1], 4)
    np.testing.assert_allclose(aonet.mirror_x(torch.from_numpy(f[None])).numpy()[0], fm, atol=1e-6)
    res = aonet.build_net()(torch.from_numpy(f[None])).detach().numpy()[0]
    assert res.shape == (16, 12, 16)
    np.testing.assert_array_equal(aosr.apply_residual(g.ao, res, g.coverage, 4),
                                  np.where(g.coverage > 0, np.clip(g.ao, 0, 1), 1.0))


def test_ao_kpn_weighs_the_samples_of_its_neighbours_on_the_surface(tmp_path):
    """kpn's output is a softmax-weighted mean of its HR neighbours' samples and the bilateral AO: with the logits
    of one tap made overwhelming it returns that neighbour's sample (as a residual over the bilateral), a
    neighbour off the surface weighs nothing however large its logit, and its ONNX export matches torch."""
    import onnxruntime as ort

    from isosr_addon import aosr
    from isosr_addon.training import aonet

    rng = np.random.default_rng(1)
    f2, h, w = 16, 4, 8   # LR size: multiples of 4 (the U-Net halves it twice)
    hr = {name: rng.uniform(0.1, 0.9, (1, 1, 4 * h, 4 * w)).astype(np.float32) for name in aosr.NET_PLANES}
    hr["coverage"][:] = 1.0
    hr["coverage"][..., :, 7] = 0.0   # one column off the surface
    x = torch.cat([torch.nn.functional.pixel_unshuffle(torch.from_numpy(hr[n]), 4) for n in aosr.NET_PLANES], 1)
    net = aonet.build_net("kpn").eval()
    taps = aonet.KPN_TAPS ** 2
    right = taps // 2 + 1   # the tap one pixel to the right (row-major over the 3x3 neighbourhood)
    with torch.no_grad():
        net.weights.bias.zero_()
        net.weights.bias[right * f2:(right + 1) * f2] = 50.0
        res = torch.nn.functional.pixel_shuffle(net(x), 4)[0, 0].numpy()
    samples, bil = hr["ao_samples"][0, 0], hr["ao_bilateral"][0, 0]
    cols = [c for c in range(4 * w - 1) if c not in (6, 7)]   # their right neighbour is on the surface
    np.testing.assert_allclose(res[:, cols], samples[:, [c + 1 for c in cols]] - bil[:, cols], atol=1e-5)
    # column 6: the three right-hand taps are off the surface; the six others and the bilateral share the weight
    taps_on = [samples[1 + dy:4 * h - 1 + dy, 6 + dx] for dy in (-1, 0, 1) for dx in (-1, 0)]
    mean = np.sum([t - bil[1:-1, 6] for t in taps_on], 0) / 7
    np.testing.assert_allclose(res[1:-1, 6], mean, atol=1e-5)

    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = str(tmp_path / "kpn.onnx")
    aonet.export_graph(net, path)
    got = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(["residual"], {"features": x.numpy()})[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, net(x).numpy(), atol=1e-5)


@pytest.mark.parametrize("arch", ["fast", "quality"])
def test_folded_space_to_depth_graph_equals_torch(tmp_path, arch):
    """The export's graph pass (SpaceToDepth instead of pixel_unshuffle's transpose, conv inputs permuted) keeps
    the network's function: onnxruntime on the folded graph equals torch, with random (not trained) weights so a
    wrong permutation shows; and the transpose is gone."""
    import onnx

    from isosr_addon.training.export import export_onnx, parity
    from isosr_addon.training.graph import fold_file

    torch.manual_seed(3)
    net = nets.build({"arch": arch}).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    path = str(tmp_path / "net.onnx")
    export_onnx(net, path)
    assert "Transpose" in {n.op_type for n in onnx.load(path).graph.node}
    fold_file(path, path)
    ops = {n.op_type for n in onnx.load(path).graph.node}
    assert "SpaceToDepth" in ops and "Transpose" not in ops
    rng = np.random.default_rng(0)
    lr = rng.uniform(-1, 1, (2, 5, 9, 14)).astype(np.float32)
    prev = rng.uniform(-1, 1, (2, 6, 36, 56)).astype(np.float32)
    assert parity(net, path, lr, prev) < 1e-4


def test_ao_network_dataset_training_and_resume(tmp_path):
    """The AO network's one-command path on a tiny manifest: a shard is written once (cached on a rerun, the config
    a tuple that survives JSON), training checkpoints and resumes; an untrained network's loss terms equal the
    bilateral filter's, computed here in numpy from the stored ground truth."""
    import json

    from isosr_addon import aosr
    from isosr_addon.training import aonet
    from isosr_addon.volume import save_vdb

    vols = tmp_path / "volumes"
    vols.mkdir()
    v = np.zeros((40, 40, 30), np.float32)   # a block on a slab, blurred: a concave contact for AO to darken
    v[2:38, 2:38, 2:8] = v[14:26, 14:26, 8:20] = 1.0
    for axis in range(3):
        for _ in range(2):
            v = (np.roll(v, 1, axis) + v + np.roll(v, -1, axis)) / 3
    save_vdb(str(vols / "corner.vdb"), v)
    (vols / "manifest.json").write_text(json.dumps([{"name": "corner", "file": "corner.vdb"}]))
    cfg = aonet.AODataConfig(sequences_per_volume=2, frames=4, sample_frames=(1, 3), window=32, virtual=64,
                             gt_rays=8, min_coverage=0.2, still_fraction=0.0)
    logs = []
    paths = aonet.make_dataset(cfg, str(vols), str(tmp_path / "data"), log=logs.append)
    stamp = (tmp_path / "data" / "corner.npz").stat().st_mtime_ns
    assert aonet.make_dataset(cfg, str(vols), str(tmp_path / "data"), log=logs.append) == paths
    assert (tmp_path / "data" / "corner.npz").stat().st_mtime_ns == stamp and len(logs) == 1
    data = aonet.load_data(paths)
    assert data["features"].shape == (4, aonet.CHANNELS, 8, 8) and data["gt"].shape == (4, 32, 32)

    x = [torch.from_numpy(data[k].astype(np.float32)) for k in ("features", "gt", "coverage", "normal_z")]
    t = aonet.loss_terms(aonet.build_net(), *x)
    hit = data["coverage"] > 0
    bil = np.stack([aosr.depth_to_space(f[5 * 16:6 * 16].astype(np.float32), 4)[0] for f in data["features"]])
    err = (np.clip(bil, 0, 1) - data["gt"].astype(np.float32))[hit]
    assert t["ao_l1"].item() == pytest.approx(np.abs(err).mean(), rel=1e-4) and t["ao_l1"].item() > 0
    assert t["ao_rmse"].item() == pytest.approx(np.sqrt((err ** 2).mean()), rel=1e-4)
    assert t["ao_rmse"].item() == pytest.approx(t["bilateral_ao_rmse"].item(), rel=1e-5)

    tc = aonet.AOTrainConfig(steps=4, batch=2, checkpoint_every=2)
    ckpt = aonet.train(tc, paths, str(tmp_path / "run"), threads=1, log=lambda m: None)
    first = json.loads(torch.load(ckpt, weights_only=True)["history"])
    assert [h["step"] for h in first] == [2, 4] and all(np.isfinite(h["val_ao_rmse"]) for h in first)
    msgs = []
    aonet.train(tc, paths, str(tmp_path / "run"), threads=1, log=msgs.append)
    assert msgs == ["resumed at step 4"]

    # validation holds out whole sequences (2 sample frames each here), never a frame of a trained one
    val, trained = aonet.held_out_split(40, paths, replace(tc, held_out=0.25), np.random.default_rng(0))
    assert len(val) == 10 and len(trained) == 30 and not set(val) & set(trained)
    assert set(val // 2) & set(trained // 2) == set()
    # the export (into a folder it makes) scores the network against the filter on both sides of that split
    onnx_path = aonet.export(ckpt, str(tmp_path / "models"), paths, log=lambda m: None)
    card = json.load(open(onnx_path[:-len(".onnx")] + ".json"))
    assert card["arch"] == "unet" and card["data_config"]["ao_rays"] == cfg.ao_rays
    assert set(card["ao_psnr_gain_db"]) == set(card["scores"]) == {"held_out", "training"}
    for split, gain in card["ao_psnr_gain_db"].items():   # none where the filter has no error to remove
        assert (gain is None) == (card["scores"][split]["bilateral_ao_rmse"] == 0)
        assert gain is None or np.isfinite(gain)
