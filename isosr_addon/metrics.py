"""Image metrics shared by the training evaluation and the bench: masked PSNR / SSIM and the grey shaded colour."""
from __future__ import annotations

import numpy as np

from .shading import shade


def _gauss(sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _blur(img: np.ndarray) -> np.ndarray:
    k = _gauss()
    r = len(k) // 2
    p = np.pad(img, r, mode="reflect")
    rows = sum(k[i] * p[i:i + img.shape[0], :] for i in range(len(k)))
    return sum(k[i] * rows[:, i:i + img.shape[1]] for i in range(len(k)))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM map (Wang et al. 2004: Gaussian window sigma 1.5, data range 1)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ma, mb = _blur(a), _blur(b)
    va, vb, cab = _blur(a * a) - ma * ma, _blur(b * b) - mb * mb, _blur(a * b) - ma * mb
    return ((2 * ma * mb + c1) * (2 * cab + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))


def psnr(mse: float) -> float:
    """PSNR in dB (peak 1) of a mean squared error (floored at 1e-12: 120 dB for an exact match)."""
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (peak 1) of the squared error averaged over `mask` (and over channels for (C, H, W))."""
    err = (a - b) ** 2
    if err.ndim == 3:
        err = err.mean(0)
    return psnr(float(err[mask].mean()) if mask.any() else 0.0)


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    if a.ndim == 3:
        return float(np.mean([masked_ssim(x, y, mask) for x, y in zip(a, b)]))
    return float(ssim_map(a, b)[mask].mean())


def colour(hr: np.ndarray) -> np.ndarray:
    """(H, W) grey level of the shaded frame (shading.shade over black, colour channel / material)."""
    cov = np.clip(0.5 * hr[0] + 0.5, 0, 1)
    rgba = shade(np.moveaxis(hr[1:4], 0, -1), cov, hr[5], color=(1.0, 1.0, 1.0))
    return rgba[..., 0]


def frame_metrics(pred: np.ndarray, gt: np.ndarray, border: int = 0, ssim: bool = True) -> dict:
    """PSNR (and SSIM unless ssim=False, the slow part) per pass of a (6, H, W) frame in the network encoding
    (passes.HR_CHANNELS) against the ground truth: normal, depth, AO over the pixels the ground truth covers;
    colour and mask over the whole window."""
    sl = (slice(border, gt.shape[-2] - border), slice(border, gt.shape[-1] - border))
    p, g = pred[(slice(None),) + sl], gt[(slice(None),) + sl]
    covered = g[0] > -1.0
    full = np.ones_like(covered)
    n01 = lambda x: 0.5 * x + 0.5
    cp, cg = colour(p), colour(g)
    pairs = {"normal": (n01(p[1:4]), n01(g[1:4]), covered), "depth": (p[4], g[4], covered),
             "ao": (p[5], g[5], covered), "colour": (cp, cg, full)}
    out = {}
    for name, (a, b, mask) in pairs.items():
        out[f"{name}_psnr"] = masked_psnr(a, b, mask)
        if ssim:
            out[f"{name}_ssim"] = masked_ssim(a, b, mask)
    out["mask_psnr"] = masked_psnr(n01(p[0]), n01(g[0]), full)
    return out


def flicker(colour_t: np.ndarray, colour_prev: np.ndarray, flow: np.ndarray, valid: np.ndarray) -> float:
    """Temporal flicker: mean |colour(t) - colour(t-1) warped to t| over valid (H, W) bool; colours (H, W) grey
    (`colour`), flow (H, W, 2) pixels from frame t towards t-1 (flow.py's convention). 0 where nothing is valid."""
    from .flow import warp

    return float(np.abs(colour_t - warp(colour_prev, flow))[valid].mean()) if valid.any() else 0.0
