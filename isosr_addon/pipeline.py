"""The super-resolution render pipeline: LR passes -> flow -> warp of the previous output -> network (or a
classical upscaler) -> HR passes -> shading. Pure numpy + onnxruntime; Blender and the CLI call `SRRenderer`.

Per frame i of a camera path (HR cameras, W x H):
- LR camera: the HR frame padded on the right/bottom to a multiple of the factor, seen `factor` times coarser
  (`Camera.crop`), so LR pixel (r, c) covers exactly HR pixels [f r, f r + f) x [f c, f c + f); outputs are cropped
  back to W x H.
- previous output: the last frame's HR output warped by this frame's bilinearly upsampled LR flow
  (sr.warp_previous); zeros on the first frame, after a camera cut (`is_cut`) and with temporal off.
- frames requested out of order (or a render that starts mid-path) first re-render up to `warmup` frames before
  the requested one, so a chunk of a distributed render continues the recurrence like a render from the start.
- frames whose LR side exceeds `tile` run in overlapping tiles (the overlap covers the network's receptive
  field, so tiled and untiled outputs agree to float rounding).
- geometry: the jittered ray-cast below (one exact HR pixel per block a frame) kept over frames and resolved into
  the network's output where its samples land (`network_geometry` "accumulated", the default, resolve.py); the
  recurrence feeds back the network's own output.
- AO: cast at one jittered HR pixel per block, kept over frames and joint-bilateral filtered on the network's
  geometry (`network_ao` "accumulated", the default, `Accumulation`); or ray-cast with the LR passes and
  upsampled on the HR coverage ("rays", as the classical upscalers do); or the network's own output
  ("inferred"). Either way the network's AO output is what its recurrence feeds back.

A mode is a strategy: `sr="geometry"` (the above: LR passes super-resolved) or `sr="ao"` (`AOStrategy`: the
geometry ray-cast at full size, only the AO sampled sparsely and upscaled, aosr.py); both share the warm-up,
the Vector pass and the shading of `SRRenderer.render`.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import NamedTuple
from dataclasses import dataclass, field

import numpy as np

from . import aosr
from .ao import default_radius
from .camera import Camera
from .errors import IsoSRError
from .flow import flow_targets, screen_flow, vector_pass
from .gbuffer import centre_depth
from .passes import (HR_BACKGROUND, GBuffer, covered_box, coverage_from_mask, denormalize_depth, depth_range,
                     network_channels)
from .raycast import DEFAULT_STEP, check_edge_ssaa, recast_edges, render_gbuffer
from .resolve import GeometryHistory, ResolveSettings, resolve_geometry
from .shading import Shading
from .scene import Scene, Surface, as_scene
from .sr import UPSCALE_METHODS, SRModel, upscale_passes, upscale_surface_attributes, warp_previous_lr
from .volume import Volume


@dataclass(frozen=True)
class SRSettings:
    """What a render computes. model: 'fast', 'fast_int8' or an .onnx path; upscale: a classical method instead."""

    factor: int = 4
    sr: str = "geometry"       # what is super-resolved: "geometry" (all passes) or "ao" (AO only, aosr.py)
    model: str = "fast"
    upscale: str | None = None
    ao: bool = True
    temporal: bool = True
    warmup: int = 4
    max_gap: int = 1           # continue the recurrence from a frame up to this many frames back (frame steps)
    restart_every: int = 0     # >0: the recurrence restarts from zeros at path indices 0, R, 2R, ... in every
                               # render, so chunks that start there equal a sequential render exactly
    tile: int = 384            # largest LR tile side before the network runs in tiles
    tile_overlap: int = 32     # LR pixels of context on each side of a tile
    step: float = DEFAULT_STEP
    lr_ao_samples: int = 64    # classical upscalers: AO rendered at LR with this many rays
    # a geometry network's AO: "accumulated" (Accumulation): ao_rays rays at one jittered HR pixel per block
    # each frame, kept over frames and joint-bilateral filtered on the network's geometry (against "rays" on the
    # held-out volumes at 640x360: AO +2.3..+5.4 dB, colour +0.0..+0.2 dB, less flicker, 1.2-1.4x the time;
    # bench/geometry_ao_640.json); "rays": the same rays at every LR pixel centre, upsampled bilinearly on the
    # network's coverage (aosr.bilinear_ao), as the classical upscalers get theirs (+5.0..+6.6 dB colour over
    # "inferred" on three of the four at 1080p: bench/geometry_ao_1080.json); "inferred" from the geometry by the
    # network (the paper's mode: faster, and on none of those volumes' time-vs-colour fronts)
    network_ao: str = "accumulated"
    # a classical upscaler's AO: lr_ao_samples rays at the LR pixels, interpolated with the other passes; or
    # "accumulated" as a network's (ao_rays rays; the bench's baseline at equal rays, and --upscale-accumulated)
    classical_ao: str = "interpolated"
    # a geometry network's geometry: "accumulated" (Accumulation): the same jittered ray-cast's hits, kept over
    # frames, resolved into the network's geometry where they land (resolve.py), its edges cast again (edge_ssaa;
    # against "network" on the held-out volumes at 1080p: colour +11.7..+20.2 dB, normals +14.2..+22.9 dB, flicker
    # 1.01-1.03x the reference's against 1.11-1.74x, at 1.49-1.61x the time; bench/geometry_resolve_1080.json);
    # "network": its output as it is
    network_geometry: str = "accumulated"
    classical_geometry: str = "interpolated"   # "accumulated": as a network's (CLI --upscale-accumulated: both)
    resolve: ResolveSettings = field(default_factory=ResolveSettings)
    cut_outside: float = 0.5   # camera cut: the camera turns > 30 degrees or moves > 0.3 x its distance, or
    cut_coverage: float = 0.3  # this fraction of pixels moves out of the frame, or coverage changes this much
    threads: int | None = None
    source: str = "raycast"    # LR passes from the ray-caster, or "cycles" (Volume to Mesh, needs bpy)
    cycles_samples: int = 4
    shading: Shading = field(default_factory=Shading)
    # sr="ao": HR geometry with ssaa x ssaa samples; AO upscaled by ao_upscale from one sample per block per
    # sub-frame (ao_rays rays each), `accumulate` jittered sub-frames per frame (a geometry network's
    # Accumulation too: that many jittered ray-casts a frame, the network run once)
    ao_upscale: str = "bilateral"
    ao_model: str = "ao"       # ao_upscale "network": a shipped AO model's name or an .onnx path
    ao_rays: int = 16          # 8 instead: -0.99 dB AO, -0.12 dB colour for 0.93x the time on training volumes
                               # (bench/aosr_tuning_1080.json)
    ssaa: int = 1
    # > ssaa: the pixels at silhouettes, depth steps and creases cast again with edge_ssaa x edge_ssaa samples
    # (raycast.edge_map): at sr="ao" in its full-size ray-cast (against 0 on the training volumes: colour +10.55 dB,
    # AO +0.89 dB for 1.34x the time; bench/aosr_tuning_1080_edge.json); at sr="geometry" with accumulated
    # geometry, those of the resolved geometry after the resolve (raycast.recast_edges; Accumulation)
    edge_ssaa: int = 2
    accumulate: int = 1
    ao_filter: aosr.FilterSettings = field(default_factory=aosr.FilterSettings)

    @property
    def geometry_network(self) -> bool:
        """A geometry network upscales the LR passes (sr "geometry" with no classical upscaler named)."""
        return self.sr == "geometry" and self.upscale is None

    @property
    def runs_network(self) -> bool:
        """A render with these settings runs onnxruntime: the geometry network or the AO network."""
        return self.geometry_network or (self.sr == "ao" and self.ao_upscale == "network")


SR_MODES = ("geometry", "ao")
NETWORK_AO = ("inferred", "rays", "accumulated")
CLASSICAL_AO = ("interpolated", "accumulated")
NETWORK_GEOMETRY = ("network", "accumulated")
CLASSICAL_GEOMETRY = ("interpolated", "accumulated")


@dataclass
class Frame:
    """One rendered frame: HR passes (passes.py conventions), the shaded Combined, timings in seconds."""

    gbuffer: GBuffer
    combined: np.ndarray
    timings: dict
    cut: bool = False


def lr_camera(camera: Camera, factor: int) -> Camera:
    """The LR camera of an HR camera: its frame padded to a multiple of `factor`, `factor` times coarser."""
    wp, hp = math.ceil(camera.width / factor) * factor, math.ceil(camera.height / factor) * factor
    return camera.crop(0, 0, wp, hp, scale=1.0 / factor)


def jittered_lr_camera(camera: Camera, factor: int, phase: int) -> tuple[Camera, int, int]:
    """The LR camera shifted so that LR pixel (r, c)'s centre is the centre of HR pixel (f r + dy, f c + dx), the
    block's pixel of jitter phase `phase` (aosr.jitter_order, as sr="ao" samples): that camera and (dy, dx)."""
    dy, dx = divmod(int(aosr.jitter_order(factor)[phase % (factor * factor)]), factor)
    lr = lr_camera(camera, factor)
    half = 0.5 - 0.5 * factor   # the HR offset of LR pixel 0's centre, (f - 1) / 2 + 0.5, taken back to 0.5
    return camera.crop(dx + half, dy + half, lr.width * factor, lr.height * factor, scale=1.0 / factor), dy, dx


