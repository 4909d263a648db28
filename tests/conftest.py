"""Shared fixtures: analytic shapes as real .vdb files (written and read back through the loader)."""
import math
import os
import warnings

import numpy as np
import pytest

from isosr_addon.camera import Camera, look_at
from isosr_addon.volume import import_openvdb, load_volume, volume_from_array

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.normpath(os.path.join(ROOT, "..", "shared", "volumes"))
SPHERE_R = 3.0
SPHERE_C = (0.2, -0.1, 0.3)
SPHERE_VOXEL = 0.05


BLENDER_DEPRECATION = "expected to be removed in Blender"
TRAIN_MODULE = "pytestmark = pytest.mark.train"


@pytest.fixture(autouse=True)
def no_blender_deprecations():
    """An API that Blender warns is going away (5.3 deprecates Scene.compositing_node_group and Scene.use_nodes for
    6.0) fails the test that reached it, naming the call; nodes/__init__.py's version switch is where to handle
    it. Recorded, not turned into errors: raised inside bpy such a warning surfaces as an unrelated MemoryError."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.filterwarnings("always", message=f".*{BLENDER_DEPRECATION}", category=DeprecationWarning)
        yield
    reached = []
    for w in caught:
        if issubclass(w.category, DeprecationWarning) and BLENDER_DEPRECATION in str(w.message):
            reached.append(f"{w.filename}:{w.lineno}: {w.message}")
        else:   # every other warning goes on to pytest's own report
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    if reached:
        pytest.fail("reached an API Blender deprecates: " + "; ".join(dict.fromkeys(reached)), pytrace=False)


def pytest_ignore_collect(collection_path, config):
    """A module that declares `pytestmark = pytest.mark.train` (all its tests need torch, and it may import torch
    at import time) is not imported by a run that deselects them: make test's Python 3.13 run, -m "not train",
    which has no torch. Every other run imports it, and a missing torch fails there."""
    if (config.getoption("markexpr").strip() == "not train" and collection_path.suffix == ".py"
            and collection_path.name.startswith("test_") and TRAIN_MODULE in collection_path.read_text()):
        return True
    return None


def write_level_set_sphere(path, radius=SPHERE_R, centre=SPHERE_C, voxel=SPHERE_VOXEL):
    vdb = import_openvdb()
    g = vdb.createLevelSetSphere(radius=radius, center=centre, voxelSize=voxel, halfWidth=3.0)
    g.name = "ls_sphere"
    vdb.write(path, grids=[g])
    return path


@pytest.fixture(scope="session")
def sphere_path(tmp_path_factory):
    return write_level_set_sphere(str(tmp_path_factory.mktemp("vdb") / "sphere.vdb"))


@pytest.fixture(scope="session")
def sphere(sphere_path):
    return load_volume(sphere_path)


def camera_towards(target, direction, distance, width=64, height=64, fov_deg=40.0, clip_start=1e-3,
                   clip_end=1e6, **kw):
    """A camera `distance` away from `target` along `direction`, looking at it."""
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    pos = np.asarray(target, float) + distance * d
    cam = Camera(matrix_world=look_at(pos, target), width=width, height=height, clip_start=clip_start,
                 clip_end=clip_end, **kw)
    return cam.with_fov(math.radians(fov_deg))


def block_volume(shape, boxes, voxel=1.0):
    """A binary fog volume (1 inside the index boxes [lo, hi) given, 0 elsewhere); iso 0.5 puts the surface
    exactly half a voxel outside the last inside voxel."""
    v = np.zeros(shape, np.float32)
    for lo, hi in boxes:
        v[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = 1.0
    return volume_from_array(v, np.diag([voxel, voxel, voxel, 1.0]))


def compositor_tree(bpy, scene):
    """A new compositor tree with one Image output, set as the scene's compositor (through the add-on's one
    version switch: Scene.compositing_node_group is deprecated in 5.3)."""
    import importlib

    import_addon()
    tree = bpy.data.node_groups.new("comp", "CompositorNodeTree")
    tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    importlib.import_module("isosr.nodes").set_scene_compositor(scene, tree)
    return tree


def render_composite(bpy, scene, path, width, height):
    """Render the scene's compositor to a 32-bit EXR at width x height; its channels (read_exr)."""
    from isosr_addon.exr import read_exr

    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.filepath = path
    bpy.ops.render.render(write_still=True)
    return read_exr(path)[0]


def import_addon():
    """The repository as the Blender add-on package `isosr` (as Blender imports an extension), not yet registered."""
    import importlib.util
    import sys

    if "isosr" in sys.modules:
        return sys.modules["isosr"]
    spec = importlib.util.spec_from_file_location("isosr", os.path.join(ROOT, "__init__.py"),
                                                  submodule_search_locations=[ROOT])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["isosr"] = mod
    # The add-on imports the core as `isosr.isosr_addon`; alias it to the `isosr_addon` the tests use, so there
    # is one copy of each module (one IsoSRError) and numba's disk cache never records a second module name
    # for the same kernels file (a cache written under one name cannot be loaded under the other).
    import pkgutil

    import isosr_addon
    for info in pkgutil.iter_modules(isosr_addon.__path__):
        if not info.ispkg and info.name != "__main__":
            importlib.import_module(f"isosr_addon.{info.name}")
    for name in [n for n in sys.modules if n == "isosr_addon" or n.startswith("isosr_addon.")]:
        sys.modules["isosr." + name] = sys.modules[name]
    spec.loader.exec_module(mod)
    return mod
