"""ONNX graph passes for exported geometry networks (onnx + numpy, no torch).

`fold_space_to_depth`: PyTorch exports `pixel_unshuffle(previous, 4)` as Reshape -> 6-D Transpose -> Reshape,
which onnxruntime runs at 88 ms for a 1080p previous frame on 2 cores (27% of the fast network), against 21 ms for
its SpaceToDepth op. SpaceToDepth orders channels block-major ((dy f + dx) C + c) where pixel_unshuffle is
channel-major (c f^2 + dy f + dx), so the pass swaps the op and permutes the input channels of the convolutions
that read it: the same function, to float rounding (checked on the way out).

    python -m isosr_addon.training.graph models/isosr_fast_x4.onnx [--out PATH]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from ..errors import IsoSRError

PASS_NAME = "space_to_depth folded (pixel_unshuffle's 6-D transpose replaced by SpaceToDepth)"


def _s2d_order(channels: int, factor: int) -> np.ndarray:
    """(C f^2,) int: old (pixel_unshuffle) channel index of each new (SpaceToDepth) channel."""
    k = np.arange(channels * factor * factor)
    return (k % channels) * factor * factor + k // channels


def _space_to_depth_readers(g, lr_channels: int) -> list:
    """(Conv node, offset of the space-to-depth channels in its input) for every conv that reads the graph's one
    Concat(lr, x) (directly, or through a Slice of the channels after the LR ones); the Concat node first."""
    from onnx import numpy_helper

    inits = {t.name: t for t in g.initializer}
    consumers = {}
    for n in g.node:
        for x in n.input:
            consumers.setdefault(x, []).append(n)
    cats = [n for n in g.node if n.op_type == "Concat" and list(n.input)[:1] == ["lr"] and len(n.input) == 2]
    if len(cats) != 1:
        raise IsoSRError("no Concat(lr, space-to-depth of previous) in this graph")

    def const(name):
        return int(numpy_helper.to_array(inits[name]).ravel()[0])

    out = [cats[0]]
    for reader in consumers[cats[0].output[0]]:
        if reader.op_type == "Conv":
            out.append((reader, lr_channels))
        elif reader.op_type == "Slice" and len(reader.input) >= 4 and const(reader.input[3]) == 1:
            start, end = const(reader.input[1]), const(reader.input[2])
            if end <= lr_channels:
                continue   # the LR channels: unchanged
            if start != lr_channels:
                raise IsoSRError(f"slice {reader.name} cuts the space-to-depth channels at {start}; cannot fold")
            for conv in consumers[reader.output[0]]:
                if conv.op_type != "Conv":
                    raise IsoSRError(f"{conv.op_type} {conv.name} reads the space-to-depth channels; cannot fold")
                out.append((conv, 0))
        else:
            raise IsoSRError(f"{reader.op_type} {reader.name} reads the concat; cannot fold")
    for conv, _ in out[1:]:
        if len(consumers[conv.input[1]]) != 1:
            raise IsoSRError(f"weight {conv.input[1]} is shared; cannot permute it for one reader")
    return out


def fold_space_to_depth(model, factor: int = 4, channels: int = 6, lr_channels: int = 5):
    """The model with `Concat(lr, pixel_unshuffle(previous))` fed by SpaceToDepth(previous) instead; the convs
    reading the concat (directly or through a channel Slice) get their weights' input channels permuted."""
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    if any(n.op_type == "SpaceToDepth" for n in g.node):
        raise IsoSRError("this graph is folded already")
    cat, *readers = _space_to_depth_readers(g, lr_channels)
    order = _s2d_order(channels, factor)
    inits = {t.name: t for t in g.initializer}
    for conv, offset in readers:
        w = inits[conv.input[1]]
        a = numpy_helper.to_array(w).copy()
        a[:, offset:offset + len(order)] = a[:, offset + order]
        w.CopyFrom(numpy_helper.from_array(a, w.name))
    s2d = helper.make_node("SpaceToDepth", ["previous"], ["previous_space_to_depth"], blocksize=factor,
                           name="previous_space_to_depth")
    cat.input[1] = "previous_space_to_depth"
    g.node.insert(list(g.node).index(cat), s2d)
    # drop what no output needs any more (the Reshape/Transpose chain and its Shape nodes)
    needed = {o.name for o in g.output}
    keep = []
    for n in reversed(list(g.node)):
        if any(o in needed for o in n.output):
            keep.append(n)
            needed.update(n.input)
    del g.node[:]
    g.node.extend(reversed(keep))
    unused = [t for t in g.initializer if t.name not in needed]
    for t in unused:
        g.initializer.remove(t)
    onnx.checker.check_model(model)
    return model


def training_weights(model, factor: int = 4, channels: int = 6, lr_channels: int = 5) -> dict:
    """{initializer name: array} of a graph in the order the PyTorch module holds them (a folded graph's
    permutation undone), for loading a shipped model back into torch."""
    from onnx import numpy_helper

    g = model.graph
    weights = {t.name: numpy_helper.to_array(t).copy() for t in g.initializer}
    if not any(n.op_type == "SpaceToDepth" for n in g.node):
        return weights
    order = _s2d_order(channels, factor)
    for conv, offset in _space_to_depth_readers(g, lr_channels)[1:]:
        a = weights[conv.input[1]]
        a[:, offset + order] = a[:, offset:offset + len(order)].copy()
    return weights


def max_difference(a_path: str, b_path: str, lr_shape=(2, 5, 12, 20), seed: int = 0) -> float:
    """Max |a - b| of two geometry networks' outputs on the same random inputs (previous at 4x)."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    n, c, h, w = lr_shape
    feeds = {"lr": rng.uniform(-1, 1, lr_shape).astype(np.float32),
             "previous": rng.uniform(-1, 1, (n, 6, 4 * h, 4 * w)).astype(np.float32)}
    outs = [ort.InferenceSession(p, providers=["CPUExecutionProvider"]).run(["hr"], feeds)[0]
            for p in (a_path, b_path)]
    return float(np.abs(outs[0] - outs[1]).max())


def fold_file(src: str, dst: str, tolerance: float = 1e-4) -> float:
    """Fold src into dst (atomic), checked against src on random inputs; returns the max difference."""
    import onnx

    from ..atomic import atomic_write

    model = fold_space_to_depth(onnx.load(src))
    with atomic_write(dst, ".onnx") as tmp:
        onnx.save(model, tmp)
        diff = max_difference(src, tmp)
        if not diff <= tolerance:
            raise IsoSRError(f"the folded graph differs from {src} by {diff:.3g} (> {tolerance})")
    return diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m isosr_addon.training.graph", description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("--out", help="default: rewrite the model in place")
    a = ap.parse_args(argv)
    try:
        diff = fold_file(a.model, a.out or a.model)
    except IsoSRError as exc:
        print(f"isosr: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {a.out or a.model} (max difference to the original {diff:.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
