"""The U-Net-like segmenter (paper §3.4): an encoder-decoder with skip connections, sized for a CPU,
over RGB-D input (controller.segmentation: the paper segments RGB; depth separates branch and stem).

Encoder: a stride-2 stem, then three stages that halve the resolution and double the channels
(c, 2c, 4c, 8c at 1/2 … 1/16 of the input). Decoder: at each scale, project to the skip's width
(1×1), upsample (bilinear), concatenate the skip and fuse (3×3) — architecture "v2"; "v1" (the earlier
segmenters) upsampled before projecting, which moves twice the channels at the larger
scale and costs about a fifth of the network's time; a last stage at the input
resolution fuses a light convolution of the image itself, so thin branches (5-8 px wide at
320×240) keep their edges. Conv-BN-ReLU throughout; BN folds into the convolutions in ONNX.
"""

from __future__ import annotations

import torch as th
from torch import nn
from torch.nn import functional as F

from controller.segmentation import CLASSES, IN_CHANNELS, RIPENESS


def _cbr(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


ARCHS = ("v1", "v2")


class _Up(nn.Module):
    def __init__(self, cin: int, cskip: int, project_first: bool) -> None:
        super().__init__()
        self.proj = _cbr(cin, cskip, k=1)
        self.fuse = _cbr(2 * cskip, cskip)
        self.project_first = project_first

    def forward(self, x: th.Tensor, skip: th.Tensor) -> th.Tensor:
        if self.project_first:
            x = F.interpolate(self.proj(x), size=skip.shape[-2:], mode="bilinear", align_corners=False)
        else:
            x = self.proj(F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False))
        return self.fuse(th.cat([x, skip], dim=1))


class UNetLite(nn.Module):
    """(N, 4, H, W) normalised RGB-D → class logits (N, 3, H, W), ripeness logits (N, 3, H, W) and
    the fruit-core logit (N, 1, H, W) (controller.segmentation.OUTPUTS); H, W divisible by 16.
    Ripeness reads the last features and the image's own (1×1 layers: it is mostly colour); the
    core reads the half-resolution features (the distance to a fruit's edge changes slowly) and is
    upsampled to the input size."""

    def __init__(self, width: int = 16, n_classes: int = len(CLASSES), in_channels: int = IN_CHANNELS,
                 arch: str = "v2") -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"unknown segmenter architecture {arch!r}; expected one of {ARCHS}")
        self.arch = arch
        first = arch == "v2"
        c = width
        self.full = _cbr(in_channels, c // 2)  # at the input resolution
        self.stem = nn.Sequential(_cbr(in_channels, c, stride=2), _cbr(c, c))  # 1/2
        self.enc2 = nn.Sequential(_cbr(c, 2 * c, stride=2), _cbr(2 * c, 2 * c))  # 1/4
        self.enc3 = nn.Sequential(_cbr(2 * c, 4 * c, stride=2), _cbr(4 * c, 4 * c))  # 1/8
        self.enc4 = nn.Sequential(_cbr(4 * c, 8 * c, stride=2), _cbr(8 * c, 8 * c))  # 1/16
        self.up3 = _Up(8 * c, 4 * c, first)
        self.up2 = _Up(4 * c, 2 * c, first)
        self.up1 = _Up(2 * c, c, first)
        self.up0 = _Up(c, c // 2, first)
        self.head = nn.Conv2d(c // 2, n_classes, 1)
        # cheap extra heads (3×3 convolutions at the input resolution would cost as much as the
        # rest of the decoder): ripeness per pixel from the last features and the image's own
        # (1×1 layers: it is mostly colour), the core from the half-resolution features
        self.ripeness_head = nn.Sequential(_cbr(c, c // 2, k=1), nn.Conv2d(c // 2, len(RIPENESS), 1))
        self.core_head = nn.Conv2d(c, 1, 3, padding=1)

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        s0 = self.full(x)
        s1 = self.stem(x)
        s2 = self.enc2(s1)
        s3 = self.enc3(s2)
        y = self.enc4(s3)
        y = self.up3(y, s3)
        y = self.up2(y, s2)
        half = self.up1(y, s1)
        y = self.up0(half, s0)
        core = F.interpolate(self.core_head(half), size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(y), self.ripeness_head(th.cat([y, s0], dim=1)), core


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
