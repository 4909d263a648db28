"""G-buffer passes as plain arrays, and their encodings: the one place these conventions are defined.

Arrays are (H, W[, C]) float32, rows top first (see camera.py for pixel and camera-space conventions).

| pass          | shape     | meaning                                                    | background       |
|---------------|-----------|------------------------------------------------------------|------------------|
| coverage      | (H, W)    | fraction of the pixel's sub-samples that hit the surface   | 0                |
| position      | (H, W, 3) | world position of the hit (mean over hits)                 | 0                |
| normal        | (H, W, 3) | outward unit normal, world space (Cycles' Normal)          | 0                |
| view_normal   | (H, W, 3) | outward unit normal, camera space (x right, y up, z to eye)| 0                |
| depth         | (H, W)    | distance along the view axis, world units (Cycles' Depth)  | DEPTH_BACKGROUND |
| ao            | (H, W)    | ambient occlusion, 1 open .. 0 occluded (ao.py)            | 1                |
| diffuse_color | (H, W, 3) | linear surface colour before shading (Cycles' DiffCol); only for scenes with colours | 0 |
| object_index  | (H, W)    | pass index of the nearest sub-sample's object (Cycles' IndexOB); with diffuse_color | 0 |
| vector        | (H, W, 4) | Cycles' Vector: XY = raster pos. in t-1 minus in t, ZW = in t minus in t+1, pixels, y up | flow.py |

The network sees `mask = 2 * coverage - 1` in [-1, 1] (`mask_from_coverage`) and depth normalized to [0, 1]
over the bounding sphere's depth span along the whole camera path (`depth_range`, `normalize_depth`; background 1),
so a render that starts mid-sequence normalizes exactly like one from the start. Network tensors are channels
first: LR input `LR_CHANNELS` (5, h, w), HR output `HR_CHANNELS` (6, H, W).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import IsoSRError

DEPTH_BACKGROUND = 1e10   # Cycles' Depth for rays that hit nothing
AO_BACKGROUND = 1.0
LAYER = "ViewLayer"

# EXR pass name -> channel suffixes, in Cycles' names so Blender's Image node shows them as passes.
EXR_PASSES = {
    "Combined": "RGBA",
    "Depth": "Z",
    "Normal": "XYZ",
    "ViewNormal": "XYZ",
    "Ambient Occlusion": "RGB",
    "Mask": "V",
    "DiffCol": "RGB",
    "IndexOB": "X",
    "Vector": "XYZW",
}


# EXR channel precision (after Blender's "Float (Half)" / "Float (Full)"): at "half" the colour-like passes and the
# normals are 16-bit floats (Blender keeps Normal 32-bit; a unit vector in half is within 0.06 degrees), while Depth
# (background 1e10, beyond half's range) and Vector (pixel offsets) stay 32-bit.
EXR_PRECISIONS = ("half", "full")
FULL_PRECISION_PASSES = ("Depth", "Vector", "IndexOB")


def exr_dtype(pass_name: str, precision: str):
    """numpy dtype of an EXR pass's channels at `precision` ("half" or "full")."""
    if precision not in EXR_PRECISIONS:
        raise IsoSRError(f"EXR precision must be one of {', '.join(EXR_PRECISIONS)}, got {precision!r}")
    return np.float32 if precision == "full" or pass_name in FULL_PRECISION_PASSES else np.float16


def mask_from_coverage(coverage: np.ndarray) -> np.ndarray:
    """Network encoding of coverage: (H, W) in [0, 1] -> [-1, 1]."""
    return (2.0 * np.asarray(coverage, np.float32) - 1.0).astype(np.float32)


def coverage_from_mask(mask: np.ndarray) -> np.ndarray:
    """Inverse of mask_from_coverage, clamped to [0, 1]."""
    return np.clip(0.5 * np.asarray(mask, np.float32) + 0.5, 0.0, 1.0)


