"""Inversion UNet Φ: sparse descriptor map → RGB image (docs/protocols.md).

Blocks of [conv3×3 → BN → ReLU]×2; max-pool down; nearest ×2 up + conv3×3 → BN → ReLU; skip
concatenation; 1×1 head to 3 channels; sigmoid to [0, 1]. ``widths`` lists the channels per level
(paper 64-128-256-512-1024, 34.6 M parameters at 128 input channels).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ninjadesc.features.sparse import SparseMaps, sparse_conv3x3


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class DoubleConv(nn.Sequential):
    def __init__(self, cin: int, cout: int):
        super().__init__(conv_bn_relu(cin, cout), conv_bn_relu(cout, cout))


class Up(nn.Module):
    """Nearest ×2, conv3×3 → BN → ReLU, concatenate the skip, double conv."""

    def __init__(self, cin: int, cskip: int, cout: int):
        super().__init__()
        self.up = nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), conv_bn_relu(cin, cskip))
        self.conv = DoubleConv(2 * cskip, cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([skip, self.up(x)], dim=1))


class UNet(nn.Module):
    """``forward(maps (B, C, S, S) or SparseMaps) -> images (B, 3, S, S)`` in [0, 1].

    S must be divisible by ``2 ** (len(widths) - 1)``. Given :class:`SparseMaps`, the first
    convolution runs on the keypoints alone (:func:`sparse_conv3x3`), the same layer and weights.
    """

    accepts_sparse_maps = True

    def __init__(self, in_channels: int = 128, widths: list[int] | tuple[int, ...] = (64, 128, 256, 512, 1024)):
        super().__init__()
        if len(widths) < 2:
            raise ValueError("a UNet needs at least two widths")
        self.widths = list(widths)
        self.inc = DoubleConv(in_channels, widths[0])
        self.downs = nn.ModuleList(DoubleConv(widths[i], widths[i + 1]) for i in range(len(widths) - 1))
        self.pool = nn.MaxPool2d(2)
        self.ups = nn.ModuleList(Up(widths[i + 1], widths[i], widths[i]) for i in reversed(range(len(widths) - 1)))
        self.head = nn.Conv2d(widths[0], 3, 1)

    @property
    def divisor(self) -> int:
        return 2 ** (len(self.widths) - 1)

    def forward(self, x: torch.Tensor | SparseMaps) -> torch.Tensor:
        side = (x.size, x.size) if isinstance(x, SparseMaps) else tuple(x.shape[-2:])
        if side[0] % self.divisor or side[1] % self.divisor:
            raise ValueError(f"UNet input side must be divisible by {self.divisor}, got {side}")
        if isinstance(x, SparseMaps):
            conv, bn, relu = self.inc[0]
            skips = [self.inc[1](relu(bn(sparse_conv3x3(conv.weight, x))))]
        else:
            skips = [self.inc(x)]
        for down in self.downs:
            skips.append(down(self.pool(skips[-1])))
        y = skips.pop()
        for up in self.ups:
            y = up(y, skips.pop())
        return torch.sigmoid(self.head(y).float())
