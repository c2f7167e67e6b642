"""UResNet inversion network (NinjaDesc supplementary), a stronger attacker than the UNet.

Four residual blocks squeeze the C-channel sparse map to 3 channels; a ResNet-50 encoder takes
that "image" (stem conv at H/2; bn + relu + layer1 + layer2 without the stem max-pool at H/4;
layer3 at H/8; layer4 at H/16); the decoder upsamples bilinearly ×2 and refines with residual
blocks, adding (not concatenating) the encoder features at each scale; one sigmoid at the end.
(The published code builds ResNet-101 whatever it is asked for and squashes twice.)
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

from ninjadesc.utils import NinjaError
from ninjadesc.weights import load_state_dict_file


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout))
        self.skip = nn.Identity() if cin == cout else nn.Sequential(
            nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


def resnet50_encoder(pretrained: bool, weights: str | Path | None) -> tuple[torchvision.models.ResNet, str]:
    """A torchvision ResNet-50 with ImageNet weights where available.

    Returns the network and where its weights came from: ``file:<name>``, ``imagenet`` (download)
    or ``random`` (no weights available: offline and no local file).
    """
    net = torchvision.models.resnet50(weights=None)
    if weights is not None:
        sd = load_state_dict_file(weights)
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
        missing, unexpected = net.load_state_dict(sd, strict=False)
        if unexpected or [k for k in missing if not k.startswith("fc.")]:
            raise NinjaError(f"{weights} is not a ResNet-50 state dict (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
        return net, f"file:{Path(weights).name}"
    if pretrained:
        try:
            w = torchvision.models.ResNet50_Weights.IMAGENET1K_V1
            net.load_state_dict(w.get_state_dict(progress=False))
            return net, "imagenet"
        except Exception:  # offline: fall back to a random encoder, recorded by the caller
            return net, "random"
    return net, "random"


class UResNet(nn.Module):
    """``forward(maps (B, C, S, S)) -> images (B, 3, S, S)`` in [0, 1]; S divisible by 16."""

    def __init__(self, in_channels: int = 128, pretrained: bool = True, weights: str | Path | None = None):
        super().__init__()
        c = in_channels
        self.squeeze = nn.Sequential(ResBlock(c, 64), ResBlock(64, 32), ResBlock(32, 16), ResBlock(16, 3))
        enc, self.encoder_weights = resnet50_encoder(pretrained, weights)
        self.stem = enc.conv1  # H/2, 64
        self.stage2 = nn.Sequential(enc.bn1, enc.relu, enc.layer1, enc.layer2)  # no max-pool: H/4, 512
        self.stage3 = enc.layer3  # H/8, 1024
        self.stage4 = enc.layer4  # H/16, 2048
        self.dec3 = ResBlock(2048, 1024)
        self.dec2 = ResBlock(1024, 512)
        self.dec1 = ResBlock(512, 64)
        self.dec0 = nn.Sequential(ResBlock(64, 32), ResBlock(32, 16))
        self.head = nn.Conv2d(16, 3, 1)

    @staticmethod
    def _up(x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % 16 or x.shape[-2] % 16:
            raise ValueError(f"UResNet input side must be divisible by 16, got {tuple(x.shape[-2:])}")
        s = self.squeeze(x)
        f1 = self.stem(s)
        f2 = self.stage2(f1)
        f3 = self.stage3(f2)
        f4 = self.stage4(f3)
        y = self.dec3(self._up(f4)) + f3
        y = self.dec2(self._up(y)) + f2
        y = self.dec1(self._up(y)) + f1
        y = self.dec0(self._up(y))
        return torch.sigmoid(self.head(y).float())