@dataclass(frozen=True)
class EdgeSamples:
    """The sub-samples of the edge-supersampled pixels (raycast.render_gbuffer's edge pass), kept so that AO there
    is sampled and filtered at real surface points, not at the pixel's mean point, which may lie between two
    surfaces. Per edge pixel, the k x k sub-samples nearest the centres of its four quadrants (all four at k = 2;
    slot = 2 * lower + right): pixels (E,) int64 flat indices r * W + c in raster order; position, normal (E, 4,
    3) float32 world (normal unit); depth (E, 4) float32 along the view axis; surface (E, 4) int32 (-1: that
    sub-sample missed); index (H, W) int32: the row of each pixel, -1 off the edges."""

    pixels: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    surface: np.ndarray
    index: np.ndarray

    @classmethod
    def empty(cls, shape: tuple[int, int], pixels: np.ndarray = np.zeros(0, np.int64)) -> "EdgeSamples":
        """Buffers for the edge pixels `pixels` of an (H, W) frame, every sub-sample a miss until cast."""
        n = len(pixels)
        index = np.full(shape, -1, np.int32)
        index.flat[pixels] = np.arange(n, dtype=np.int32)
        return cls(pixels=np.asarray(pixels, np.int64), position=np.zeros((n, 4, 3), np.float32),
                   normal=np.zeros((n, 4, 3), np.float32), depth=np.zeros((n, 4), np.float32),
                   surface=np.full((n, 4), -1, np.int32), index=index)

    def subset(self, keep: np.ndarray) -> "EdgeSamples":
        """These edge samples at the pixels where keep (E,) bool is set."""
        out = EdgeSamples.empty(self.index.shape, self.pixels[keep])
        for name in ("position", "normal", "depth", "surface"):
            getattr(out, name)[:] = getattr(self, name)[keep]
        return out


@dataclass
class GBuffer:
    """One frame's passes (see the table above) and what produced them."""

    coverage: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    view_normal: np.ndarray
    depth: np.ndarray
    ao: np.ndarray | None = None
    vector: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    diffuse_color: np.ndarray | None = None
    object_index: np.ndarray | None = None
    surface: np.ndarray | None = None   # (H, W) int32: the scene surface of the nearest sub-sample, -1 none
    edges: EdgeSamples | None = None    # the edge pass's sub-samples (in memory only; not an EXR pass)

    @classmethod
    def background(cls, shape: tuple[int, int], position: bool = True, ao: bool = True) -> "GBuffer":
        """An (H, W) frame no surface covers: every pass at its background value (the table above)."""
        return cls(coverage=np.zeros(shape, np.float32), position=np.zeros(shape + (3,), np.float32) if position
                   else None, normal=np.zeros(shape + (3,), np.float32), view_normal=np.zeros(shape + (3,), np.float32),
                   depth=np.full(shape, DEPTH_BACKGROUND, np.float32),
                   ao=np.full(shape, AO_BACKGROUND, np.float32) if ao else None)

    @property
    def shape(self) -> tuple[int, int]:
        return self.coverage.shape

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool: pixels with any coverage."""
        return self.coverage > 0

    def exr_channels(self, combined: np.ndarray | None = None, precision: str = "full") -> dict[str, np.ndarray]:
        """Channel name -> (H, W) float32 (float16 for the colour-like passes at precision "half", exr_dtype) for
        a multilayer EXR (only the passes that exist). The channels of each type are planes of one (n, H, W)
        array, which exr.write_exr encodes without copying them again; a single-plane pass (AO) gives all its
        channels the one plane."""
        passes = [("Combined", combined), ("Depth", self.depth), ("Normal", self.normal),
                  ("ViewNormal", self.view_normal), ("Ambient Occlusion", self.ao),
                  ("Mask", mask_from_coverage(self.coverage)), ("DiffCol", self.diffuse_color),
                  ("IndexOB", self.object_index), ("Vector", self.vector)]
        passes = [(name, np.asarray(arr, np.float32)) for name, arr in passes if arr is not None]
        halves = [exr_dtype(name, precision) == np.float16 for name, _ in passes]
        planes = [1 if arr.ndim == 2 else arr.shape[-1] for _, arr in passes]
        H, W = self.shape
        stacks = {h: np.empty((sum(n for n, hh in zip(planes, halves) if hh == h), H, W),
                              np.uint16 if h else np.float32) for h in (True, False)}
        used = {True: 0, False: 0}
        ch: dict[str, np.ndarray] = {}
        for (name, arr), half, n in zip(passes, halves, planes):
            i = used[half]
            used[half] += n
            dst = stacks[half][i:i + n]
            if half:   # numpy's astype(float16), bit for bit, in one pass
                from .kernels import half_planes_kernel

                half_planes_kernel(np.ascontiguousarray(arr.reshape(H, W, n)), dst)
                dst = dst.view(np.float16)
            else:
                dst[:] = np.moveaxis(arr.reshape(H, W, n), -1, 0)
            for k, s in enumerate(EXR_PASSES[name]):
                ch[f"{LAYER}.{name}.{s}"] = dst[min(k, n - 1)]
        return ch


LR_CHANNELS = ("mask", "view_normal.x", "view_normal.y", "view_normal.z", "depth")
HR_CHANNELS = LR_CHANNELS + ("ao",)
# the network encoding of a pixel no surface covers (network_channels of background, AO 1): what a frame holds
# where the network is not run
HR_BACKGROUND = (-1.0, 0.0, 0.0, 0.0, 1.0, AO_BACKGROUND)


def depth_range(centre, radius: float, cameras) -> tuple[float, float]:
    """(near, far) world depths spanned by the bounding sphere (centre (3,), radius) over all `cameras`."""
    centre = np.asarray(centre, np.float64)
    d = np.array([c.view_depth(centre) for c in cameras])
    near = max(float(d.min()) - radius, min(c.clip_start for c in cameras))
    far = max(float(d.max()) + radius, near + 1e-6 * max(radius, 1e-30))
    return near, far


def normalize_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) world depth -> float32 in [0, 1] over [near, far]; background (and beyond far) -> 1."""
    d = (np.asarray(depth, np.float64) - near) / (far - near)
    return np.clip(d, 0.0, 1.0).astype(np.float32)


