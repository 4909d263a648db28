"""What is rendered: opaque isosurfaces of one or more volumes, each with its colour (plain, or a second grid
through a colour map), cut-aways, and lights. The ray-caster sees the nearest hit over every surface.

Conventions (used by every path):
- A Surface is one isovalue of one Volume (volume.py) placed in world space by the volume's index_to_world.
  `index` is its object's pass index (Blender's IndexOB); `color` linear RGB in [0, 1].
- A colour field is another Volume (usually another grid of the same file) sampled trilinearly at the world hit
  point; its value mapped linearly from `color_range` (default: the field's value range) onto the colour map.
- A Clip removes a region from every solid: `box` the cube |x|, |y|, |z| <= 1 of its local space, `plane` the
  half-space local z > 0 (the side its normal points to). `world_to_local` (4, 4). Where a cut opens a solid,
  the cut face is drawn with the clip's normal (capped), as a surgeon's cut would show it.
- Light (shading.py) kinds: sun (direction the light travels, strength in W/m^2), point / spot / area (position,
  power in W; an area light is treated as a point light).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import IsoSRError
from .shading import Shading
from .volume import BRICK, Volume

# Colour maps as 11 stops (0, 0.1, ..., 1) of sRGB values (matplotlib's viridis and magma), converted to linear.
COLOR_MAPS = {
    "viridis": [(0.267, 0.005, 0.329), (0.283, 0.141, 0.458), (0.254, 0.265, 0.530), (0.207, 0.372, 0.553),
                (0.164, 0.471, 0.558), (0.128, 0.567, 0.551), (0.135, 0.659, 0.518), (0.267, 0.749, 0.441),
                (0.478, 0.821, 0.318), (0.741, 0.873, 0.150), (0.993, 0.906, 0.144)],
    "magma": [(0.001, 0.000, 0.014), (0.079, 0.054, 0.211), (0.232, 0.060, 0.437), (0.390, 0.100, 0.502),
              (0.550, 0.161, 0.506), (0.716, 0.215, 0.475), (0.868, 0.288, 0.409), (0.967, 0.439, 0.360),
              (0.994, 0.624, 0.427), (0.995, 0.812, 0.573), (0.987, 0.991, 0.750)],
    "grey": [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)],
}
CLIP_KINDS = ("box", "plane")
# The kernels take the arrays as tuples (free to index per ray; numba compiles once per tuple length), padded to
# these lengths unless the scene is one surface of one volume: two compiled versions in all, not one per scene.
MAX_VOLUMES = 8       # distinct volumes and colour fields
MAX_SURFACES = 16
_PAD_VOLUME = np.zeros((2, 2, 2), np.float32)
_PAD_BRICKS = np.zeros((1, 1, 1), np.int8)
_PAD_CELLS = np.zeros((1, 1, 1), np.uint8)


def color_lut(color_map, size: int) -> np.ndarray:
    """(size, 3) float32 linear RGB of a named colour map (COLOR_MAPS) or of (N, 3) linear RGB stops."""
    from .pngio import srgb_to_linear

    if isinstance(color_map, str):
        if color_map not in COLOR_MAPS:
            raise IsoSRError(f"unknown colour map {color_map!r}; use one of {', '.join(COLOR_MAPS)}")
        stops = srgb_to_linear(np.asarray(COLOR_MAPS[color_map], np.float32))
    else:
        stops = np.asarray(color_map, np.float32)
        if stops.ndim != 2 or stops.shape[1] != 3 or len(stops) < 2 or not np.isfinite(stops).all():
            raise IsoSRError("a colour map must be a name or at least two finite RGB stops")
    x = np.linspace(0.0, 1.0, len(stops))
    u = np.linspace(0.0, 1.0, size)
    return np.stack([np.interp(u, x, stops[:, i]) for i in range(3)], -1).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Surface:
    volume: Volume
    iso: float
    color: tuple = Shading.color
    index: int = 0
    color_field: Volume | None = None
    color_map: object = "viridis"
    color_range: tuple | None = None
    name: str = ""

    def __post_init__(self):
        from .raycast import check_iso

        object.__setattr__(self, "iso", check_iso(self.iso))
        c = tuple(float(x) for x in self.color)
        if len(c) != 3 or not all(math.isfinite(x) for x in c):
            raise IsoSRError(f"a surface colour must be three finite numbers, got {self.color}")
        object.__setattr__(self, "color", c)
        if self.color_range is not None:
            lo, hi = (float(x) for x in self.color_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise IsoSRError(f"a colour range must be two finite numbers, low < high, got {self.color_range}")

    def field_range(self) -> tuple[float, float]:
        if self.color_range is not None:
            return tuple(float(x) for x in self.color_range)
        return self.color_field.value_range()


@dataclass(frozen=True)
class Clip:
    kind: str
    world_to_local: np.ndarray

    def __post_init__(self):
        if self.kind not in CLIP_KINDS:
            raise IsoSRError(f"unknown cut-away {self.kind!r}; use one of {', '.join(CLIP_KINDS)}")
        m = np.asarray(self.world_to_local, np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-30:
            raise IsoSRError("a cut-away needs an invertible, finite 4x4 transform (is its object scaled to 0?)")
        object.__setattr__(self, "world_to_local", m)

    @staticmethod
    def box(centre, half_size, rotation=None) -> "Clip":
        """The box centred at `centre` (world) with half side lengths `half_size` (3,) along the rotation's axes."""
        rot = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
        local_to_world = np.eye(4)
        local_to_world[:3, :3] = rot * np.asarray(half_size, np.float64)[None, :]
        local_to_world[:3, 3] = centre
        return Clip("box", np.linalg.inv(local_to_world))

    @staticmethod
    def plane(point, normal) -> "Clip":
        """Removes the half-space on the side `normal` points to, from the plane through `point`."""
        n = np.asarray(normal, np.float64)
        if not np.isfinite(n).all() or np.linalg.norm(n) < 1e-30:
            raise IsoSRError(f"a cut plane needs a non-zero normal, got {tuple(normal)}")
        n = n / np.linalg.norm(n)
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        local_to_world = np.eye(4)
        local_to_world[:3, :3] = np.stack([a, np.cross(n, a), n], 1)
        local_to_world[:3, 3] = point
        return Clip("plane", np.linalg.inv(local_to_world))

    @staticmethod
    def parse(text: str) -> "Clip":
        """CLI form, world units: box:CX,CY,CZ,HX,HY,HZ (centre, half sizes) or plane:PX,PY,PZ,NX,NY,NZ."""
        kind, _, rest = text.partition(":")
        try:
            v = [float(x) for x in rest.split(",")]
        except ValueError:
            v = []
        if kind not in CLIP_KINDS or len(v) != 6 or not all(math.isfinite(x) for x in v):
            raise IsoSRError(f"--clip {text!r}: use box:CX,CY,CZ,HX,HY,HZ or plane:PX,PY,PZ,NX,NY,NZ (world units)")
        if kind == "box":
            if min(v[3:]) <= 0:
                raise IsoSRError(f"--clip {text!r}: a box's half sizes must be > 0")
            return Clip.box(v[:3], v[3:])
        return Clip.plane(v[:3], v[3:])


