"""The registry of inversion architectures (attackers Φ), and the map → image step they share."""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn as nn

from ninjadesc.engine import unwrap
from ninjadesc.features.sparse import SparseMaps
from ninjadesc.models.unet import UNet
from ninjadesc.models.uresnet import UResNet
from ninjadesc.utils import NinjaError

ARCHS: dict[str, Callable[..., nn.Module]] = {
    "unet": lambda in_channels, widths, pretrained, weights: UNet(in_channels, widths),
    "uresnet": lambda in_channels, widths, pretrained, weights: UResNet(in_channels, pretrained, weights),
}


def build_inversion(arch: str, in_channels: int = 128, widths: list[int] | None = None,
                    pretrained: bool = True, weights: str | None = None) -> nn.Module:
    """An inversion network ``(B, C, S, S) maps -> (B, 3, S, S)`` images in [0, 1] (run it with
    :func:`apply_inversion`, which gives the UNet :class:`SparseMaps` instead)."""
    if arch not in ARCHS:
        raise NinjaError(f"unknown inversion architecture {arch!r}; choose one of {', '.join(ARCHS)}")
    return ARCHS[arch](in_channels, list(widths or [64, 128, 256, 512, 1024]), pretrained, weights)


def apply_inversion(phi: nn.Module, maps: SparseMaps) -> torch.Tensor:
    """``phi(maps)``: as :class:`SparseMaps` where the network takes them (``accepts_sparse_maps``,
    as UNet does; also through a DDP wrapper), as dense ``(B, C, S, S)`` maps otherwise."""
    return phi(maps if getattr(unwrap(phi), "accepts_sparse_maps", False) else maps.dense())


def invert(phi: nn.Module, px: torch.Tensor, desc: torch.Tensor, valid: torch.Tensor,
           size: int) -> torch.Tensor:
    """Run ``phi`` on the sparse maps of ``desc (B, K, C)`` at ``px (B, K, 2)`` (S × S)."""
    return apply_inversion(phi, SparseMaps(px, desc, valid, size))
