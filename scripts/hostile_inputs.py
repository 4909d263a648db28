"""Hostile inputs tried through the command line as a user would give them, by class: how each one ends
(exit code, whether the message is one line, whether a traceback or a partial frame was left). Writes JSON and,
with --readme, the README's table (between <!-- hostile:begin --> and <!-- hostile:end -->).

    python scripts/hostile_inputs.py --out bench/hostile_inputs.json --readme README.md
"""
import argparse
import contextlib
import io
import json
import os
import shutil
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from isosr_addon.atomic import write_json_atomic  # noqa: E402
from isosr_addon.cli import main as cli  # noqa: E402
from isosr_addon.volume import import_openvdb  # noqa: E402

NUT = os.path.join(ROOT, "demo_data", "vtk_nut.vdb")


def files(d: str) -> dict:
    """Hostile files in folder d, by name."""
    vdb = import_openvdb()
    out = {}
    out["text.vdb"] = os.path.join(d, "text.vdb")
    open(out["text.vdb"], "w").write("not a volume")
    out["truncated.vdb"] = os.path.join(d, "truncated.vdb")
    open(out["truncated.vdb"], "wb").write(open(NUT, "rb").read()[:2000])
    g = vdb.FloatGrid()
    g.name = "nothing"
    out["empty.vdb"] = os.path.join(d, "empty.vdb")
    vdb.write(out["empty.vdb"], grids=[g])
    v = vdb.Vec3SGrid()
    v.name = "velocity"
    v.copyFromArray(np.ones((3, 3, 3, 3), np.float32))
    out["vector.vdb"] = os.path.join(d, "vector.vdb")
    vdb.write(out["vector.vdb"], grids=[v])
    nan = vdb.FloatGrid()
    nan.name = "density"
    a = np.zeros((12, 12, 12), np.float32)
    a[3:9, 3:9, 3:9] = 1
    a[5, 5, 5] = np.nan
    nan.copyFromArray(a)
    out["nan.vdb"] = os.path.join(d, "nan.vdb")
    vdb.write(out["nan.vdb"], grids=[nan])
    eye = np.eye(4).tolist()
    cams = {"bad_json": "{", "no_frames": '{"frames": []}', "entry_number": '{"width": 8, "height": 8, "frames": [1]}',
            "no_matrix": '{"width": 8, "height": 8, "frames": [{"lens": 50}]}',
            "nan_shift": json.dumps({"width": 8, "height": 8, "frames": [{"matrix_world": eye, "shift_x": "nan"}]})
            .replace('"nan"', "NaN"),
            "huge": json.dumps({"width": 10 ** 6, "height": 10 ** 6, "frames": [{"matrix_world": eye}]}),
            "sheared": json.dumps({"width": 8, "height": 8, "frames": [
                {"matrix_world": [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]}),
            "singular": json.dumps({"width": 8, "height": 8, "frames": [{"matrix_world": np.zeros((4, 4)).tolist()}]}),
            "text_matrix": json.dumps({"width": 8, "height": 8, "frames": [{"matrix_world": "identity"}]}),
            "negative_lens": json.dumps({"width": 8, "height": 8, "frames": [{"matrix_world": eye, "lens": -5}]})}
    for k, text in cams.items():
        out[f"cam_{k}"] = os.path.join(d, f"cam_{k}.json")
        open(out[f"cam_{k}"], "w").write(text)
    model = os.path.join(d, "badcard.onnx")
    shutil.copy(os.path.join(ROOT, "models", "isosr_fast_x4.onnx"), model)
    open(model[:-5] + ".json", "w").write("{ not json")
    out["badcard.onnx"] = model
    out["not_onnx.onnx"] = os.path.join(d, "not_onnx.onnx")
    open(out["not_onnx.onnx"], "w").write("nope")
    out["file_as_folder"] = os.path.join(d, "a_file")
    open(out["file_as_folder"], "w").write("")
    return out


def cases(f: dict) -> list[tuple[str, str, list[str]]]:
    base = [NUT, "--iso", "135", "--size", "32x24"]
    r = ["render", *base, "--upscale", "bilinear"]
    return [
        ("volume file", "missing file", ["info", "missing.vdb"]),
        ("volume file", "text file named .vdb", ["info", f["text.vdb"]]),
        ("volume file", "truncated VDB", ["render", f["truncated.vdb"], "--iso", "1", "--size", "8x8"]),
        ("volume file", "grid with no active voxels", ["render", f["empty.vdb"], "--iso", "1", "--size", "8x8"]),
        ("volume file", "vector grid only", ["render", f["vector.vdb"], "--iso", "1", "--size", "8x8"]),
        ("volume file", "unknown grid name", ["render", *base, "--grid", "nope"]),
        ("volume file", "NaN voxel (rendered, counted)", ["gbuffer", f["nan.vdb"], "--iso", "0.5", "--size", "8x8"]),
        ("isovalue", "not a number", ["render", NUT, "--iso", "abc", "--size", "8x8"]),
        ("isovalue", "NaN", ["render", NUT, "--iso", "nan", "--size", "8x8", "--upscale", "bilinear"]),
        ("isovalue", "infinite", ["render", NUT, "--iso", "inf", "--size", "8x8", "--upscale", "bilinear"]),
        *[("camera file", k.replace("cam_", "").replace("_", " "), ["render", NUT, "--iso", "135", "--camera", f[k],
                                                                   "--upscale", "bilinear"])
          for k in f if k.startswith("cam_")],
        ("camera file", "missing file", ["render", NUT, "--iso", "135", "--camera", "missing.json"]),
        ("size and path", "size 0x0", ["render", NUT, "--iso", "135", "--size", "0x0"]),
        ("size and path", "size 100000x100000", ["render", NUT, "--iso", "135", "--size", "100000x100000"]),
        ("size and path", "size not WxH", ["render", NUT, "--iso", "135", "--size", "big"]),
        ("size and path", "0 frames", [*r, "--frames", "0"]),
        ("size and path", "--start past the path", [*r, "--frames", "2", "--start", "9"]),
        ("numeric option", "--tile -1", [*r, "--tile", "-1"]),
        ("numeric option", "--tile 0", [*r, "--tile", "0"]),
        ("numeric option", "--factor 0", [*r, "--factor", "0"]),
        ("numeric option", "--step 0", [*r, "--step", "0"]),
        ("numeric option", "--step nan", [*r, "--step", "nan"]),
        ("numeric option", "--warmup -1", [*r, "--warmup", "-1"]),
        ("numeric option", "--ssaa 0 (gbuffer)", ["gbuffer", *base, "--ssaa", "0"]),
        ("numeric option", "--ao-samples -1 (gbuffer)", ["gbuffer", *base, "--ao-samples", "-1"]),
        ("numeric option", "--ao-radius 0 (gbuffer)", ["gbuffer", *base, "--ao-radius", "0"]),
        ("numeric option", "--sr ao --ao-rays 0", ["render", *base, "--sr", "ao", "--ao-rays", "0"]),
        ("numeric option", "--sr ao --accumulate 1000", ["render", *base, "--sr", "ao", "--accumulate", "1000"]),
        ("numeric option", "--accumulate without --sr ao", [*r, "--accumulate", "4"]),
        ("numeric option", "--restart-every -1", [*r, "--restart-every", "-1"]),
        ("distributed", "--cluster ssh://host", [*r, "--cluster", "ssh://host"]),
        ("distributed", "--cluster local:0", [*r, "--cluster", "local:0"]),
        ("distributed", "--cluster local --chunk 0", [*r, "--cluster", "local:1", "--chunk", "0"]),
        ("distributed", "--chunk without --cluster", [*r, "--chunk", "4"]),
        ("distributed", "no scheduler at the address", [*r, "--cluster", "tcp://127.0.0.1:9"]),
        ("distributed", "--resume with --overwrite", [*r, "--resume", "--overwrite"]),
        ("shading", "--ambient nan", [*r, "--ambient", "nan"]),
        ("shading", "--specular -1", [*r, "--specular", "-1"]),
        ("shading", "--ao-strength 2", [*r, "--ao-strength", "2"]),
        ("shading", "--light 0,0,0", [*r, "--light", "0,0,0"]),
        ("shading", "--color 1,2", [*r, "--color", "1,2"]),
        ("model", "unknown model name", ["render", *base, "--model", "huge"]),
        ("model", "card not JSON", ["render", *base, "--model", f["badcard.onnx"]]),
        ("model", "file that is not ONNX", ["render", *base, "--model", f["not_onnx.onnx"]]),
        ("output", "a file where the folder should be", ["render", *base, "--upscale", "bilinear", "--out",
                                                         os.path.join(f["file_as_folder"], "o")]),
    ]


def run(args: list[str], out: str) -> dict:
    err = io.StringIO()
    argv = args + ([] if "--out" in args or args[0] == "info" else ["--out", out])
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli(argv)
        except SystemExit as exc:   # argparse's own errors
            code = exc.code
        except BaseException as exc:   # what a user must never see
            return dict(code=None, message=f"{type(exc).__name__}: {exc}", traceback=True, one_line=False)
    lines = [x for x in err.getvalue().splitlines() if x.strip() and not x.startswith(("render [", "gbuffer ["))]
    partial = [n for n in (os.listdir(out) if os.path.isdir(out) else []) if n.startswith(".")]
    return dict(code=code, message=lines[-1] if lines else "", one_line=len(lines) <= 1 or lines[0].startswith(
        "usage:"), traceback="Traceback" in err.getvalue(), partial_files=partial)


def table(doc: dict) -> str:
    by = {}
    for c in doc["cases"]:
        by.setdefault(c["class"], []).append(c)
    lines = ["| class | tried | how they end | examples |", "|---|---|---|---|"]
    for k, cs in by.items():
        ends = {}
        for c in cs:
            e = ("rendered" if c["code"] == 0 else f"one-line error, exit {c['code']}" if c["one_line"] and
                 not c["traceback"] else "TRACEBACK" if c["traceback"] else f"exit {c['code']}, several lines")
            ends[e] = ends.get(e, 0) + 1
        ex = "; ".join(f"{c['input']}: `{c['message'][:90]}`" for c in cs[:2])
        lines.append(f"| {k} | {len(cs)} | {', '.join(f'{n} {e}' for e, n in ends.items())} | {ex} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--readme")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        f = files(d)
        results = []
        for i, (cls, what, argv) in enumerate(cases(f)):
            r = run(argv, os.path.join(d, f"out{i}"))
            r["message"] = r["message"].replace(d, "DIR").replace(ROOT, ".")
            results.append({"class": cls, "input": what, **r})
            print(f"{cls:15s} {what:35s} -> {r['code']} {r['message'][:100]}", flush=True)
    doc = dict(command=" ".join(sys.argv), cases=results,
               tracebacks=sum(r["traceback"] for r in results),
               partial_files=sum(len(r.get("partial_files", [])) for r in results))
    write_json_atomic(args.out, doc)
    print(table(doc))
    if args.readme:
        from readme_block import replace_block
        replace_block(args.readme, "hostile", table(doc))
    return 0 if not doc["tracebacks"] else 1


if __name__ == "__main__":
    sys.exit(main())