@dataclass(eq=False)
class Scene:
    surfaces: list
    clips: list = field(default_factory=list)
    _packed: tuple | None = field(default=None, repr=False)
    _proxy: tuple | None = field(default=None, repr=False)

    def __post_init__(self):
        if not self.surfaces:
            raise IsoSRError("nothing to render: the scene has no isosurfaces")
        if len(self.surfaces) > MAX_SURFACES or len(self.volumes) > MAX_VOLUMES:
            raise IsoSRError(f"a scene holds at most {MAX_SURFACES} isosurfaces of at most {MAX_VOLUMES} volumes "
                             f"and colour grids; this one has {len(self.surfaces)} of {len(self.volumes)}: hide some")

    @property
    def volumes(self) -> list[Volume]:
        """The distinct volumes (surfaces' and colour fields'), in order of first use."""
        out = []
        for s in self.surfaces:
            for v in (s.volume, s.color_field):
                if v is not None and not any(v is u for u in out):
                    out.append(v)
        return out

    @property
    def is_multi(self) -> bool:
        """Whether the kernels run their second compiled version (tuples padded to MAX_VOLUMES / MAX_SURFACES):
        more than one volume or isosurface."""
        return len(self.surfaces) > 1 or len(self.volumes) > 1

    @property
    def has_colors(self) -> bool:
        """Whether the surface colour varies (several surfaces, a colour field, or a colour of its own): then
        the DiffCol and IndexOB passes are worth writing."""
        return len(self.surfaces) > 1 or any(
            s.color_field is not None or not np.allclose(s.color, Shading.color, rtol=0, atol=1e-6)
            for s in self.surfaces)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """World centre (3,) and radius of the sphere around every surface's volume box."""
        corners = np.concatenate([s.volume.corners_world() for s in self.surfaces])
        centre = 0.5 * (corners.min(0) + corners.max(0))
        radius = float(np.linalg.norm(corners - centre, axis=1).max())
        return centre, max(radius, max(float(s.volume.voxel_size.max()) for s in self.surfaces))

    def diagonal(self) -> float:
        return 2.0 * self.bounding_sphere()[1]

    def meta(self) -> dict:
        """What the EXR header records of a scene beyond one isosurface: its surfaces and cut-aways."""
        if len(self.surfaces) == 1 and not self.clips:
            return {}
        return dict(surfaces=[dict(name=s.name, grid=s.volume.grid_name, iso=s.iso, index=s.index,
                                   color_grid=s.color_field.grid_name if s.color_field is not None else None)
                              for s in self.surfaces],
                    clips=[dict(kind=c.kind, world_to_local=c.world_to_local.tolist()) for c in self.clips])

    def object_index(self, surface: np.ndarray) -> np.ndarray:
        """IndexOB (H, W) float32 from the per-pixel surface numbers (-1: background, index 0)."""
        idx = np.array([0.0] + [float(s.index) for s in self.surfaces], np.float32)
        return idx[np.asarray(surface) + 1]

    def pack(self) -> tuple:
        """(vols, bricks, cells, sp, clips, lut): the scene as the kernels read it (kernels.SP_* layout)."""
        if self._packed is None:
            from . import kernels as K

            vols = self.volumes
            sp = np.zeros((len(self.surfaces), K.SP_SIZE), np.float64)
            lut = np.zeros((len(self.surfaces), K.LUT_SIZE, 3), np.float32)
            bricks, cells = [], []
            for j, s in enumerate(self.surfaces):
                v = s.volume
                l2w = v.local_to_world
                sp[j, K.SP_VOL] = next(i for i, u in enumerate(vols) if u is v)
                sp[j, K.SP_SIGN], sp[j, K.SP_ISO] = v.sign, s.iso
                sp[j, K.SP_MINV:K.SP_MINV + 9] = np.linalg.inv(l2w[:3, :3]).ravel()
                sp[j, K.SP_M:K.SP_M + 9] = l2w[:3, :3].ravel()
                sp[j, K.SP_T:K.SP_T + 3] = l2w[:3, 3]
                sp[j, K.SP_H:K.SP_H + 3] = np.asarray(v.values.shape) - 1.0
                sp[j, K.SP_COLVOL] = -1
                if s.color_field is not None:
                    c = s.color_field
                    cl2w = c.local_to_world
                    sp[j, K.SP_COLVOL] = next(i for i, u in enumerate(vols) if u is c)
                    sp[j, K.SP_CLO], sp[j, K.SP_CHI] = s.field_range()
                    sp[j, K.SP_CMINV:K.SP_CMINV + 9] = np.linalg.inv(cl2w[:3, :3]).ravel()
                    sp[j, K.SP_CT:K.SP_CT + 3] = cl2w[:3, 3]
                    lut[j] = color_lut(s.color_map, K.LUT_SIZE)
                else:
                    lut[j] = np.asarray(s.color, np.float32)
                bricks.append(v.brick_state(s.iso))
                cells.append(v.uniform_cells(s.iso))
            clips = np.zeros((len(self.clips), K.CLIP_SIZE), np.float64)
            for k, c in enumerate(self.clips):
                clips[k, 0] = K.CLIP_BOX if c.kind == "box" else K.CLIP_PLANE
                clips[k, 1:10] = c.world_to_local[:3, :3].ravel()
                clips[k, 10:13] = c.world_to_local[:3, 3]
            assert BRICK == 8   # trace() marches with the brick side as a constant
            values = [v.values for v in vols]
            if self.is_multi:
                values += [_PAD_VOLUME] * (MAX_VOLUMES - len(values))
                bricks += [_PAD_BRICKS] * (MAX_SURFACES - len(bricks))
                cells += [_PAD_CELLS] * (MAX_SURFACES - len(cells))
            self._packed = (tuple(values), tuple(bricks), tuple(cells), sp, clips, lut)
        return self._packed

    def proxy(self) -> tuple:
        """Per surface (brick state, brick size): what the cast's proxy tiles project, the march's bricks (pack)
        or a small volume's finer ones (Volume.proxy_brick)."""
        if self._proxy is None:
            proxy = []
            for s, state in zip(self.surfaces, self.pack()[1]):
                size = s.volume.proxy_brick
                proxy.append((state if size == BRICK else s.volume.brick_state(s.iso, size), size))
            self._proxy = tuple(proxy)
        return self._proxy