def camera_jump(cam: Camera, prev: Camera, centre, max_degrees: float = 30.0, max_move: float = 0.3) -> bool:
    """The camera turned by more than max_degrees or moved by more than max_move x its distance to `centre`."""
    r = cam.rotation.T @ prev.rotation
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))))
    dist = max(float(np.linalg.norm(cam.position - np.asarray(centre))), 1e-30)
    return angle > max_degrees or float(np.linalg.norm(cam.position - prev.position)) > max_move * dist


REGION_MARGIN = 8   # LR pixels of motion per frame that the network's region allows for


def network_region(coverage: np.ndarray, reach: int, align: int = 8) \
        -> tuple[tuple[int, int], tuple[int, int]] | None:
    """LR [start, stop) rows and columns a network of receptive field `reach` (radius, LR pixels) runs on: the
    covered pixels' (h, w) box grown by 2 reach + REGION_MARGIN, at most `reach` past the frame's edges (the
    pipeline fills those by edge replication); the outputs kept are the region shrunk by `reach`, so none sees
    the network's zero padding, and the surface's own outputs see only history that the region's outputs made
    (as on the whole frame, to float rounding). Its size a multiple of `align` where that fits; None for an
    empty frame (no network runs)."""
    margin = 2 * reach + REGION_MARGIN
    rows, cols = np.nonzero(np.any(coverage > 0, 1))[0], np.nonzero(np.any(coverage > 0, 0))[0]
    if not rows.size:
        return None

    def span(lo, hi, n):
        a, b = max(lo - margin, -reach), min(hi + 1 + margin, n + reach)
        grow = -(b - a) % align   # the size up to the grid: at the end, the rest at the start
        end = min(b + grow, n + reach)
        return max(a - (grow - (end - b)), -reach), end
    return span(rows[0], rows[-1], coverage.shape[0]), span(cols[0], cols[-1], coverage.shape[1])


def is_cut(flow: np.ndarray, coverage: np.ndarray, prev_coverage: np.ndarray, outside: float,
           coverage_jump: float) -> bool:
    """A cut seen in the images: most pixels' flow leaves the previous frame, or coverage jumps."""
    inside = flow_targets(np.moveaxis(flow, 0, -1), *coverage.shape)[2]
    return bool(1.0 - inside.mean() > outside or
                abs(float(coverage.mean()) - float(prev_coverage.mean())) > coverage_jump)


