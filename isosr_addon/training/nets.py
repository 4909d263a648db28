"""The super-resolution networks (PyTorch), their torch twins of the pipeline's warp and shading, and the losses.

Both networks map `lr` (N, 5, h, w) (passes.LR_CHANNELS) and `previous` (N, 6, 4h, 4w) (the previous frame's
output warped to this frame, zeros on a first frame) to `hr` (N, 6, 4h, 4w) (passes.HR_CHANNELS), final encoding:
mask in [-1, 1], unit normal (0 where the network leaves none), depth and AO in [0, 1]. Mask, normal and depth
are residuals over the bilinear upsampling of `lr`, AO is predicted directly. The clamp/normalize step is part of
the exported graph, so the ONNX output is what gets shaded and warped into the next frame.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..shading import Shading

FACTOR = 4
AO_PRIOR = 0.8  # initial AO output (the data's typical value), so early steps are spent on geometry


def upsample(x: torch.Tensor, factor: int = FACTOR) -> torch.Tensor:
    return F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=False)


def finalize(raw: torch.Tensor) -> torch.Tensor:
    """Raw 6-channel prediction -> final encoding (clamps and normal normalization)."""
    mask = raw[:, 0:1].clamp(-1.0, 1.0)
    normal = F.normalize(raw[:, 1:4], dim=1, eps=1e-6)
    rest = raw[:, 4:6].clamp(0.0, 1.0)
    return torch.cat([mask, normal, rest], 1)


class ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)
        for c in (self.conv1, self.conv2):
            nn.init.orthogonal_(c.weight)
            nn.init.zeros_(c.bias)
        self.conv2.weight.data *= 0.1  # blocks start close to identity

    def forward(self, x):
        return x + self.conv2(F.relu(self.conv1(x)))


class SRNet(nn.Module):
    """Common input and output handling: space-to-depth of `previous`, residual over bilinear, finalize."""

    factor = FACTOR

    def body(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, lr: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        x = torch.cat([lr, F.pixel_unshuffle(previous, self.factor)], 1)
        raw = self.body(x)
        base = upsample(lr, self.factor)
        raw = torch.cat([raw[:, :5] + base, raw[:, 5:6]], 1)
        return finalize(raw)


class QualityNet(SRNet):
    """Weiss et al.'s EnhanceNet: conv 101->64, 10 residual blocks at LR, 2x (bilinear + conv) up, conv to 6."""

    def __init__(self, ch: int = 64, blocks: int = 10):
        super().__init__()
        self.config = dict(arch="quality", ch=ch, blocks=blocks)
        self.head = nn.Conv2d(5 + 6 * FACTOR * FACTOR, ch, 3, padding=1)
        self.blocks = nn.Sequential(*[ResBlock(ch) for _ in range(blocks)])
        self.up1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.up2 = nn.Conv2d(ch, ch, 3, padding=1)
        self.tail1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.tail2 = nn.Conv2d(ch, 6, 3, padding=1)
        with torch.no_grad():
            self.tail2.bias[5] = AO_PRIOR

    def body(self, x):
        h = F.relu(self.head(x))
        h = self.blocks(h)
        h = F.relu(self.up1(upsample(h, 2)))
        h = F.relu(self.up2(upsample(h, 2)))
        h = F.relu(self.tail1(h))
        return self.tail2(h)


class FastNet(SRNet):
    """All work at LR: conv 3x3 on the LR passes + conv 1x1 on the space-to-depth previous frame, a few residual
    blocks, conv 3x3 to 6 x 16 channels, pixel shuffle to 4x."""

    def __init__(self, ch: int = 32, blocks: int = 3):
        super().__init__()
        self.config = dict(arch="fast", ch=ch, blocks=blocks)
        self.head_lr = nn.Conv2d(5, ch, 3, padding=1)
        self.head_prev = nn.Conv2d(6 * FACTOR * FACTOR, ch, 1)
        self.blocks = nn.Sequential(*[ResBlock(ch) for _ in range(blocks)])
        self.tail = nn.Conv2d(ch, 6 * FACTOR * FACTOR, 3, padding=1)
        nn.init.zeros_(self.tail.bias)
        self.tail.weight.data *= 0.1
        with torch.no_grad():  # pixel shuffle: output channel c comes from inputs c*16 .. c*16+15
            self.tail.bias[5 * FACTOR * FACTOR:] = AO_PRIOR

    def body(self, x):
        h = F.relu(self.head_lr(x[:, :5]) + self.head_prev(x[:, 5:]))
        h = self.blocks(h)
        return F.pixel_shuffle(self.tail(h), FACTOR)


ARCHS = {"fast": FastNet, "quality": QualityNet}


def build(config: dict) -> SRNet:
    cfg = dict(config)
    return ARCHS[cfg.pop("arch")](**cfg)


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


# --- torch twins of the pipeline's numpy functions (tests cross-check them) -----------------------------------

def upsample_flow(flow: torch.Tensor, factor: int = FACTOR) -> torch.Tensor:
    """(N, 2, h, w) LR flow in LR pixels -> (N, 2, fh, fw) in HR pixels (bilinear)."""
    return upsample(flow, factor) * factor


def warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward warp as flow.warp: out = image sampled at pixel + flow (pixels, y up), bilinear, 0 outside."""
    N, _, H, W = image.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=image.dtype, device=image.device),
                            torch.arange(W, dtype=image.dtype, device=image.device), indexing="ij")
    col = xs + flow[:, 0]
    row = ys - flow[:, 1]
    inside = (col >= -0.5) & (col <= W - 0.5) & (row >= -0.5) & (row <= H - 0.5)
    grid = torch.stack([(col + 0.5) / W * 2 - 1, (row + 0.5) / H * 2 - 1], -1)
    out = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out * inside[:, None].to(image.dtype)


def warp_previous(hr: torch.Tensor, flow_hr: torch.Tensor) -> torch.Tensor:
    """Warp a finalized HR frame into the next one: mask through coverage so what enters is background (-1)."""
    cov = 0.5 * hr[:, 0:1] + 0.5
    w = warp(torch.cat([cov, hr[:, 1:]], 1), flow_hr)
    return torch.cat([2 * w[:, 0:1] - 1, w[:, 1:]], 1)


def shade(hr: torch.Tensor, ambient: float = Shading.ambient, diffuse: float = Shading.diffuse) -> torch.Tensor:
    """(N, 1, H, W) grey of shading.shade on the HR encoding: headlight, two-sided, times AO, over black."""
    cov = (0.5 * hr[:, 0:1] + 0.5).clamp(0, 1)
    intensity = (ambient + diffuse * hr[:, 3:4].abs()) * hr[:, 5:6]
    return intensity * cov
