"""Perspective cameras defined exactly as Blender defines them, orbit paths and JSON camera-path files.

Conventions (the one definition every path uses):
- `matrix_world` is camera-to-world (Blender's `Object.matrix_world`); the camera looks down its local -Z with +Y up.
  Scale in the matrix is ignored, as in Blender.
- Intrinsics are Blender's: `lens` (mm), `sensor_width`/`sensor_height` (mm), `sensor_fit` AUTO | HORIZONTAL |
  VERTICAL (AUTO fits `sensor_width` to the larger image side), `shift_x`/`shift_y` in units of the fitted side,
  square pixels. Field of view is measured along the fitted side.
- Pixel coordinates are Blender's raster coordinates: origin at the image's bottom-left corner, x right, y up,
  pixel centres at half-integers. Arrays are stored top row first (as PNG/EXR scanlines): array row r holds
  y = height - r - 0.5.
- Camera space is Blender's: x right, y up, z towards the viewer; depth is the distance along the view axis
  (-z) in world units, as in Cycles' Depth pass.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .atomic import write_json_atomic
from .errors import IsoSRError

SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")
MAX_SIDE = 16384   # pixels per image side (as --size)
CAMERA_PATH_FORMAT = "isosr-camera-path"


@dataclass(frozen=True)
class Camera:
    """A Blender perspective camera at one frame; matrix_world (4, 4) float64, lengths in world units."""

    matrix_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    width: int = 1920
    height: int = 1080
    lens: float = 50.0
    sensor_width: float = 36.0
    sensor_height: float = 24.0
    sensor_fit: str = "AUTO"
    shift_x: float = 0.0
    shift_y: float = 0.0
    clip_start: float = 0.1
    clip_end: float = 1000.0

    def __post_init__(self):
        m = np.array(self.matrix_world, np.float64, order="C")
        object.__setattr__(self, "matrix_world", m)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise IsoSRError("camera matrix_world must be a finite 4x4 matrix")
        if abs(np.linalg.det(m[:3, :3])) < 1e-300:
            raise IsoSRError("camera matrix_world is singular (zero scale)")
        r = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or np.linalg.det(r) < 0 or np.any(m[3] != (0, 0, 0, 1)):
            raise IsoSRError("camera matrix_world must be a rotation with a position (scale allowed; no shear, "
                             "mirroring or projection row)")
        if not (1 <= int(self.width) <= MAX_SIDE and 1 <= int(self.height) <= MAX_SIDE):
            raise IsoSRError(f"image size must be from 1x1 to {MAX_SIDE}x{MAX_SIDE}, got {self.width}x{self.height}")
        for name in ("shift_x", "shift_y"):
            if not math.isfinite(getattr(self, name)):
                raise IsoSRError(f"camera {name} must be a finite number, got {getattr(self, name)}")
        if self.sensor_fit not in SENSOR_FITS:
            raise IsoSRError(f"sensor_fit must be one of {', '.join(SENSOR_FITS)}, got {self.sensor_fit!r}")
        for name in ("lens", "sensor_width", "sensor_height"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise IsoSRError(f"camera {name} must be a positive number, got {v}")
        if not (0 < self.clip_start < self.clip_end and math.isfinite(self.clip_end)):
            raise IsoSRError(f"camera clipping must satisfy 0 < clip_start < clip_end, got "
                             f"{self.clip_start}, {self.clip_end}")

    # --- intrinsics -------------------------------------------------------------------------------------
    def fit(self) -> tuple[str, float, int]:
        """(fitted axis 'HORIZONTAL'|'VERTICAL', sensor size in mm along it, image side in pixels along it)."""
        if self.sensor_fit == "AUTO":
            axis = "HORIZONTAL" if self.width >= self.height else "VERTICAL"
            return axis, self.sensor_width, max(self.width, self.height)
        if self.sensor_fit == "HORIZONTAL":
            return "HORIZONTAL", self.sensor_width, self.width
        return "VERTICAL", self.sensor_height, self.height

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels)."""
        _, sensor, side = self.fit()
        return self.lens / sensor * side

    @property
    def principal_point(self) -> tuple[float, float]:
        """Raster position (x, y up) of the optical axis, shifts included."""
        _, _, side = self.fit()
        return 0.5 * self.width - self.shift_x * side, 0.5 * self.height - self.shift_y * side

    @property
    def fov(self) -> float:
        """Field of view in radians along the fitted side (Blender's `Camera.angle`)."""
        _, sensor, _ = self.fit()
        return 2.0 * math.atan(0.5 * sensor / self.lens)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) orthonormal camera-to-world rotation (matrix scale removed)."""
        r = self.matrix_world[:3, :3]
        # C order whatever the matrix came as (Blender's matrices arrive transposed): the kernels compile per layout
        return np.ascontiguousarray(r / np.linalg.norm(r, axis=0))

    @property
    def position(self) -> np.ndarray:
        return self.matrix_world[:3, 3].copy()

    def with_size(self, width: int, height: int) -> "Camera":
        return replace(self, width=int(width), height=int(height))

    # --- projection ---------------------------------------------------------------------------------------
    def pixel_directions(self) -> np.ndarray:
        """(H, W, 3) float64 world directions through pixel centres, scaled so the view-axis component is 1
        (a point at depth z along the ray is position + z * direction). Rows top first."""
        cx, cy = self.principal_point
        f = self.focal_px
        x = (np.arange(self.width) + 0.5 - cx) / f
        y = (self.height - np.arange(self.height) - 0.5 - cy) / f
        d = np.stack(np.broadcast_arrays(x[None, :], y[:, None], -np.ones((1, 1))), -1)
        return d @ self.rotation.T

    def view_depth(self, point) -> float:
        """Depth of a world point (3,) along the view axis (the Depth pass's convention; negative behind)."""
        return float(-(np.asarray(point, np.float64) - self.position) @ self.rotation[:, 2])

    def points_at_depth(self, depth: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 world points at view-axis `depth` (H, W) along each pixel's ray where `hit` (H, W)
        bool, 0 elsewhere (the Position pass of passes.GBuffer)."""
        from .kernels import points_at_depth_kernel

        out = np.empty(np.shape(depth) + (3,), np.float32)
        cx, cy = self.principal_point
        points_at_depth_kernel(np.ascontiguousarray(depth, np.float32), np.ascontiguousarray(hit, np.bool_),
                               np.ascontiguousarray(self.rotation, np.float64), np.asarray(self.position, np.float64),
                               float(self.focal_px), float(cx), float(cy), out)
        return out

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> raster positions (..., 2) (x right, y up) and depth (...,) along the view
        axis; points at depth <= 0 get raster positions of NaN-free zeros and depth <= 0 (callers check)."""
        p = (np.asarray(points, np.float64) - self.position) @ self.rotation
        depth = -p[..., 2]
        safe = np.where(depth > 0, depth, 1.0)
        cx, cy = self.principal_point
        f = self.focal_px
        xy = np.stack([cx + f * p[..., 0] / safe, cy + f * p[..., 1] / safe], -1)
        xy[depth <= 0] = 0.0
        return xy, depth

    # --- (de)serialisation -----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["matrix_world"] = self.matrix_world.tolist()
        d["fov_deg"] = math.degrees(self.fov)
        return d

    @classmethod
    def from_dict(cls, d: dict, width: int | None = None, height: int | None = None) -> "Camera":
        known = {k: d[k] for k in ("lens", "sensor_width", "sensor_height", "sensor_fit", "shift_x", "shift_y",
                                   "clip_start", "clip_end") if k in d}
        if "matrix_world" not in d:
            raise IsoSRError("a camera entry needs 'matrix_world' (4x4 camera-to-world, rows)")
        w = width if width is not None else d.get("width")
        h = height if height is not None else d.get("height")
        if w is None or h is None:
            raise IsoSRError("the camera has no image size: give --size WxH or 'width'/'height' in the file")
        cam = cls(matrix_world=np.array(d["matrix_world"], np.float64), width=int(w), height=int(h), **known)
        if "fov_deg" in d and "lens" not in d:
            cam = cam.with_fov(math.radians(float(d["fov_deg"])))
        return cam

    def crop(self, x0: int, y0: int, width: int, height: int, scale: float = 1.0) -> "Camera":
        """The camera that sees exactly the window of this image at column x0, row y0 (rows top first) of
        width x height pixels, rendered `scale` times finer (shift and lens adjusted; used for training crops
        and tiles)."""
        if width < 1 or height < 1 or not scale > 0:
            raise IsoSRError(f"crop window must be at least 1x1 with a positive scale, got {width}x{height}, {scale}")
        cx, cy = self.principal_point
        w, h = int(round(width * scale)), int(round(height * scale))
        f = self.focal_px * w / width
        # principal point in the window's raster (x right, y up), then in the window's own fit
        cx_new = (cx - x0) * w / width
        cy_new = (cy - (self.height - y0 - height)) * h / height
        # HORIZONTAL fit: lens and both shifts are in units of the window's width
        return replace(self, width=w, height=h, sensor_fit="HORIZONTAL", lens=f * self.sensor_width / w,
                       shift_x=(0.5 * w - cx_new) / w, shift_y=(0.5 * h - cy_new) / w)

    def with_fov(self, fov: float) -> "Camera":
        """The same camera with `lens` set so the field of view along the fitted side is `fov` radians."""
        if not (0 < fov < math.pi):
            raise IsoSRError(f"field of view must be between 0 and 180 degrees, got {math.degrees(fov):.3g}")
        _, sensor, _ = self.fit()
        return replace(self, lens=0.5 * sensor / math.tan(0.5 * fov))


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world matrix at `position` looking at `target` (Blender: -Z forward, +Y up)."""
    position = np.asarray(position, np.float64)
    forward = np.asarray(target, np.float64) - position
    n = np.linalg.norm(forward)
    if not n > 0:
        raise IsoSRError("camera position and target coincide")
    forward /= n
    up = np.asarray(up, np.float64)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`: any perpendicular will do
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, -forward, position
    return m


def orbit_path(centre, radius: float, frames: int, width: int, height: int, azimuth_start: float = 0.0,
               azimuth_end: float = 360.0, elevation: float = 20.0, distance: float | None = None,
               fov_deg: float = 40.0) -> list[Camera]:
    """Cameras on a circle around the bounding sphere (world +Z up), angles in degrees, distance in bounding
    radii (None: the sphere just fills the narrower image side). A full turn does not repeat its first frame."""
    if frames < 1:
        raise IsoSRError(f"--frames must be at least 1, got {frames}")
    if not (radius > 0 and math.isfinite(radius)):
        raise IsoSRError("the volume's bounding radius is not a positive number")
    base = Camera(width=width, height=height).with_fov(math.radians(fov_deg))
    if distance is None:
        f = base.focal_px
        half_narrow = math.atan(0.5 * min(width, height) / f)
        distance = 1.05 / math.sin(half_narrow)
    if not distance > 0:
        raise IsoSRError(f"orbit distance must be positive (in bounding radii), got {distance}")
    dist = distance * radius
    full_turn = math.isclose(abs(azimuth_end - azimuth_start) % 360.0, 0.0) and azimuth_end != azimuth_start
    steps = frames if full_turn else max(frames - 1, 1)
    # Clipping scaled with the scene so huge and tiny voxel sizes frame the same way.
    clip_start = max(1e-6 * dist, min(1e-3 * radius, 0.5 * max(dist - radius, 1e-6 * dist)))
    clip_end = 10.0 * (dist + radius)
    el = math.radians(elevation)
    centre = np.asarray(centre, np.float64)
    cams = []
    for i in range(frames):
        az = math.radians(azimuth_start + (azimuth_end - azimuth_start) * (i / steps if frames > 1 else 0.0))
        pos = centre + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(replace(base, matrix_world=look_at(pos, centre), clip_start=clip_start, clip_end=clip_end))
    return cams


def save_camera_path(path: str, cameras: list[Camera], first_frame: int = 1) -> None:
    """Write cameras as a JSON camera-path file (atomic), re-usable with `load_camera_path`."""
    doc = {"format": CAMERA_PATH_FORMAT, "version": 1,
           "width": cameras[0].width, "height": cameras[0].height,
           "frames": [dict(frame=first_frame + i, **c.to_dict()) for i, c in enumerate(cameras)]}
    write_json_atomic(path, doc)


def load_camera_path(path: str, width: int | None = None, height: int | None = None) -> list[Camera]:
    """Cameras of a JSON camera-path file: {"width", "height", "frames": [{"matrix_world": 4x4 rows,
    "lens" or "fov_deg", optional sensor_*, shift_*, clip_*}, ...]}; `width`/`height` override the file's."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise IsoSRError(f"camera file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise IsoSRError(f"camera file {path} is not valid JSON: {exc}") from None
    frames = doc.get("frames") if isinstance(doc, dict) else None
    if not isinstance(frames, list) or not frames:
        raise IsoSRError(f"camera file {path} needs a non-empty 'frames' list")
    w = width if width is not None else doc.get("width")
    h = height if height is not None else doc.get("height")
    cams = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict):
            raise IsoSRError(f"camera file {path}, frame entry {i}: expected an object with 'matrix_world', "
                             f"got {type(fr).__name__}")
        try:
            cams.append(Camera.from_dict(fr, fr.get("width", w) if width is None else w,
                                         fr.get("height", h) if height is None else h))
        except IsoSRError as exc:
            raise IsoSRError(f"camera file {path}, frame entry {i}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise IsoSRError(f"camera file {path}, frame entry {i}: bad value ({exc})") from None
    return cams
