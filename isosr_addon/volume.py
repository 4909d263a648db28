"""OpenVDB volumes as dense, padded float32 arrays with their exact index-to-world transform.

Conventions (used by every path):
- Index space is OpenVDB's: voxel (i, j, k) holds the value at index point (i, j, k); world = M @ (i, j, k, 1).
- `Volume.values[a, b, c]` is voxel `index_origin + (a, b, c)`; the array covers the active bounding box plus
  `PAD` voxels of background on every side, so the isosurface closes against the background and trilinear
  sampling is defined on the whole marched box.
- Inside the isosurface is `value >= iso` ("above", fog volumes) or `value <= iso` ("below", level sets).
  The signed field `g = sign * (value - iso)` with `sign = -1` (above) or `+1` (below) is <= 0 inside and
  its gradient points outward.
- Non-finite voxels (NaN/Inf) are replaced by the grid's background value; `nonfinite_count` says how many.
"""
from __future__ import annotations

import glob
import importlib.util
import os
import sys
from dataclasses import dataclass, field, replace

import numpy as np

from .atomic import atomic_write
from .errors import IsoSRError

PAD = 1
BRICK = 8
# The cast's proxy (raycast.proxy_tiles) projects bricks of PROXY_BRICK^3 cells where a volume has at most
# PROXY_FINE_BRICKS of them, else the march's: finer bricks bound a small volume's surface more tightly in the
# frame, at a cost per brick that a large volume's count would not repay.
PROXY_BRICK = 4
PROXY_FINE_BRICKS = 1 << 16
# A dense copy beyond this many voxels (2 GiB of float32) is refused rather than swapping the machine.
MAX_DENSE_VOXELS = 512 * 1024 * 1024
SCALAR_GRID_TYPES = ("FloatGrid", "DoubleGrid", "Int32Grid", "Int64Grid")
VDB_MAGIC = b" BDV"


def import_openvdb():
    """The `openvdb` module: importable inside Blender, or found inside the bpy wheel's bundled Python."""
    try:
        import openvdb  # noqa: F401  (inside a real Blender it is on sys.path)
        return openvdb
    except ImportError:
        pass
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise IsoSRError("cannot find OpenVDB: install the bpy wheel (pip install bpy==5.0.1 on Python 3.11, "
                         "bpy==5.3.1 on 3.13) or run inside Blender")
    bpy_dir = os.path.dirname(spec.origin)
    found = sorted(glob.glob(os.path.join(bpy_dir, "*", "python", "lib", "python3.*", "site-packages")))
    for site in found:
        if glob.glob(os.path.join(site, "openvdb*")):
            if site not in sys.path:
                sys.path.append(site)
            import openvdb
            return openvdb
    raise IsoSRError(f"the bpy wheel at {bpy_dir} carries no openvdb module; reinstall it (bpy==5.0.1 on Python "
                     "3.11, bpy==5.3.1 on 3.13)")