def as_scene(volume_or_scene, iso=None) -> Scene:
    """A Scene as given, or the one-surface scene of a volume at `iso`."""
    if isinstance(volume_or_scene, Scene):
        return volume_or_scene
    if iso is None:
        raise IsoSRError("an isovalue is needed to render a volume")
    return Scene([Surface(volume_or_scene, iso)])


@dataclass(frozen=True)
class SceneSpec:
    """A scene as the CLI and a Dask worker describe it (picklable): isosurfaces of one file's grid beyond the
    first (iso, linear RGB), cut-aways (Clip.parse's text), a colour field (another grid of the same file) with
    its map and range, and sun lights (world direction the light travels, W/m^2)."""

    surfaces: tuple = ()
    clips: tuple = ()
    color_grid: str | None = None
    color_map: str = "viridis"
    color_range: tuple | None = None
    suns: tuple = ()

    def build(self, volume: Volume, iso: float, color, path: str) -> Scene:
        """The Scene of `volume` (loaded from the VDB at `path`) at `iso`, colour `color`, and this spec."""
        from .volume import load_volume

        field = load_volume(path, self.color_grid) if self.color_grid else None
        kw = dict(color_field=field, color_map=self.color_map, color_range=self.color_range)
        surfaces = [Surface(volume, iso, color, index=1, **kw)]
        surfaces += [Surface(volume, s_iso, s_color, index=1, **kw) for s_iso, s_color in self.surfaces]
        return Scene(surfaces, [Clip.parse(c) for c in self.clips])

    def lights(self) -> tuple:
        from .shading import Light

        return tuple(Light("sun", direction=tuple(d), strength=float(e)) for d, e in self.suns)


