"""Super-resolution runtime: classical upscaling, the recurrent warp of the previous output, onnxruntime models.

Tensors are channels first, float32: LR passes (5, h, w) and HR frames (6, H, W) in the network encoding of
passes.py (LR_CHANNELS / HR_CHANNELS). Flow is (2, h, w) in pixels, y up (flow.py), towards the previous frame.
"""
from __future__ import annotations

import json
import os

import numba as nb
import numpy as np

from .errors import IsoSRError
from .flow import warp
from .kernels import NOGIL
from .passes import HR_CHANNELS, LR_CHANNELS

MODELS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "models")
UPSCALE_METHODS = ("nearest", "bilinear", "bicubic")
CUBIC_A = -0.75  # PyTorch's and OpenCV's bicubic


def _taps(n_out: int, n_in: int, factor: int, method: str) -> tuple[np.ndarray, np.ndarray]:
    """(n_out, k) source indices (edge-clamped) and weights of a 1-D resize by `factor`, pixel centres aligned
    (align_corners=False, as torch.nn.functional.interpolate)."""
    src = (np.arange(n_out) + 0.5) / factor - 0.5
    if method == "nearest":
        return np.clip(np.floor((np.arange(n_out) + 0.5) / factor), 0, n_in - 1).astype(np.int64)[:, None], \
            np.ones((n_out, 1))
    if method == "bilinear":
        src = np.maximum(src, 0.0)  # torch clamps negative source coordinates for bilinear
        i0 = np.floor(src).astype(np.int64)
        f = src - i0
        idx = np.stack([i0, i0 + 1], 1)
        w = np.stack([1 - f, f], 1)
    elif method == "bicubic":
        i0 = np.floor(src).astype(np.int64)
        f = src - i0
        idx = np.stack([i0 - 1, i0, i0 + 1, i0 + 2], 1)
        d = np.abs(np.stack([f + 1, f, 1 - f, 2 - f], 1))
        a = CUBIC_A
        w = np.where(d <= 1, ((a + 2) * d - (a + 3)) * d * d + 1, ((a * d - 5 * a) * d + 8 * a) * d - 4 * a)
    else:
        raise IsoSRError(f"unknown upscaling method {method!r}; use one of {', '.join(UPSCALE_METHODS)}")
    return np.clip(idx, 0, n_in - 1), w


def upscale(x: np.ndarray, factor: int, method: str = "bilinear") -> np.ndarray:
    """(C, h, w) -> (C, factor*h, factor*w) float32, separable nearest / bilinear / bicubic."""
    x = np.ascontiguousarray(x, np.float32)
    C, h, w = x.shape
    ri, rw = _taps(h * factor, h, factor, method)
    ci, cw = _taps(w * factor, w, factor, method)
    out = np.empty((C, h * factor, w * factor), np.float32)
    _resize_kernel(x, ri, rw.astype(np.float32), ci, cw.astype(np.float32), out)
    return out


# Here rather than in kernels.py: the bench's cached references key on kernels.py's code, and no reference
# is rendered through this.
@nb.njit(parallel=True, nogil=NOGIL, cache=True)
def _resize_kernel(x, ri, rw, ci, cw, out):
    """out[c, y, X] = sum_k,l rw[y, k] cw[X, l] x[c, ri[y, k], ci[X, l]]: the rows' taps, then the columns'."""
    C, h, w = x.shape
    H, K = ri.shape
    W, L = ci.shape
    for p in nb.prange(C * H):
        c, y = p // H, p % H
        row = np.zeros(w, np.float32)
        for k in range(K):
            wk, src = rw[y, k], ri[y, k]
            for u in range(w):
                row[u] += wk * x[c, src, u]
        for X in range(W):
            acc = np.float32(0.0)
            for m in range(L):
                acc += cw[X, m] * row[ci[X, m]]
            out[c, y, X] = acc


def finalize(hr: np.ndarray) -> np.ndarray:
    """(6, H, W) raw frame -> network encoding: mask clamped to [-1, 1], unit normals, depth and AO in [0, 1]
    (numpy twin of training.nets.finalize, for the classical upscalers)."""
    out = np.array(hr, np.float32)
    out[0] = np.clip(out[0], -1, 1)
    n = np.linalg.norm(out[1:4], axis=0)
    out[1:4] /= np.maximum(n, 1e-6)
    out[4:6] = np.clip(out[4:6], 0, 1)
    return out


def upscale_passes(lr: np.ndarray, lr_ao: np.ndarray | None, factor: int, method: str) -> np.ndarray:
    """Classical baseline: (5, h, w) LR passes and (h, w) LR AO (None: AO 1) -> finalized (6, H, W)."""
    ao = np.ones(lr.shape[1:], np.float32) if lr_ao is None else np.asarray(lr_ao, np.float32)
    return finalize(upscale(np.concatenate([lr, ao[None]], 0), factor, method))


