"""`make extension`: download the bundled wheels, build per-platform extension zips with Blender's own tool,
validate them and check that each zip holds exactly its platform's wheels (the tool drops wheels silently).

Wheels: onnxruntime, OpenEXR, numba, llvmlite at requirements.txt's pins, for cp311 (Blender 5.0) and cp313
(Blender 5.1+) on linux-x64, windows-x64, macos-arm64; numpy comes with Blender. Downloads are cached in
~/.cache/isosr/wheels; zips go to dist/. The zips are built from a staging copy of the source (wheels and the
synced manifest added there): the checkout is only read, unless --update-manifest asks to rewrite its manifest.
"""
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("onnxruntime", "OpenEXR", "numba", "llvmlite")
PYTHONS = ("311", "313")
# Blender platform -> pip --platform tags accepted for it
PLATFORMS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_14_0_arm64", "macosx_13_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"),
}
WHEEL_TAG = {"linux-x64": "x86_64", "windows-x64": "win_amd64", "macos-arm64": "arm64"}
CACHE = os.path.join(os.path.expanduser("~/.cache/isosr"), "wheels")


def pins() -> dict:
    out = {}
    for line in open(os.path.join(ROOT, "requirements.txt")):
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^\s#]+)", line.strip())
        if m:
            out[m.group(1).lower()] = m.group(2)
    return out


def download() -> list[str]:
    os.makedirs(CACHE, exist_ok=True)
    p = pins()
    reqs = [f"{name}=={p[name.lower()]}" for name in PACKAGES]
    for py in PYTHONS:
        for tags in PLATFORMS.values():
            cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--no-deps",
                   "--python-version", py, "--implementation", "cp", "--abi", f"cp{py}", "-d", CACHE]
            for t in tags:
                cmd += ["--platform", t]
            subprocess.run(cmd + reqs, check=True)
    want = {(n.lower(), p[n.lower()]) for n in PACKAGES}
    files = []
    for f in sorted(os.listdir(CACHE)):
        name, version = f.split("-")[:2]
        if f.endswith(".whl") and (name.lower(), version) in want and any(f"cp{py}-cp{py}" in f for py in PYTHONS):
            files.append(f)
    return files


def wheel_platform(fname: str) -> str:
    return next(p for p, tag in WHEEL_TAG.items() if fname.endswith(f"{tag}.whl"))


def sync_manifest(files: list[str], root: str = ROOT) -> bool:
    """The manifest's `wheels` list = the downloaded files (rewritten when the pins change); whether it changed."""
    path = os.path.join(root, "blender_manifest.toml")
    text = open(path).read()
    block = "wheels = [\n" + "".join(f'  "./wheels/{f}",\n' for f in files) + "]\n"
    new = re.sub(r"wheels = \[\n(?:  \"[^\"]+\",\n)*\]\n", block, text)
    if new != text:
        open(path, "w").write(new)
    return new != text


# what the zip never holds (the manifest's paths_exclude_pattern says the same to Blender's tool): not copied to
# the staging folder either
STAGE_IGNORE = shutil.ignore_patterns(".git", ".venv*", "out", "dist", "wheels", "__pycache__", "*.egg-info",
                                      ".pytest_cache", "tests", ".ci")


def blender_ext() -> str:
    spec = importlib.util.find_spec("bpy")
    base = os.path.dirname(spec.origin)
    for version in sorted(os.listdir(base)):
        cand = os.path.join(base, version, "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
        if os.path.exists(cand):
            return cand
    raise SystemExit("extension: Blender's blender_ext.py was not found next to the bpy module")


def build(files: list[str], out_dir: str) -> list[str]:
    """Zips built from a staging copy of the source (with the wheels and the synced manifest), so a build never
    writes into the checkout."""
    with tempfile.TemporaryDirectory(prefix="isosr-ext-") as tmp:
        stage = os.path.join(tmp, "src")
        shutil.copytree(ROOT, stage, ignore=STAGE_IGNORE)
        sync_manifest(files, stage)
        wheels = os.path.join(stage, "wheels")
        os.makedirs(wheels)
        for f in files:
            shutil.copy2(os.path.join(CACHE, f), wheels)
        return _build_from(stage, out_dir)


def _build_from(stage: str, out_dir: str) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    tool = blender_ext()
    subprocess.run([sys.executable, tool, "build", "--split-platforms", "--source-dir", stage,
                    "--output-dir", out_dir], check=True)
    zips = sorted(os.path.join(out_dir, z) for z in os.listdir(out_dir) if z.endswith(".zip"))
    for z in zips:
        subprocess.run([sys.executable, tool, "validate", z], check=True)
    return zips


def check(zips: list[str], files: list[str]) -> None:
    """Each platform's zip holds that platform's wheels, for both Pythons, and the shipped models."""
    for plat in PLATFORMS:
        z = [p for p in zips if plat.replace("-", "_") in os.path.basename(p)]
        if len(z) != 1:
            raise SystemExit(f"extension: expected one zip for {plat}, found {z}")
        names = zipfile.ZipFile(z[0]).namelist()
        got = sorted(os.path.basename(n) for n in names if n.endswith(".whl"))
        want = sorted(f for f in files if wheel_platform(f) == plat)
        if got != want or len(want) != len(PACKAGES) * len(PYTHONS):
            raise SystemExit(f"extension: {os.path.basename(z[0])} holds wheels {got}, expected {want}")
        for needed in ("models/isosr_fast_x4.onnx", "__init__.py",
                       "isosr_addon/kernels.py", "blender_manifest.toml"):
            if needed not in names:
                raise SystemExit(f"extension: {os.path.basename(z[0])} lacks {needed}")
        if any(n.startswith(("tests/", "isosr_addon/training/")) for n in names):
            raise SystemExit(f"extension: {os.path.basename(z[0])} contains development files")
        print(f"extension: {os.path.basename(z[0])}: {len(got)} wheels for {plat}, "
              f"{os.path.getsize(z[0]) / 1e6:.0f} MB")


def main():
    """extension.py [OUT_DIR] [--update-manifest]: without the flag the checkout is only read (make test's use); with
    it (make extension) the checkout's manifest is rewritten when the pins changed."""
    args = [a for a in sys.argv[1:] if a != "--update-manifest"]
    out_dir = args[0] if args else os.path.join(ROOT, "dist")
    files = download()
    if "--update-manifest" in sys.argv and sync_manifest(files):
        print("extension: blender_manifest.toml's wheel list updated to the pinned versions")
    zips = build(files, out_dir)
    check(zips, files)
    return 0


if __name__ == "__main__":
    sys.exit(main())