def parse_surface(text: str) -> tuple[float, tuple]:
    """CLI --surface ISO[:R,G,B] -> (iso, linear RGB; default Shading.color)."""
    iso, _, rgb = text.partition(":")
    try:
        color = tuple(float(x) for x in rgb.split(",")) if rgb else Shading.color
        value = float(iso)
    except ValueError:
        color, value = (), math.nan
    if len(color) != 3 or not math.isfinite(value) or not all(0 <= c <= 1 for c in color):
        raise IsoSRError(f"--surface {text!r}: give ISO or ISO:R,G,B (linear colour, each 0..1)")
    return value, color


def parse_sun(text: str) -> tuple[tuple, float]:
    """CLI --sun X,Y,Z[:STRENGTH] (the world direction the light travels; W/m^2, default 1)."""
    d, _, e = text.partition(":")
    try:
        direction = tuple(float(x) for x in d.split(","))
        strength = float(e) if e else 1.0
    except ValueError:
        direction, strength = (), math.nan
    if len(direction) != 3 or not all(math.isfinite(x) for x in direction) or not any(direction) or \
            not (math.isfinite(strength) and strength >= 0):
        raise IsoSRError(f"--sun {text!r}: give X,Y,Z or X,Y,Z:STRENGTH (direction the light travels, W/m^2)")
    return direction, strength
