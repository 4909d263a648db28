"""The bench: Pareto front logic, and a tiny end-to-end run (classical methods and Cycles, no network needed)."""
import json
import os

import numpy as np

from isosr_addon.bench import pareto, raycast_gbuffer, reference_gbuffer, run_bench, write_report
from isosr_addon.camera import orbit_path
from isosr_addon.raycast import render_gbuffer
from isosr_addon.volume import load_volume

from conftest import ROOT


def row(name, secs, psnr, kind="raycast"):
    return {"method": name, "kind": kind, "seconds_per_frame": secs, "metrics": {"colour_psnr": psnr}}


def test_pareto_front_keeps_only_unbeaten_methods():
    rows = [row("ref", 10, 99, "reference"), row("slow good", 5, 40), row("fast bad", 0.1, 20),
            row("dominated", 1.0, 19), row("middle", 0.5, 30), row("tie slower", 0.6, 30)]
    assert pareto(rows) == ["slow good", "fast bad", "middle"]


def test_reference_shares_no_sample_noise_with_the_rows_it_scores():
    # A ray-cast row that shares the reference's AO stratification (same seed, same pixel) shares its noise: its
    # error against the reference reads about half that of the same row with any other seed (measured: 0.45-0.53
    # at 64 rays; vtk_neghip at 1080p read 2.7 dB AO too high). Rows as the benches render them must score as
    # an independent seed does.
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cams = orbit_path(c, r, 3, 128, 96, azimuth_start=30, azimuth_end=40, elevation=25)
    bench_err, other_err = 0.0, 0.0
    for i, cam in enumerate(cams):
        ref = reference_gbuffer(vol, cam, 135.44, i)
        row = raycast_gbuffer(vol, cam, 135.44, i, 64, 2)
        others = [render_gbuffer(vol, cam, 135.44, ao_samples=64, seed=s, edge_ssaa=2) for s in (101, 202, 303)]
        inside = (ref.coverage > 0.99) & (row.coverage > 0.99)
        bench_err += np.mean((row.ao - ref.ao)[inside] ** 2)
        other_err += np.mean([np.mean((o.ao - ref.ao)[inside] ** 2) for o in others])
    assert other_err > 0
    assert 0.75 < bench_err / other_err < 1.33


def test_tiny_bench_end_to_end(tmp_path):
    vol = load_volume(os.path.join(ROOT, "demo_data", "vtk_nut.vdb"))
    c, r = vol.bounding_sphere()
    cams = orbit_path(c, r, 2, 48, 32, azimuth_start=0, azimuth_end=6)
    res = run_bench(vol, 135.44, cams, ao_counts=(4, 16), networks=(), classical=("nearest", "bilinear"),
                    cycles_samples=(1, 2), runs=1, log=lambda m: None)
    names = [r["method"] for r in res["rows"]]
    assert names == ["reference (2x2 spp, AO 16)", "raycast AO 4", "raycast AO 16", "raycast no AO",
                     "raycast AO 4, edge AA", "raycast AO 16, edge AA", "raycast no AO, edge AA", "LR + nearest", "LR + bilinear", "HR + AO bilinear (LR AO 8)",
                     "HR + AO bilateral (8 rays, temporal)", "Cycles 1 spp", "Cycles 2 spp"]
    m = {r["method"]: r["metrics"] for r in res["rows"]}
    assert m[names[0]]["normal_psnr"] >= 100          # the reference against itself
    assert m["LR + bilinear"]["normal_psnr"] > m["LR + nearest"]["normal_psnr"]
    # --sr ao ray-casts the geometry at full size: its normals are the full-size ray-cast's with edge
    # supersampling, exactly, and that is closer to the reference than one sample a pixel
    for name in ("HR + AO bilinear (LR AO 8)", "HR + AO bilateral (8 rays, temporal)"):
        assert m[name]["normal_psnr"] == m["raycast no AO, edge AA"]["normal_psnr"]
    assert m["raycast no AO, edge AA"]["normal_psnr"] > m["raycast no AO"]["normal_psnr"] + 3
    # AO rays never move the surface: every ray-cast row has the no-AO row's geometry, exactly
    for k in (4, 16):
        for tag in ("", ", edge AA"):
            for p in ("normal_psnr", "depth_psnr", "mask_psnr"):
                assert m[f"raycast AO {k}{tag}"][p] == m[f"raycast no AO{tag}"][p]
    # Cycles (a mesh of the isosurface, another renderer) scores like our 1-spp ray-cast against the 2x2-spp
    # reference, within what sampling changes (measured: 1-3 dB apart at this 48x32 size)
    for p in ("mask_psnr", "normal_psnr"):
        assert abs(m["Cycles 2 spp"][p] - m["raycast no AO"][p]) < 4.0, (p, m["Cycles 2 spp"][p])
    assert all(r["seconds_per_frame"] > 0 and np.isfinite(r["speedup_vs_reference"]) for r in res["rows"])
    write_report(res, str(tmp_path))
    assert json.load(open(tmp_path / "bench.json"))["pareto_colour_psnr"]
    assert (tmp_path / "bench.png").stat().st_size > 1000 and "LR + bilinear" in (tmp_path / "bench.md").read_text()