def fill_uncovered(x: np.ndarray, covered: np.ndarray, steps: int = 2) -> np.ndarray:
    """(C, h, w) values where covered (h, w) bool, spread `steps` pixels outward (mean of covered 3x3
    neighbours), so that interpolating them near a silhouette reads no background; farther pixels get the mean
    over the covered ones (a network's mask may cover them)."""
    x = np.where(covered, x, 0.0).astype(np.float32)
    w = covered.astype(np.float32)
    for _ in range(steps):
        pad_x = np.pad(x * w, ((0, 0), (1, 1), (1, 1)))
        pad_w = np.pad(w, 1)
        h, wd = w.shape
        sx = sum(pad_x[:, r:r + h, c:c + wd] for r in range(3) for c in range(3))
        sw = sum(pad_w[r:r + h, c:c + wd] for r in range(3) for c in range(3))
        new = (w == 0) & (sw > 0)
        x = np.where(new, sx / np.maximum(sw, 1e-6), x)
        w = np.where(new, 1.0, w).astype(np.float32)
    if covered.any():
        x = np.where(w > 0, x, x[:, covered].mean(1)[:, None, None])
    return x.astype(np.float32)


def upscale_surface_attributes(lr_color: np.ndarray, lr_index: np.ndarray, lr_coverage: np.ndarray,
                               coverage: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """HR DiffCol (H, W, 3) and IndexOB (H, W) from LR ones (h, w, 3), (h, w): the colour bilinearly, the index
    from the nearest LR pixel, both from values spread past the LR silhouette and kept where the HR mask
    `coverage` (H, W) covers, so no colour bleeds across silhouettes."""
    H, W = coverage.shape
    covered = lr_coverage > 0
    col = upscale(fill_uncovered(np.moveaxis(lr_color, -1, 0), covered), factor, "bilinear")[:, :H, :W]
    idx = upscale(fill_uncovered(lr_index[None], covered), factor, "nearest")[0, :H, :W]
    hit = coverage > 0
    return (np.where(hit[..., None], np.moveaxis(col, 0, -1), 0.0).astype(np.float32),
            np.where(hit, np.round(idx), 0.0).astype(np.float32))


def upsample_flow(flow: np.ndarray, factor: int) -> np.ndarray:
    """(2, h, w) LR flow in LR pixels -> (2, H, W) in HR pixels (bilinear)."""
    return upscale(flow, factor, "bilinear") * factor


def warp_previous(hr: np.ndarray, flow_hr: np.ndarray) -> np.ndarray:
    """Warp the previous finalized (6, H', W') frame into this one by this frame's (2, H, W) HR flow; the mask
    goes through coverage so what comes from outside the frame is background (-1), the rest is 0 there."""
    img = np.moveaxis(np.asarray(hr, np.float32), 0, -1).copy()
    img[..., 0] = 0.5 * img[..., 0] + 0.5
    w = warp(img, np.moveaxis(flow_hr, 0, -1), fill=0.0)
    w[..., 0] = 2.0 * w[..., 0] - 1.0
    return np.ascontiguousarray(np.moveaxis(w, -1, 0))


def warp_previous_lr(hr: np.ndarray, flow_lr: np.ndarray, factor: int,
                     box: tuple[slice, slice] | None = None) -> np.ndarray:
    """warp_previous(hr, upsample_flow(flow_lr, factor)) in one parallel pass (what the pipeline runs); with
    `box` (HR row and column slices) only that part of the frame: (6, box rows, box columns)."""
    from .kernels import warp_previous_kernel

    H, W = flow_lr.shape[1] * factor, flow_lr.shape[2] * factor
    rows, cols = box if box is not None else (slice(0, H), slice(0, W))
    out = np.empty((hr.shape[0], rows.stop - rows.start, cols.stop - cols.start), np.float32)
    warp_previous_kernel(np.ascontiguousarray(hr, np.float32), np.ascontiguousarray(flow_lr, np.float32),
                         int(factor), rows.start, cols.start, out)
    return out


def model_path(name: str) -> str:
    """A shipped model's .onnx by name ('fast', 'fast_int8') or a path to an .onnx file."""
    if name.endswith(".onnx") or os.sep in name:
        path = name
    else:
        path = os.path.join(MODELS_DIR, f"isosr_{name}_x4.onnx")
    if not os.path.exists(path):
        shipped = sorted(f[6:-8] for f in os.listdir(MODELS_DIR) if f.startswith("isosr_") and f.endswith("_x4.onnx")) \
            if os.path.isdir(MODELS_DIR) else []
        why = " (the quality network is no longer shipped: it was below the fast one on colour at many times " \
              "its time; `make train-quality` trains it)" if name == "quality" else ""
        raise IsoSRError(f"model not found: {path}{why} (shipped models: {', '.join(shipped) or 'none'})")
    return path


class OnnxNetwork:
    """One onnxruntime session of a network file and its JSON card, reused across frames; `shared(...)` returns
    one instance per (class, file, threads) for the whole process. Subclasses check the graph (`check_graph`)."""

    _shared: dict = {}
    card_required = False   # without a card a geometry network is taken as 4x

    @classmethod
    def shared(cls, name_or_path: str, threads: int | None = None):
        path = model_path(name_or_path)
        key = (cls, os.path.abspath(path), os.path.getmtime(path), threads)
        if key not in OnnxNetwork._shared:
            OnnxNetwork._shared[key] = cls(path, threads)
        return OnnxNetwork._shared[key]

    def __init__(self, name_or_path: str, threads: int | None = None):
        import onnxruntime as ort  # heavy: loaded only when a network is used

        self.path = model_path(name_or_path)
        card = os.path.splitext(self.path)[0] + ".json"
        if self.card_required and not os.path.exists(card):
            raise IsoSRError(f"model card {card} is missing; it belongs beside {self.path}")
        try:
            self.card = json.load(open(card)) if os.path.exists(card) else {}
            self.factor = int(self.card.get("factor", 4)) if isinstance(self.card, dict) else None
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            raise IsoSRError(f"model card {card} is not valid JSON ({exc}); fix or delete it") from None
        if self.factor is None:
            raise IsoSRError(f"model card {card} must be a JSON object; fix or delete it")
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = threads or os.cpu_count() or 1
        try:
            self.session = ort.InferenceSession(self.path, opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise IsoSRError(f"cannot load model {self.path}: {exc}") from None
        self.check_graph({i.name: i.shape for i in self.session.get_inputs()},
                         [o.name for o in self.session.get_outputs()])

    def check_graph(self, inputs: dict, outputs: list) -> None:
        """Raise IsoSRError when the graph's inputs {name: shape} and output names are not what run() feeds."""


class SRModel(OnnxNetwork):
    """A geometry super-resolution network: run(lr, previous) -> finalized hr."""

    def check_graph(self, ins: dict, outs: list) -> None:
        if set(ins) != {"lr", "previous"} or "hr" not in outs or ins["lr"][1] != len(LR_CHANNELS) or \
                ins["previous"][1] != len(HR_CHANNELS):
            raise IsoSRError(f"model {self.path} is not an IsoSR super-resolution network (it takes "
                             f"{', '.join(f'{k} {v}' for k, v in ins.items())} and gives {', '.join(outs)}; "
                             f"expected lr (n, {len(LR_CHANNELS)}, h, w) and previous (n, {len(HR_CHANNELS)}, "
                             f"{self.factor}h, {self.factor}w) -> hr)")

    @property
    def receptive_field(self) -> int:
        """LR pixels an output reaches on each side of its own (its receptive field's radius), measured once:
        the outputs that change when one LR pixel (and its HR block of `previous`) of a random input changes."""
        if getattr(self, "_rf", None) is None:
            size = 33
            while True:
                rng = np.random.default_rng(0)   # inputs in the encodings' [0, 1]
                lr = rng.uniform(size=(len(LR_CHANNELS), size, size)).astype(np.float32)
                prev = rng.uniform(size=(len(HR_CHANNELS), size * self.factor, size * self.factor)).astype(np.float32)
                base = self.run(lr, prev)
                c, f = size // 2, self.factor
                lr[:, c, c] -= 0.5
                prev[:, c * f:(c + 1) * f, c * f:(c + 1) * f] -= 0.5
                after = self.run(lr, prev)
                changed = ~((after == base) | (np.isnan(after) & np.isnan(base)))
                rows = np.nonzero(np.any(changed, axis=(0, 2)))[0] // f
                if not rows.size or (0 < rows[0] and rows[-1] < size - 1):
                    self._rf = int(max(c - rows[0], rows[-1] - c)) if rows.size else 0
                    return self._rf
                if size > 1024:
                    raise IsoSRError(f"model {self.path}: its receptive field is over {size // 2} LR pixels")
                size = 2 * size + 1
        return self._rf

    def run(self, lr: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """lr (5, h, w) or (N, 5, h, w); previous (6, fh, fw) or batched; returns the same rank, float32."""
        single = lr.ndim == 3
        feeds = {"lr": np.ascontiguousarray(lr[None] if single else lr, np.float32),
                 "previous": np.ascontiguousarray(previous[None] if single else previous, np.float32)}
        out = self.session.run(["hr"], feeds)[0]
        return out[0] if single else out