@dataclass
class Volume:
    """A scalar grid as a dense array. values: (nx, ny, nz) float32, raw grid values; transforms: (4, 4) float64."""

    values: np.ndarray
    index_to_world: np.ndarray
    index_origin: np.ndarray  # (3,) int64: VDB index of values[0, 0, 0]
    background: float
    grid_class: str = "fog volume"
    inside: str = "above"
    grid_name: str = "density"
    path: str = ""
    active_bbox: tuple = ((0, 0, 0), (0, 0, 0))  # VDB index (min, max), inclusive
    nonfinite_count: int = 0
    # A Blender object's matrix_world, already folded into index_to_world (identity outside Blender); the Cycles
    # route places its Volume-to-Mesh helper with it.
    object_matrix: np.ndarray = field(default_factory=lambda: np.eye(4))
    _bricks: tuple | None = field(default=None, repr=False)
    _proxy_bricks: tuple | None = field(default=None, repr=False)   # bricks(PROXY_BRICK), computed on first use
    # uniform_cells per (isovalue, sign); not copied by dataclasses.replace, so new values never meet old bits
    _cells: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def sign(self) -> float:
        """Factor of the signed field g = sign * (value - iso), <= 0 inside."""
        return -1.0 if self.inside == "above" else 1.0

    @property
    def local_to_world(self) -> np.ndarray:
        """(4, 4) float64: array index (a, b, c) -> world."""
        shift = np.eye(4)
        shift[:3, 3] = self.index_origin
        return self.index_to_world @ shift

    @property
    def voxel_size(self) -> np.ndarray:
        """(3,) float64 world length of one voxel step along each index axis."""
        return np.linalg.norm(self.index_to_world[:3, :3], axis=0)

    def corners_world(self) -> np.ndarray:
        """(8, 3) float64 world corners of the active bounding box (voxel centres)."""
        lo, hi = np.asarray(self.active_bbox[0], float), np.asarray(self.active_bbox[1], float)
        c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return c @ self.index_to_world[:3, :3].T + self.index_to_world[:3, 3]

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """World centre (3,) and radius of the sphere around the active bounding box."""
        c = self.corners_world()
        centre = 0.5 * (c.min(0) + c.max(0))
        radius = float(np.linalg.norm(c - centre, axis=1).max())
        return centre, max(radius, float(self.voxel_size.max()))

    def diagonal(self) -> float:
        """World length of the active bounding box's diagonal (the AO radius is a fraction of it)."""
        return 2.0 * self.bounding_sphere()[1]

    def value_range(self) -> tuple[float, float]:
        """Min and max over the active bounding box (background padding excluded)."""
        core = self.values[PAD:-PAD, PAD:-PAD, PAD:-PAD]
        return float(core.min()), float(core.max())

    def bricks(self, size: int = BRICK) -> tuple[np.ndarray, np.ndarray]:
        """Per-brick min and max of the trilinear field, (bx, by, bz) float32 each; brick b covers the cells
        [b*size, (b+1)*size) of the array, so its range bounds every trilinear sample inside it. size: BRICK (the
        march's) or PROXY_BRICK, each computed once."""
        if size == BRICK:
            if self._bricks is None:
                self._bricks = _brick_minmax(self.values, BRICK)
            return self._bricks
        assert size == PROXY_BRICK, size
        if self._proxy_bricks is None:
            self._proxy_bricks = _brick_minmax(self.values, PROXY_BRICK)
        return self._proxy_bricks

    @property
    def proxy_brick(self) -> int:
        """The side in cells of the bricks the cast's proxy tiles project (PROXY_FINE_BRICKS)."""
        fine = int(np.prod(_brick_counts(self.values.shape, PROXY_BRICK)))
        return PROXY_BRICK if fine <= PROXY_FINE_BRICKS else BRICK

    def brick_state(self, iso: float, size: int = BRICK) -> np.ndarray:
        """(bx, by, bz) int8 per brick of size^3 cells: +1 all outside, -1 all inside, 0 the isosurface may cross
        it."""
        bmin, bmax = self.bricks(size)
        g_lo = np.minimum(self.sign * (bmin - iso), self.sign * (bmax - iso))
        g_hi = np.maximum(self.sign * (bmin - iso), self.sign * (bmax - iso))
        state = np.zeros(bmin.shape, np.int8)
        state[g_lo > 0] = 1
        state[g_hi <= 0] = -1
        return state

    def placed(self, matrix: np.ndarray) -> "Volume":
        """This grid moved by a (4, 4) object matrix (Blender's matrix_world): a new placement sharing the values,
        brick ranges and cell bits, which depend on the values only (a moving object is placed every frame)."""
        m = np.asarray(matrix, np.float64)
        out = replace(self, index_to_world=m @ self.index_to_world, object_matrix=m, _bricks=self.bricks(),
                      _proxy_bricks=self._proxy_bricks)
        out._cells = self._cells
        return out

    def uniform_cells(self, iso: float) -> np.ndarray:
        """(nx - 1, ny - 1, ceil((nz - 1) / 8)) uint8 bits, one per trilinear cell (bit k & 7 of byte k >> 3 along
        the last axis): set where the cell's 8 corner voxels lie on one side of the isovalue, so no crossing lies
        inside it. 1/32 of the float32 volume's memory; the last few isovalues are kept."""
        from .kernels import uniform_cells_kernel

        key = (float(iso), self.sign)
        if key not in self._cells:
            nx, ny, nz = self.values.shape
            bits = np.zeros((max(nx - 1, 1), max(ny - 1, 1), max(-(-(nz - 1) // 8), 1)), np.uint8)
            uniform_cells_kernel(self.values, self.sign, key[0], bits)
            while len(self._cells) >= 4:
                self._cells.pop(next(iter(self._cells)))
            self._cells[key] = bits
        return self._cells[key]


def suggest_isovalue(volume: Volume) -> float:
    """A starting isovalue: 0 for a level set (its surface), else the Otsu threshold (256 bins) over the voxels
    that differ from the background."""
    if volume.grid_class == "level set":
        return 0.0
    vals = volume.values[volume.values != volume.background]
    if vals.size == 0:
        return float(volume.background)
    hist, edges = np.histogram(vals, bins=256)
    p = hist / hist.sum()
    w0 = np.cumsum(p)
    mids = 0.5 * (edges[:-1] + edges[1:])
    mu = np.cumsum(p * mids)
    between = (mu[-1] * w0 - mu) ** 2 / np.maximum(w0 * (1 - w0), 1e-12)
    return float(mids[int(np.argmax(between))])


def _brick_counts(shape, b: int) -> list[int]:
    """Bricks of b^3 cells per axis of an array of this shape (the last may be partial)."""
    return [max(1, -(-(n - 1) // b)) for n in shape]


def _brick_minmax(values: np.ndarray, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Per brick of b^3 trilinear cells, the min and max of the voxels those cells touch: brick k of an axis
    covers cells [k b, (k + 1) b), so voxels [k b, k b + b] (one shared with the next brick). The first axis is
    reduced in slabs of b + 1 voxel planes, so no full-size temporary is made (peak ~1/8 of the volume on top)."""
    nb = _brick_counts(values.shape, b)

    def reduce(red, fill):
        out = np.stack([red(values[k * b:k * b + b + 1], axis=0) for k in range(nb[0])])
        for axis in (1, 2):
            pad = [(0, 0)] * 3
            pad[axis] = (0, nb[axis] * b + 1 - out.shape[axis])
            o = np.moveaxis(np.pad(out, pad, constant_values=fill), axis, 0)
            inner = red(o[:nb[axis] * b].reshape(nb[axis], b, *o.shape[1:]), axis=1)
            out = np.moveaxis(red(np.stack([inner, o[b::b][:nb[axis]]]), axis=0), 0, axis)
        return np.ascontiguousarray(out, np.float32)

    return reduce(np.min, np.inf), reduce(np.max, -np.inf)


def volume_from_array(values, index_to_world=None, background: float = 0.0, grid_class: str = "fog volume",
                      inside: str | None = None, index_origin=(0, 0, 0), grid_name: str = "density",
                      path: str = "", padded: bool = False) -> Volume:
    """A Volume from a dense (nx, ny, nz) array of voxel values whose [0,0,0] is VDB index `index_origin`.
    padded=True: `values` already carries the PAD shell of background and is the caller's to give away (it is
    used, and its non-finite voxels replaced, in place)."""
    values = np.asarray(values, np.float32)
    if values.ndim != 3 or min(values.shape) < 1:
        raise IsoSRError(f"volume values must be a 3D array, got shape {values.shape}")
    m = np.eye(4) if index_to_world is None else np.asarray(index_to_world, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:3, :3])) == 0.0:
        raise IsoSRError("the index-to-world transform must be a finite, invertible 4x4 matrix")
    if not np.isfinite(background):
        raise IsoSRError("the grid's background value is not finite")
    if padded:   # the caller's to give away: non-finite voxels replaced in place, slab by slab (no full mask)
        nonfinite = 0
        for a in range(values.shape[0]):
            bad = ~np.isfinite(values[a])
            if bad.any():
                nonfinite += int(bad.sum())
                values[a][bad] = np.float32(background)
    else:
        bad = ~np.isfinite(values)
        nonfinite = int(bad.sum())
        if nonfinite:
            values = np.where(bad, np.float32(background), values)
        del bad
    if inside is None:
        inside = "below" if grid_class == "level set" else "above"
    if inside not in ("above", "below"):
        raise IsoSRError(f"inside must be 'above' (value >= iso) or 'below' (value <= iso), got {inside!r}")
    if not padded:
        values = np.pad(values, PAD, constant_values=np.float32(background))
    origin = np.asarray(index_origin, np.int64)
    bbox = (tuple(int(x) for x in origin), tuple(int(x) for x in origin + np.array(values.shape) - 2 * PAD - 1))
    return Volume(values=np.ascontiguousarray(values), index_to_world=m, index_origin=origin - PAD,
                  background=float(background), grid_class=grid_class, inside=inside, grid_name=grid_name,
                  path=path, active_bbox=bbox, nonfinite_count=nonfinite)


def _transform_matrix(transform) -> np.ndarray:
    """(4, 4) float64 index-to-world matrix of a linear OpenVDB transform, checked on a probe point."""
    if not transform.isLinear:
        raise IsoSRError(f"the grid's transform ({transform.typeName}) is not linear (frustum grids are not "
                         "supported); resample it to a linear transform first")
    o = np.array(transform.indexToWorld((0.0, 0.0, 0.0)))
    m = np.eye(4)
    for a in range(3):
        e = [0.0, 0.0, 0.0]
        e[a] = 1.0
        m[:3, a] = np.array(transform.indexToWorld(tuple(e))) - o
    m[:3, 3] = o
    probe = np.array([3.5, -7.25, 11.0])
    if not np.allclose(m[:3, :3] @ probe + o, transform.indexToWorld(tuple(probe)), rtol=1e-9, atol=1e-9):
        raise IsoSRError(f"the grid's transform ({transform.typeName}) is not affine")
    return m


def list_grids(path: str) -> list[tuple[str, str, str]]:
    """(name, value type, grid class) of every grid in a .vdb file, without reading voxels."""
    vdb = import_openvdb()
    _check_vdb_file(path)
    try:
        metas = vdb.readAllGridMetadata(path)
    except Exception as exc:  # the module raises OSError/RuntimeError with its own text
        raise IsoSRError(f"cannot read {path}: {exc}") from None
    return [(m.name, type(m).__name__, m.gridClass) for m in metas]


def _check_vdb_file(path: str) -> None:
    if not os.path.exists(path):
        raise IsoSRError(f"volume file not found: {path}")
    if os.path.isdir(path):
        raise IsoSRError(f"{path} is a folder; give the path of a .vdb file")
    with open(path, "rb") as f:
        head = f.read(4)
    if head != VDB_MAGIC:
        raise IsoSRError(f"{path} is not an OpenVDB file (wrong magic number); export the volume as .vdb")


def _return_freed_memory() -> None:
    """Hand the freed VDB tree back to the OS (glibc keeps freed heap memory otherwise, and the dense arrays
    allocated next would come on top of it); a no-op where malloc_trim does not exist."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def load_volume(path: str, grid: str | None = None, inside: str | None = None) -> Volume:
    """Load one scalar grid of a .vdb file (default: the first float grid) as a dense padded Volume."""
    vdb = import_openvdb()
    grids = list_grids(path)
    if not grids:
        raise IsoSRError(f"{path} holds no grids")
    names = ", ".join(f"{n} ({t})" for n, t, _ in grids)
    if grid is None:
        floats = [n for n, t, _ in grids if t in ("FloatGrid", "DoubleGrid")]
        if not floats:
            raise IsoSRError(f"{path} has no float grid; its grids are: {names}")
        grid = floats[0]
    match = [g for g in grids if g[0] == grid]
    if not match:
        raise IsoSRError(f"{path} has no grid named {grid!r}; its grids are: {names}")
    if match[0][1] not in SCALAR_GRID_TYPES:
        scalars = [n for n, t, _ in grids if t in SCALAR_GRID_TYPES]
        hint = f"choose a scalar grid: {', '.join(scalars)}" if scalars else "the file has no scalar grid"
        raise IsoSRError(f"grid {grid!r} in {path} is a {match[0][1]}, not a scalar grid; {hint}")
    try:
        g = vdb.read(path, grid)
    except Exception as exc:
        raise IsoSRError(f"cannot read grid {grid!r} from {path}: {exc}") from None
    if g.activeVoxelCount() == 0:
        raise IsoSRError(f"grid {grid!r} in {path} is empty (no active voxels); nothing to render")
    lo, hi = (np.array(c, np.int64) for c in g.evalActiveVoxelBoundingBox())
    shape = hi - lo + 1
    if int(np.prod(shape)) > MAX_DENSE_VOXELS:
        need = 2 * 4 * int(np.prod(shape)) / 2 ** 30   # preparation peaks near 2x the dense float32 copy
        raise IsoSRError(f"grid {grid!r} spans {shape.tolist()} voxels (preparing it would take about {need:.1f} "
                         f"GiB), more than this renderer holds densely ({MAX_DENSE_VOXELS} voxels, "
                         f"{2 * 4 * MAX_DENSE_VOXELS / 2 ** 30:.0f} GiB); crop or resample the volume")
    matrix = _transform_matrix(g.transform)
    background, grid_class = float(g.background), g.gridClass or "fog volume"
    dtype = np.float64 if match[0][1] == "DoubleGrid" else np.float32
    # copied straight into the padded array (one dense allocation), the pad shell then set to the background
    padded = np.full(tuple(int(s) + 2 * PAD for s in shape), background, dtype)
    g.copyToArray(padded, ijk=tuple(int(x) - PAD for x in lo))
    del g   # the tree is not needed any more: the peak is the dense copy, not both
    _return_freed_memory()
    for a in range(3):
        idx = [slice(None)] * 3
        idx[a] = slice(0, PAD)
        padded[tuple(idx)] = background
        idx[a] = slice(-PAD, None)
        padded[tuple(idx)] = background
    return volume_from_array(padded, matrix, background, grid_class, inside, lo, grid, os.path.abspath(path),
                             padded=True)


def save_vdb(path: str, values, index_to_world=None, background: float = 0.0, grid_class: str = "fog volume",
             grid_name: str = "density", index_origin=(0, 0, 0)) -> None:
    """Write a dense (nx, ny, nz) array as a one-grid .vdb (for tests and synthetic shapes); atomic."""
    vdb = import_openvdb()
    m = np.eye(4) if index_to_world is None else np.asarray(index_to_world, np.float64)
    g = vdb.FloatGrid(float(background))
    g.copyFromArray(np.ascontiguousarray(values, np.float32), ijk=tuple(int(x) for x in index_origin))
    g.transform = vdb.createLinearTransform(m.T.tolist())  # openvdb takes the row-vector (transposed) matrix
    g.name = grid_name
    g.gridClass = grid_class
    with atomic_write(path, ".vdb") as tmp:
        vdb.write(tmp, grids=[g])