def denormalize_depth(depth01: np.ndarray, near: float, far: float, coverage: np.ndarray | None = None) -> np.ndarray:
    """Inverse of normalize_depth; where coverage is given and 0 the result is DEPTH_BACKGROUND."""
    d = (near + np.asarray(depth01, np.float64) * (far - near)).astype(np.float32)
    if coverage is not None:
        d[np.asarray(coverage) <= 0] = DEPTH_BACKGROUND
    return d


def network_channels(g: GBuffer, near: float, far: float, with_ao: bool = False) -> np.ndarray:
    """(5 or 6, H, W) float32 network encoding of a G-buffer: LR_CHANNELS (+ ao with_ao, background 1)."""
    planes = [mask_from_coverage(g.coverage), *np.moveaxis(np.asarray(g.view_normal, np.float32), -1, 0),
              normalize_depth(g.depth, near, far)]
    if with_ao:
        planes.append(np.ones(g.shape, np.float32) if g.ao is None else np.asarray(g.ao, np.float32))
    return np.stack(planes).astype(np.float32)


def covered_box(coverage: np.ndarray, align: int, margin: int) -> tuple[slice, slice] | None:
    """HR (rows, cols) slices of the covered pixels' bounding box grown by `margin` pixels, its start on the
    `align` grid and its size a multiple of `align` where the frame allows; None without coverage."""
    rows, cols = np.nonzero(np.any(coverage > 0, 1)), np.nonzero(np.any(coverage > 0, 0))
    if not rows[0].size:
        return None
    H, W = coverage.shape

    def span(lo, hi, n):
        a = max(0, (lo - margin) // align * align)
        b = min(-(-(hi + 1 + margin) // align) * align, -(-n // align) * align)
        return slice(a, min(b, n))
    return span(rows[0][0], rows[0][-1], H), span(cols[0][0], cols[0][-1], W)