def test_bench_cache_digest_ignores_docstrings_and_comments_but_not_code(tmp_path):
    """bench_ao's reference cache is keyed on the engine's code: a docstring or comment edit keeps the cached
    frames (rebuilding them took most of a 47-minute bench), a changed constant does not."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from bench_ao import code_digest, engine_digest

    code = ('"""Module doc."""\nimport math\n\n\ndef f(x):\n    """Doc of f."""\n'
            '    return math.sqrt(x) * 2.0  # why\n\n\nclass C:\n    """Doc of C."""\n    y = 1\n')
    variants = {"same": code, "docs": code.replace("Doc of f.", "Other words, over\n    two lines.").replace(
        "Module doc.", "New doc.").replace("# why", "# another reason") + "\n# a trailing comment\n",
                "code": code.replace("2.0", "3.0"), "only a doc": code.replace('    y = 1\n', '')}
    paths = {}
    for name, text in variants.items():
        paths[name] = tmp_path / f"{name}.py"
        paths[name].write_text(text)
    digest = {name: code_digest([p]) for name, p in paths.items()}
    assert digest["same"] == digest["docs"]
    assert digest["code"] != digest["same"] and digest["only a doc"] != digest["same"]
    assert len(engine_digest()) == 16


def test_ao_rays_are_stratified_so_their_noise_falls_faster_than_one_over_rays():
    """The AO rays of a pixel are a rotated lattice (kernels.ao_point), so the noise of a frame with N rays falls
    faster than 1 / N: scaling a 64-ray frame's noise by 64 / 1024 overstates a 1024-ray one's (it fell 137x from
    64 to 1024 rays here when measured, not 16x). So ao_floor measures its floor's noise with a second seed."""
    from test_aosr import ball_on_slab, ball_on_slab_camera

    vol = ball_on_slab()
    cam = ball_on_slab_camera(64, 48)
    ao = {(n, s): render_gbuffer(vol, cam, 0.5, ao_samples=n, seed=s).ao for n in (64, 1024) for s in (1, 2)}
    hit = render_gbuffer(vol, cam, 0.5).coverage > 0
    noise = {n: 0.5 * float(np.mean((ao[n, 1] - ao[n, 2])[hit] ** 2)) for n in (64, 1024)}
    assert noise[1024] > 0
    assert noise[64] / noise[1024] > 48, noise