class SRRenderer:
    """Renders frames of one camera path; keeps the recurrent state and one onnxruntime session."""

    def __init__(self, volume: Volume | Scene, iso: float | None, cameras: list[Camera],
                 settings: SRSettings = SRSettings()):
        if not cameras:
            raise IsoSRError("no cameras to render")
        if settings.upscale is not None and settings.upscale not in UPSCALE_METHODS:
            raise IsoSRError(f"unknown upscaling {settings.upscale!r}; use one of {', '.join(UPSCALE_METHODS)}")
        if settings.source not in ("raycast", "cycles"):
            raise IsoSRError(f"unknown G-buffer source {settings.source!r}; use raycast or cycles")
        if settings.warmup < 0:
            raise IsoSRError(f"warm-up must be 0 or more frames, got {settings.warmup}")
        if int(settings.restart_every) != settings.restart_every or settings.restart_every < 0:
            raise IsoSRError(f"the restart interval must be 0 (never) or a whole number of frames, got "
                             f"{settings.restart_every}")
        if int(settings.factor) != settings.factor or not 1 <= settings.factor <= 16:
            raise IsoSRError(f"the upscaling factor must be an integer from 1 to 16, got {settings.factor}")
        if int(settings.tile) != settings.tile or settings.tile < 16 or settings.tile_overlap < 0:
            raise IsoSRError(f"the tile size must be an integer of at least 16 LR pixels (and the overlap >= 0), "
                             f"got {settings.tile} (overlap {settings.tile_overlap})")
        if settings.sr not in SR_MODES:
            raise IsoSRError(f"unknown super-resolution mode {settings.sr!r}; use one of {', '.join(SR_MODES)}")
        if settings.network_ao not in NETWORK_AO:
            raise IsoSRError(f"unknown network AO {settings.network_ao!r}; use one of {', '.join(NETWORK_AO)}")
        if settings.classical_ao not in CLASSICAL_AO:
            raise IsoSRError(f"unknown classical AO {settings.classical_ao!r}; use one of {', '.join(CLASSICAL_AO)}")
        if settings.network_geometry not in NETWORK_GEOMETRY:
            raise IsoSRError(f"unknown network geometry {settings.network_geometry!r}; use one of "
                             f"{', '.join(NETWORK_GEOMETRY)}")
        if settings.classical_geometry not in CLASSICAL_GEOMETRY:
            raise IsoSRError(f"unknown classical geometry {settings.classical_geometry!r}; use one of "
                             f"{', '.join(CLASSICAL_GEOMETRY)}")
        if int(settings.ao_rays) != settings.ao_rays or not 1 <= settings.ao_rays <= 256:
            raise IsoSRError(f"AO rays per sample must be an integer from 1 to 256, got {settings.ao_rays}")
        check_edge_ssaa(settings.edge_ssaa)   # here: a bad setting fails before a render (or a worker) starts
        self.scene = as_scene(volume, iso)
        self.volume, self.iso = self.scene.surfaces[0].volume, self.scene.surfaces[0].iso
        self.cameras, self.settings = cameras, settings
        if settings.source == "cycles" and (len(self.scene.surfaces) > 1 or self.scene.clips):
            raise IsoSRError("the Cycles G-buffer renders one isosurface of one volume: use the IsoSR ray-caster "
                             "for scenes with several surfaces or cut-aways")
        self.model = None
        self._ao = AOStrategy(self) if settings.sr == "ao" else None
        net = settings.geometry_network
        ao = settings.ao and (settings.network_ao if net else settings.classical_ao) == "accumulated"
        geometry = (settings.network_geometry if net else settings.classical_geometry) == "accumulated"
        self._acc = Accumulation(self, ao, geometry) if settings.sr == "geometry" and (ao or geometry) else None
        if settings.sr == "geometry" and settings.accumulate != 1 and (
                self._acc is None or int(settings.accumulate) != settings.accumulate or
                not 1 <= settings.accumulate <= 256):
            raise IsoSRError(f"sub-frames to accumulate must be an integer from 1 to 256, and more than 1 needs a "
                             f"geometry network's accumulated geometry or AO (or, for a classical upscaler, "
                             f"--upscale-accumulated), got {settings.accumulate}")
        # a geometry-SR render (network or classical) whose frames each take a full jitter cycle of accumulated
        # geometry and AO from the ray-caster: every pixel is then its own ray-cast (the resolve's centred samples)
        # with AO samples of its own, and the upscaler's output weighs nothing, so `--sr ao`'s stages render it
        self.full_jitter_cycle = settings.sr == "geometry" and settings.source == "raycast" and \
            self._acc is not None and self._acc.geometry and self._acc.ao and \
            settings.accumulate >= settings.factor ** 2
        if self.full_jitter_cycle:
            self._ao, self._acc = AOStrategy(self), None
        if settings.geometry_network:   # (loaded, so a bad model fails here, even where a full jitter cycle skips it)
            self.model = SRModel.shared(settings.model, threads=settings.threads)
            if self.model.factor != settings.factor:
                raise IsoSRError(f"model {self.model.path} is for {self.model.factor}x, not {settings.factor}x; "
                                 f"pick --factor {self.model.factor} or another model")
        centre, radius = self.scene.bounding_sphere()
        # one range over the whole path: chunks of a distributed render normalize identically
        self.near, self.far = depth_range(centre, radius, cameras)
        self.lr_cameras = [lr_camera(c, settings.factor) for c in cameras]
        self._state = None   # (index, finalized HR output (6, fH, fW), LR coverage)
        self.network_pixels = 0   # LR pixels the network ran on in the last frame (its region)
        self._cycles = None  # the Cycles route's scene, built on first use

    # --- stages -------------------------------------------------------------------------------------------
    @property
    def network_ao_rays(self) -> bool:
        """A geometry network runs and the AO comes from LR rays (network_ao "rays"), not from the network."""
        return self.model is not None and self.settings.ao and self.settings.network_ao == "rays"

    def lr_passes(self, i: int) -> GBuffer:
        s = self.settings
        ao = s.ao_rays if self.network_ao_rays else \
            s.lr_ao_samples if (s.ao and self.model is None and not (self._acc and self._acc.ao)) else 0
        if s.source == "cycles":
            from . import cycles_ref

            if self._cycles is None:
                self._cycles = cycles_ref.build_scene(self.volume.path, self.volume.grid_name, self.iso,
                                                      default_radius(self.volume), ao=bool(ao),
                                                      matrix=self.volume.object_matrix)
            return cycles_ref.render(self._cycles, self.lr_cameras[i], s.cycles_samples)[0]
        return render_gbuffer(self.scene, self.lr_cameras[i], step=s.step, ao_samples=ao, seed=i)

    def set_scene(self, scene: Scene) -> None:
        """Continue with another scene (the next files of VDB sequences): the recurrent state and the depth
        normalization of the path are kept, the Cycles route rebuilds its mesh."""
        if scene is self.scene:
            return
        self.scene = scene
        self.volume, self.iso = scene.surfaces[0].volume, scene.surfaces[0].iso
        self.close()

    def close(self) -> None:
        """Remove the Cycles route's temporary scene (the user's scenes are never touched)."""
        if self._cycles is not None:
            from . import cycles_ref

            cycles_ref.remove_scene(self._cycles)
            self._cycles = None

    def infer(self, lr: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """Network on (5, h, w) and (6, fh, fw), in overlapping tiles when the frame is larger than `tile`."""
        s, f = self.settings, self.settings.factor
        h, w = lr.shape[1:]
        if max(h, w) <= s.tile:
            return self.model.run(lr, previous)
        out = np.empty((6, h * f, w * f), np.float32)
        core, ov = s.tile, s.tile_overlap
        for r0 in range(0, h, core):
            for c0 in range(0, w, core):
                r1, c1 = min(r0 + core, h), min(c0 + core, w)
                a0, b0 = max(r0 - ov, 0), max(c0 - ov, 0)
                a1, b1 = min(r1 + ov, h), min(c1 + ov, w)
                res = self.model.run(lr[:, a0:a1, b0:b1], previous[:, a0 * f:a1 * f, b0 * f:b1 * f])
                out[:, r0 * f:r1 * f, c0 * f:c1 * f] = res[:, (r0 - a0) * f:(r1 - a0) * f, (c0 - b0) * f:(c1 - b0) * f]
        return out

    def _step(self, i: int) -> tuple[np.ndarray, GBuffer, dict, bool]:
        """Advance the recurrence to frame i (state must be at i-1 or empty); HR output and LR passes."""
        s, f = self.settings, self.settings.factor
        t = {}
        t0 = time.perf_counter()
        lr_g = self.lr_passes(i)
        lr = network_channels(lr_g, self.near, self.far)
        t["lr_passes"] = time.perf_counter() - t0
        if self.model is None:
            t1 = time.perf_counter()
            hr = upscale_passes(lr, lr_g.ao if s.ao else None, f, s.upscale)
            t["upscale"] = time.perf_counter() - t1
            return hr, lr_g, t, False
        hr = np.empty((6, lr.shape[1] * f, lr.shape[2] * f), np.float32)
        hr[:] = np.asarray(HR_BACKGROUND, np.float32)[:, None, None]
        region = network_region(lr_g.coverage, self.model.receptive_field)
        self.network_pixels = 0 if region is None else (region[0][1] - region[0][0]) * (region[1][1] - region[1][0])
        cut = self._network(i, lr, lr_g, region, hr, t) if region is not None else False
        self._state = (i, hr, lr_g.coverage)
        return hr, lr_g, t, cut

    def _network(self, i: int, lr: np.ndarray, lr_g: GBuffer, region, hr: np.ndarray, t: dict) -> bool:
        """The network over `region` (network_region) of frame i's (5, h, w) LR input, with the previous output
        warped in; writes the outputs it keeps into the (6, fh, fw) `hr`. Returns whether frame i is a cut."""
        s, f, rf = self.settings, self.settings.factor, self.model.receptive_field
        h, w = lr.shape[1:]
        (r0, r1), (c0, c1) = region
        inside = (slice(max(r0, 0), min(r1, h)), slice(max(c0, 0), min(c1, w)))
        pad = ((max(-r0, 0), max(r1 - h, 0)), (max(-c0, 0), max(c1 - w, 0)))   # past the frame's edges
        cut = False
        prev = np.zeros((6, (r1 - r0) * f, (c1 - c0) * f), np.float32)
        if s.temporal and self._continues(i):
            t1 = time.perf_counter()
            cam, pcam = self.lr_cameras[i], self.lr_cameras[self._state[0]]
            flow = np.moveaxis(screen_flow(lr_g.position, lr_g.coverage, cam, pcam,
                                           centre_depth(self.scene, cam)), -1, 0)
            t["flow"] = time.perf_counter() - t1
            cut = self.camera_cut(i, self._state[0]) or \
                is_cut(flow, lr_g.coverage, self._state[2], s.cut_outside, s.cut_coverage)
            if not cut:
                t2 = time.perf_counter()
                hr_inside = tuple(slice(x.start * f, x.stop * f) for x in inside)
                prev = np.pad(warp_previous_lr(self._state[1], flow, f, hr_inside),
                              ((0, 0), *((a * f, b * f) for a, b in pad)), mode="edge")
                t["warp"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        lr_run = np.pad(lr[:, inside[0], inside[1]], ((0, 0), *pad), mode="edge")
        out = self.infer(lr_run, prev)
        if not np.isfinite(out).all():   # never let a non-finite value into the recurrence
            t["nonfinite_rerun"] = 1.0
            out = self.infer(lr_run, np.zeros_like(prev))
            if not np.isfinite(out).all():
                raise IsoSRError(f"the network {self.model.path} gives non-finite values on frame {i} even "
                                 f"from an empty history; use --upscale bilinear or another model")
        # kept: the outputs whose receptive field lies inside the region (no zero padding reached them)
        v0, v1, u0, u1 = max(r0 + rf, 0), min(r1 - rf, h), max(c0 + rf, 0), min(c1 - rf, w)
        hr[:, v0 * f:v1 * f, u0 * f:u1 * f] = out[:, (v0 - r0) * f:(v1 - r0) * f, (u0 - c0) * f:(u1 - c0) * f]
        t["inference"] = time.perf_counter() - t3
        return cut

    def _continues(self, i: int) -> bool:
        """Whether frame i follows the recurrent state."""
        return self.follows(i, self._ao.last if self._ao is not None else
                            (self._state[0] if self._state is not None else None))

    def follows(self, i: int, last: int | None) -> bool:
        """Whether frame i continues from frame `last` (1..max_gap frames before it, no restart between them)."""
        return last is not None and 0 < i - last <= max(1, self.settings.max_gap) and self.restart_of(i) <= last

    def camera_cut(self, i: int, last: int) -> bool:
        """Whether the camera jumps between frames last and i (camera_jump about the scene's centre): a cut that
        every history sees, whatever the images show."""
        return camera_jump(self.cameras[i], self.cameras[last], self.scene.bounding_sphere()[0])

    def recurrent_state(self) -> tuple:
        """What the next frame depends on, to roll back a frame rendered ahead (restore_recurrent_state); the
        arrays are new every frame, never written in place, so holding them is a snapshot."""
        return self._state, self.network_pixels, None if self._ao is None else (self._ao.last, self._ao._prev), \
            None if self._acc is None else (self._acc.last, self._acc.history)

    def restore_recurrent_state(self, state: tuple) -> None:
        self._state, self.network_pixels, ao, acc = state
        if ao is not None:
            self._ao.last, self._ao._prev = ao
        if acc is not None:
            self._acc.last, self._acc.history = acc

    def restart_of(self, i: int) -> int:
        """Path index of the last restart of the recurrence at or before frame i (0 without restarts)."""
        r = self.settings.restart_every
        return (i // r) * r if r > 0 else 0

    @property
    def recurrent(self) -> bool:
        """Whether frames depend on the previous one (a network's recurrence, or AO accumulation)."""
        s = self.settings
        return s.temporal and (self.model is not None or
                               (self._ao is not None and s.ao and s.ao_upscale != "bilinear"))

    def _frame(self, i: int, with_position: bool) -> tuple[GBuffer, dict, bool]:
        """Frame i's HR passes (the recurrence advanced to i), timings and whether it was a camera cut."""
        if self._ao is not None:
            g, t, cut = self._ao.step(i)
            g.edges = None   # the AO stages' alone: a frame queued for writing need not hold them
            return g, t, cut
        hr, lr_g, t, cut = self._step(i)
        t5 = time.perf_counter()
        # (the accumulation's resolve and filter read the world positions)
        g = self.hr_gbuffer(hr, i, with_position=with_position or self._acc is not None)
        t["passes"] = time.perf_counter() - t5
        if self._acc is not None:   # first: the geometry it resolves is what the AO and surface colours follow
            self._acc.step(i, g, cut, t)
            if not with_position:
                g.position = None
        if self.network_ao_rays:
            t6 = time.perf_counter()
            g.ao = aosr.bilinear_ao(lr_g.ao, lr_g.coverage, g.coverage, self.settings.factor)
            t["ao_upscale"] = time.perf_counter() - t6
        if lr_g.diffuse_color is not None:   # surface colours follow the upscaled mask, not the network
            t7 = time.perf_counter()
            g.diffuse_color, g.object_index = upscale_surface_attributes(
                lr_g.diffuse_color, lr_g.object_index, lr_g.coverage, g.coverage, self.settings.factor)
            t["passes"] += time.perf_counter() - t7
        return g, t, cut

    def hr_gbuffer(self, hr: np.ndarray, i: int, with_position: bool = True) -> GBuffer:
        """Passes of a finalized HR output, cropped to the camera's size (world-space normal, depth, and the
        world position when with_position, else None: only the Vector pass needs it); computed over the box of
        the pixels the output covers, the rest is background."""
        cam = self.cameras[i]
        H, W = cam.height, cam.width
        g = GBuffer.background((H, W), position=with_position, ao=self.settings.ao)
        box = covered_box(hr[0, :H, :W] > -1.0, 1, 0)   # mask -1: coverage 0
        if box is None:
            return g
        rows, cols = box
        sub = hr[:, rows, cols]
        cov = coverage_from_mask(sub[0])
        hit = cov > 0
        vn = np.where(hit[..., None], np.moveaxis(sub[1:4], 0, -1), 0.0).astype(np.float32)
        g.coverage[box], g.view_normal[box] = cov, vn
        g.depth[box] = denormalize_depth(sub[4], self.near, self.far, cov)
        g.normal[box] = vn @ cam.rotation.T.astype(np.float32)
        if with_position:
            window = cam.crop(cols.start, rows.start, cols.stop - cols.start, rows.stop - rows.start)
            g.position[box] = window.points_at_depth(g.depth[box], hit)
        if g.ao is not None:
            g.ao[box] = np.where(hit, sub[5], 1.0)
        return g

    # --- frames -------------------------------------------------------------------------------------------
    def render(self, i: int, vector: bool | None = None) -> Frame:
        """Frame i of the path; warms up the recurrence first when the previous frame was not the last one."""
        if not 0 <= i < len(self.cameras):
            raise IsoSRError(f"frame index {i} is outside the camera path (0..{len(self.cameras) - 1})")
        t_start = time.perf_counter()
        warm = 0
        if self.recurrent and not self._continues(i):
            self._state = None
            for strategy in (self._ao, self._acc):
                if strategy is not None:
                    strategy.reset()
            step = max(1, self.settings.max_gap)
            advance = self._ao.step if self._ao is not None else \
                (lambda j: self._frame(j, False)) if self._acc is not None else self._step
            first = i - step * (self.settings.warmup // step)
            if self._acc is not None and self._acc.geometry:   # its kept hits reach further back than warm-up
                self._acc.prefill(range(first - step * (self.settings.resolve.history // step), first, step), i)
            for j in range(first, i, step):
                if j < self.restart_of(i):   # the path's start, or the restart a sequential render makes
                    continue
                advance(j)
                warm += 1
        t_warm = time.perf_counter() - t_start
        want_vector = vector if vector is not None else len(self.cameras) > 1
        g, t, cut = self._frame(i, want_vector)
        t5 = time.perf_counter()
        if want_vector:
            prev = self.cameras[i - 1] if i > 0 else None
            nxt = self.cameras[i + 1] if i + 1 < len(self.cameras) else None
            g.vector = vector_pass(g.position, g.coverage, self.cameras[i], prev, nxt,
                                   centre_depth(self.scene, self.cameras[i]))
        t["passes"] = t.get("passes", 0.0) + time.perf_counter() - t5
        t6 = time.perf_counter()
        combined = self.settings.shading.frame(g, self.cameras[i])
        t["shading"] = time.perf_counter() - t6
        if warm:
            t["warmup"] = t_warm
        t["total"] = time.perf_counter() - t_start
        s = self.settings
        g.meta.update(iso=self.iso, factor=s.factor, method=self.method, temporal=s.temporal,
                      depth_range=[self.near, self.far], camera_cut=cut, warmup_frames=warm,
                      camera=self.cameras[i].to_dict(), volume=self.volume.path, **self.scene.meta())
        return Frame(gbuffer=g, combined=combined, timings=t, cut=cut)

    @property
    def method(self) -> str:
        """What produced the frames, as written to the EXR header and timings.json."""
        s = self.settings
        if self._ao is not None:
            return f"ao:{s.ao_upscale}"
        if s.upscale and self._acc is not None:   # not the LR passes interpolated (classical_geometry / _ao)
            return f"{s.upscale}:accumulated"
        return s.upscale or self.model.path


class Accumulation:
    """What a geometry-SR render accumulates from one jittered LR ray-cast a frame (jittered_lr_camera: exact hit
    points at one HR pixel per block, ao_rays AO rays each when `ao`, seeded by the frame), kept as points over
    frames: with `geometry` (network_geometry "accumulated", the default for the networks) the hits resolved
    into the upscaled geometry where they land (resolve.py); with `ao` (network_ao "accumulated") their AO
    joint-bilateral filtered on that geometry (aosr.SampleHistory, aosr.filter_frame), as sr="ao" does on the
    exact one. With `geometry` and edge_ssaa > 1, the pixels within one of the resolved geometry's edges
    (silhouettes, depth steps, creases: raycast.edge_map) are cast again at full size with edge_ssaa x edge_ssaa
    samples before the AO is filtered on it (raycast.recast_edges): there one sample a pixel aliases and an
    upscaler blurs. On the training volumes vtk_bolt / niivue_ct_head / aneurism (640x360, 1-degree orbit, the
    fast network, frames 33-39 of 40; ad hoc trials in the note of this change), 4.9 / 5.3 / 7.0% of the pixels,
    for normals +19.4 / +17.4 / +17.4 dB, colour +17.0 / +12.8 / +17.1 dB, flicker x0.87 / 0.98 / 1.03; the edge
    pixels alone (not grown), 2.9 / 3.4 / 5.6% of them, cast with one sample instead: colour +3.0 / +5.4 dB,
    flicker x1.02 / 1.39 (niivue_ct_head / aneurism). The AO is filtered without refinement: its extra samples
    would need the exact geometry at pixels of the filter's choosing. A classical upscaler gets them with
    classical_ao / classical_geometry "accumulated" (the bench's baselines at equal inputs; CLI
    --upscale-accumulated)."""

    # the network's depth and normals are off by more than the exact geometry's: wider tangent-plane and normal
    # tolerances for the kept samples and the filter's taps (on a training volume: +2.27 dB AO over "rays",
    # against +0.19 dB at sr="ao"'s; scripts/network_ao_trial.py, bench/network_ao_trial_640.json)
    FILTER = aosr.FilterSettings(plane_tol=32.0, reproject_normal=0.5, refine_spread=0.0)

    def __init__(self, renderer: SRRenderer, ao: bool, geometry: bool):
        self.r, self.ao, self.geometry = renderer, ao, geometry
        self.reset()

    def reset(self) -> None:
        self.last, self.history = None, (aosr.SampleHistory(), GeometryHistory())

    def samples(self, i: int, ao_rays: int | None = None, sub: int | None = None
                ) -> tuple[aosr.SurfacePoints, np.ndarray | None]:
        """Frame i's samples: the jittered LR ray-cast's hits inside the HR frame, their AO (None without; AO
        rays: ao_rays, default the settings' when `ao`); sub: the sub-frame (jitter phase and seed), default i."""
        r, s, f = self.r, self.r.settings, self.r.settings.factor
        cam = r.cameras[i]
        sub = i if sub is None else sub
        jittered, dy, dx = jittered_lr_camera(cam, f, sub)
        rays = (s.ao_rays if self.ao else 0) if ao_rays is None else ao_rays
        g = render_gbuffer(r.scene, jittered, step=s.step, ao_samples=rays, seed=sub)
        rows, cols = np.nonzero(g.coverage > 0)
        inside = (rows * f + dy < cam.height) & (cols * f + dx < cam.width)   # not in the LR frame's padding
        rows, cols = rows[inside], cols[inside]
        points = aosr.SurfacePoints(g.position[rows, cols], g.normal[rows, cols], g.surface[rows, cols])
        return points, g.ao[rows, cols] if rays else None

    def subframes(self, i: int) -> list[int]:
        """Jitter phases and seeds of frame i's jittered ray-casts: i, or with `accumulate` n > 1 sub-frames of
        its camera (a still's speed/accuracy knob) i n .. i n + n - 1."""
        n = self.r.settings.accumulate
        return [i] if n == 1 else [i * n + a for a in range(n)]

    def prefill(self, frames, i: int) -> None:
        """Before the warm-up of frame i: the geometry history a sequential render would hold at the warm-up's
        first frame, from the jittered ray-casts (no AO rays, no network) of `frames`, the frames before it; it
        starts again where a camera jump lies between them (a cut that only the network's flow sees is missed)."""
        r = self.r
        for j in frames:
            if j < max(r.restart_of(i), 0):   # the path's start, or the restart a sequential render makes
                continue
            ao, geometry = self.history
            if not r.follows(j, self.last) or r.camera_cut(j, self.last):
                geometry = GeometryHistory()
            for sub in self.subframes(j):
                points = self.samples(j, ao_rays=0, sub=sub)[0]
                geometry = geometry.with_samples(points.position, points.normal, r.settings.resolve.history)
            self.history, self.last = (ao, geometry), j

    def step(self, i: int, g: GBuffer, cut: bool, t: dict) -> None:
        """Frame i's geometry and AO into g (the upscaled HR passes, world positions included); the history
        continues from the last frame unless i does not follow it or is a camera cut."""
        r, s = self.r, self.r.settings
        keep = s.temporal and not cut and r.follows(i, self.last)
        ao_history, geometry_history = self.history if keep else (aosr.SampleHistory(), GeometryHistory())
        t0 = time.perf_counter()
        subs = self.subframes(i)
        for a, sub in enumerate(subs):
            points, ao = self.samples(i, sub=sub)
            if self.geometry:
                geometry_history = geometry_history.with_samples(points.position, points.normal, s.resolve.history)
            if self.ao and a < len(subs) - 1:   # (the last set goes through the filter)
                ao_history = ao_history.with_samples(points, ao, self.FILTER.history)
        t["jittered_samples"] = time.perf_counter() - t0
        if self.geometry:
            t1 = time.perf_counter()
            resolve_geometry(g, r.cameras[i], geometry_history, s.resolve)
            t["resolve"] = time.perf_counter() - t1
            if s.edge_ssaa > 1:   # where the samples alias and the upscaler blurs most (the docstring)
                t1 = time.perf_counter()
                recast_edges(r.scene, r.cameras[i], g, s.edge_ssaa, s.step)
                t["edges"] = time.perf_counter() - t1
        if self.ao:
            t2 = time.perf_counter()
            g.ao, ao_history, _ = aosr.filter_frame(g, r.cameras[i], ao_history, points, ao, s.factor, self.FILTER,
                                                    None, rays=s.ao_rays)
            t["ao_upscale"] = time.perf_counter() - t2
        self.history, self.last = (ao_history, geometry_history), i


class AOState(NamedTuple):
    """What an AO frame leaves the next: the samples that landed on its pixels (aosr.SampleHistory.splat's mean
    and count, which the AO network also reads) and the history itself."""

    value: np.ndarray
    count: np.ndarray
    history: aosr.SampleHistory


class AOStrategy:
    """`sr="ao"`: mask, normals and depth ray-cast at full size; AO either sampled at one jittered HR pixel per
    block and accumulated + joint-bilateral filtered (ao_upscale "bilateral", aosr.py; "network" adds the AO
    network's residual), or ray-cast at the LR pixel centres and upsampled bilinearly ("bilinear", the classical
    baseline at equal rays)."""

    def __init__(self, renderer: SRRenderer):
        s = renderer.settings
        if s.ao_upscale not in aosr.AO_UPSCALERS:
            raise IsoSRError(f"unknown AO upscaling {s.ao_upscale!r}; use one of {', '.join(aosr.AO_UPSCALERS)}")
        for name, what in (("accumulate", "sub-frames to accumulate"),
                           ("ssaa", "supersampling")):   # the factor and AO rays are checked by SRRenderer
            v = getattr(s, name)
            if int(v) != v or not 1 <= v <= 256:
                raise IsoSRError(f"{what} must be an integer from 1 to 256, got {v}")
        self.net = None
        if s.ao_upscale == "network":
            from .sr import model_path

            try:
                path = model_path(s.ao_model)
            except IsoSRError as exc:
                raise IsoSRError(f"{exc}; no AO network is shipped (trained here it did not beat the bilateral "
                                 f"filter): give --ao-model PATH of one from `make train-ao`, or use "
                                 f"--ao-upscale bilateral") from None
            self.net = aosr.AONet.shared(path, threads=s.threads)
            if self.net.factor != s.factor:
                raise IsoSRError(f"AO model {s.ao_model} is for factor {self.net.factor}, not {s.factor}")
        self.r = renderer
        self.last = None
        self._prev = None   # AOState of frame `last`

    def reset(self) -> None:
        self.last, self._prev = None, None

    def step(self, i: int) -> tuple[GBuffer, dict, bool]:
        r, s, f = self.r, self.r.settings, self.r.settings.factor
        cam = r.cameras[i]
        t = {}
        t0 = time.perf_counter()
        # (with ssaa > 1 and edge AA on at no finer k, the edge pixels keep their sub-samples for AO all the same)
        g = render_gbuffer(r.scene, cam, step=s.step, ssaa=s.ssaa, edge_ssaa=s.edge_ssaa,
                           keep_edge_samples=s.edge_ssaa > 1)
        t["hr_passes"] = time.perf_counter() - t0
        cut = False
        if not s.ao:
            return g, t, cut
        t1 = time.perf_counter()
        if s.ao_upscale == "bilinear":
            lr = render_gbuffer(r.scene, r.lr_cameras[i], step=s.step, ao_samples=s.ao_rays, seed=i)
            t["ao_samples"] = time.perf_counter() - t1
            t2 = time.perf_counter()
            g.ao = aosr.bilinear_ao(lr.ao, lr.coverage, g.coverage, f)
            t["ao_upscale"] = time.perf_counter() - t2
            self.last = i
            return g, t, cut
        history = aosr.SampleHistory()
        if s.temporal and self._prev is not None and r._continues(i):
            cut = r.camera_cut(i, self.last)
            if not cut:
                history = self._prev.history
        t2 = time.perf_counter()
        # the filter sees only the edge pixels whose mean point lies off their surfaces or whose faces turn beyond
        # the splat's normal test (aosr.split_edges); AO is sampled at every edge pixel's sub-samples (pixel_samples)
        fs = s.ao_filter
        ag = dataclasses.replace(g, edges=aosr.split_edges(g, cam, fs.plane_tol, fs.reproject_normal)
                                 if fs.edge_points else None)
        every_edge = fs.edge_points and fs.sample_every_edge
        # a frame's own sub-frames are all kept, however many; the window's floor scales with the AO radius
        fs = dataclasses.replace(fs, history=max(fs.history, s.accumulate),
                                 sigma_min=aosr.window_floor(fs, r.scene, cam, g))
        for a in range(s.accumulate):
            sub = i * s.accumulate + a   # jitter phase and AO seed: distinct per sub-frame, fixed per frame index
            points, ao = aosr.pixel_samples(r.scene, g, ag, *aosr.sample_pixels(g.coverage, f, sub), sub, f,
                                            s.ao_rays, sub, every_edge)
            if a < s.accumulate - 1:
                history = history.with_samples(points, ao, fs.history)
        t["ao_samples"] = time.perf_counter() - t2

        def refine(rows, cols):   # the filter's extra samples, seeded apart from the regular ones
            return aosr.pixel_samples(r.scene, g, ag, rows, cols, sub, f, s.ao_rays, aosr.REFINE_SEED + sub,
                                      every_edge)

        t3 = time.perf_counter()   # the splat, the filter and its extra samples
        g.ao, history, splat = aosr.filter_frame(ag, cam, history, points, ao, f, fs, refine, rays=s.ao_rays)
        value, count = splat.value, splat.count
        t["ao_upscale"] = time.perf_counter() - t3
        box = covered_box(g.coverage, 4 * f, aosr.NET_MARGIN * f) if self.net is not None else None
        if box is not None:   # a residual over the bilateral result, read from the HR geometry around the surface
            t4 = time.perf_counter()
            sub = GBuffer(coverage=g.coverage[box], position=g.position[box], normal=g.normal[box],
                          view_normal=g.view_normal[box], depth=g.depth[box])
            residual = self.net.run(aosr.net_features(sub, cam, g.ao[box], count[box], f, value[box]))
            g.ao[box] = aosr.apply_residual(g.ao[box], residual, sub.coverage, f)
            t["inference"] = time.perf_counter() - t4
        self.last, self._prev = i, AOState(value, count, history)
        return g, t, cut


def warm_up(settings: SRSettings = SRSettings(), size: int = 16, surfaces: int = 1) -> float:
    """Compile (or load from numba's cache) every kernel a render with `settings` runs, and open its network:
    two frames (flow, warp, Vector pass, shading) and one AO ray-cast of a small sphere VDB written and loaded as
    a user's file is, so the kernels see the argument types of a real render. surfaces=2: a scene of two
    isosurfaces, the kernels' second compiled version (scenes of several surfaces or volumes). Returns seconds."""
    import tempfile

    from .camera import orbit_path
    from .volume import load_volume, save_vdb

    t0 = time.perf_counter()
    x = np.linspace(-1.0, 1.0, 12)
    ball = 1.0 - np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "warm_up.vdb")
        save_vdb(path, ball.astype(np.float32))
        vol = load_volume(path)
    centre, radius = vol.bounding_sphere()
    cams = orbit_path(centre, radius, 2, size, size, azimuth_end=10.0)
    scene = Scene(surfaces=[Surface(vol, 0.5 - 0.25 * k) for k in range(surfaces)])
    ren = SRRenderer(scene, None, cams, settings)
    for i in range(len(cams)):
        ren.render(i)
    g = render_gbuffer(scene, cams[0], ao_samples=2, ssaa=2, edge_ssaa=3)   # the LR-AO, reference and edge paths
    if settings.sr == "ao" and settings.ao_filter.refine_spread > 0:
        # the refinement's kernels run only where AO varies, not on a ball: samples of alternating AO there
        f = settings.factor
        pts = aosr.sample_points(g, *aosr.sample_pixels(g.coverage, f, 0), 0, f)

        def sample(rows, cols):
            more = aosr.sample_points(g, rows, cols, 0, f)
            return more, np.zeros(len(more.surface), np.float32)

        aosr.filter_frame(g, cams[0], aosr.SampleHistory(), pts, (np.arange(len(pts.surface)) % 2).astype(np.float32),
                          f, settings.ao_filter, sample)
    ren.close()
    return time.perf_counter() - t0