def test_ao_network_rows_are_scored_against_the_filter_on_the_issue_target():
    """bench_ao's against-the-filter table: a network row meets the `--sr ao` target only at >= +1.5 dB AO and
    >= +1 dB colour (frames 17+) at < 1.3x the default filter's time; no network rows, no table."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from bench_ao import DEFAULT_AO, against_filter

    def r(method, secs, ao, colour):
        return {"method": method, "kind": "ao-sr", "seconds_per_frame": secs,
                "metrics_17_on": {"ao_psnr": ao, "colour_psnr": colour}}

    rows = [r(DEFAULT_AO, 0.40, 40.0, 50.0), r("HR + AO network (a)", 0.50, 41.6, 51.1),
            r("HR + AO network (b)", 0.53, 42.0, 52.0), r("HR + AO network (c)", 0.45, 41.4, 52.0)]
    lines = against_filter({"volumes": [{"volume": "v", "rows": rows}]}).splitlines()[2:]
    assert [line.split("|")[-2].strip() for line in lines] == ["yes", "no", "no"]   # (b) 1.325x, (c) +1.4 dB AO
    assert "+1.60 dB" in lines[0] and "1.25x" in lines[0]
    assert against_filter({"volumes": [{"volume": "v", "rows": rows[:1]}]}) == ""


def test_geometry_network_rows_are_checked_against_every_ray_cast_at_most_as_slow():
    """bench_ao's against-the-ray-casts table: a geometry network row meets the network issue's front target only
    when no full-size ray-cast row is both at most as slow and at least as good in colour (frames 17+); rows of
    other kinds never count; no network rows, no table."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from bench_ao import AGAINST_CLASSICAL, against_raycast

    net = next(iter(AGAINST_CLASSICAL))

    def r(method, kind, secs, colour):
        return {"method": method, "kind": kind, "seconds_per_frame": secs, "metrics_17_on": {"colour_psnr": colour}}

    slower = r("raycast AO 16", "raycast", 0.90, 45.0)
    worse = r("raycast no AO", "raycast", 0.20, 35.0)
    other = r("HR + AO bilateral", "ao-sr", 0.10, 50.0)   # faster and better, but not a ray-cast
    ok = {"volume": "a", "rows": [r(net, "geometry-sr", 0.30, 40.0), slower, worse, other]}
    beaten = {"volume": "b", "rows": [r(net, "geometry-sr", 0.30, 40.0), r("raycast AO 8", "raycast", 0.30, 40.0)]}
    lines = against_raycast({"volumes": [ok, beaten]}).splitlines()[2:]
    assert [line.split("|")[-2].strip() for line in lines] == ["yes", "no"]
    assert "| none |" in lines[0] and "raycast AO 8 (0.300 s, 40.00 dB)" in lines[1]
    assert against_raycast({"volumes": [{"volume": "v", "rows": [slower]}]}) == ""


def test_flicker_is_zero_for_exact_motion_and_the_noise_amplitude_for_noise():
    """metrics.flicker: a frame that is the previous one moved by the flow has none (an integer shift, which the
    bilinear warp reproduces exactly); with the flow ignored it is the mean |difference|; noise of +-a on the
    moved frame reads a."""
    from isosr_addon.metrics import flicker

    y, x = np.mgrid[0:40, 0:60].astype(np.float32)
    prev = 0.5 + 0.4 * np.sin(0.3 * x) * np.cos(0.2 * y)
    cur = np.roll(prev, (1, -2), axis=(0, 1))   # cur[r, c] = prev[r - 1, c + 2]
    flow = np.zeros((40, 60, 2), np.float32)
    flow[..., 0], flow[..., 1] = 2.0, 1.0       # towards the previous frame: x right, y up (flow.py)
    valid = np.zeros((40, 60), bool)
    valid[5:-5, 5:-5] = True                    # away from the roll's wrap-around
    assert flicker(cur, prev, flow, valid) < 1e-6
    moved = float(np.abs(cur - prev)[valid].mean())
    assert moved > 0.05 and abs(flicker(cur, prev, np.zeros_like(flow), valid) - moved) < 1e-6
    noise = np.where(np.random.default_rng(0).random(cur.shape) < 0.5, -0.03, 0.03).astype(np.float32)
    assert abs(flicker(cur + noise, prev, flow, valid) - 0.03) < 1e-6
    assert flicker(cur, prev, flow, np.zeros_like(valid)) == 0.0


def test_flicker_mapping_follows_the_surface_between_frames(sphere):
    """bench_ao.flicker_mapping: frame t-1's own ray-cast positions, warped to t by the mapping, are frame t's at
    the valid pixels (to 1% of the sphere's radius at 99% of them), and on a sphere turning 2 degrees the valid
    pixels are nearly all of the fully covered ones, but none off them."""
    import sys

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    from bench_ao import flicker_mapping
    from isosr_addon.flow import warp

    from conftest import SPHERE_C, SPHERE_R

    cams = orbit_path(np.array(SPHERE_C), SPHERE_R, 2, 96, 64, azimuth_start=0, azimuth_end=2)
    flow, valid = flicker_mapping(sphere, 0.0, cams[1], cams[0], 1)
    gp, g = (raycast_gbuffer(sphere, c, 0.0, k) for k, c in enumerate(cams))   # frames t-1, t
    full = g.coverage >= 1.0
    assert not (valid & ~full).any() and valid.sum() > 0.9 * full.sum()
    err = np.linalg.norm(warp(gp.position, flow) - g.position, axis=-1)[valid]
    still = np.linalg.norm(gp.position - g.position, axis=-1)[valid]   # no motion: far off
    # (bilinear interpolation of the positions errs most where the surface is seen at grazing angles)
    assert np.percentile(err, 99) < 0.01 * SPHERE_R and np.median(err) < 0.02 * np.median(still), \
        (np.percentile(err, 99), np.median(err), np.median(still))
