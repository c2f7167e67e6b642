"""Sparse feature maps: descriptors written at their keypoints' pixels, zeros elsewhere.

Collision rule: when two keypoints of one image fall on the same map pixel, the one that comes
first in the keypoint order — the stronger detector response, since keypoints are sorted by
response — writes its descriptor; the others are dropped for that map. The keypoint mask is kept
explicitly (a descriptor can legitimately sum to zero).
"""

from __future__ import annotations

from typing import NamedTuple

import torch


def map_pixels(xy: torch.Tensor, scale: float, size: int) -> torch.Tensor:
    """Integer map pixel of each keypoint: ``floor((xy + 0.5) * scale)`` clamped to the map.

    xy: ``(..., 2)`` in source pixels (pixel-centre convention). With ``scale = 1/2`` the 2×2
    block of source pixels that is averaged into one map pixel maps onto that pixel.
    """
    return torch.floor((xy + 0.5) * scale).long().clamp_(0, size - 1)


class SparseMaps(NamedTuple):
    """A batch of sparse maps kept as their keypoints: what :func:`sparse_map` would scatter.

    px: ``(B, K, 2)`` long map pixels (x, y); desc: ``(B, K, C)``; valid: ``(B, K)`` bool; size: S.
    An inversion network whose first layer is a 3×3 convolution runs that layer on the keypoints
    alone (:func:`sparse_conv3x3`) instead of on ``(B, C, S, S)`` maps that are ~98 % zeros.
    """

    px: torch.Tensor
    desc: torch.Tensor
    valid: torch.Tensor
    size: int

    def dense(self) -> torch.Tensor:
        """The ``(B, C, S, S)`` maps themselves (channels-last memory)."""
        return sparse_map(self.px, self.desc, self.valid, self.size)[0]


def _winning(px: torch.Tensor, valid: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``lin (B, K)`` flat pixel index into ``B·S·S`` (padding → the dump slot ``B·S·S``) and
    ``win (B, K)`` bool, the keypoints that write their pixel under the collision rule."""
    b, k = valid.shape
    s = size
    dev = valid.device
    lin = (torch.arange(b, device=dev)[:, None] * (s * s) + px[..., 1] * s + px[..., 0])
    lin = torch.where(valid, lin, torch.full_like(lin, b * s * s))
    rank = torch.arange(k, device=dev).expand(b, k)
    first = torch.full((b * s * s + 1,), k, dtype=torch.long, device=dev)
    first.scatter_reduce_(0, lin.flatten(), rank.flatten(), reduce="amin")
    return lin, (first[lin] == rank) & valid


def sparse_map(px: torch.Tensor, desc: torch.Tensor, valid: torch.Tensor,
               size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Scatter descriptors into ``(B, C, S, S)`` maps.

    px: ``(B, K, 2)`` long map pixels (x, y); desc: ``(B, K, C)``; valid: ``(B, K)`` bool (padding
    is False). Returns ``maps (B, C, S, S)`` (channels-last memory, differentiable w.r.t. desc) and
    ``mask (B, 1, S, S)`` float with 1 at written pixels. Keypoint order decides collisions: the
    lowest index among the keypoints on one pixel wins.
    """
    b, k, c = desc.shape
    s = size
    dev = desc.device
    lin, win = _winning(px.to(dev), valid.to(dev), s)
    lin_w = lin[win]
    flat = desc.new_zeros(b * s * s, c)
    flat = flat.index_put((lin_w,), desc[win])
    maps = flat.view(b, s, s, c).permute(0, 3, 1, 2)
    mask = torch.zeros(b * s * s, device=dev, dtype=desc.dtype)
    mask[lin_w] = 1
    return maps, mask.view(b, 1, s, s)


def sparse_conv3x3(weight: torch.Tensor, maps: SparseMaps) -> torch.Tensor:
    """``conv2d(maps.dense(), weight, padding=1)`` (no bias), computed from the keypoints alone.

    weight: ``(O, C, 3, 3)``. A keypoint at pixel (y, x) with descriptor d adds ``W[:, :, i, j] · d``
    to output pixel (y − i + 1, x − j + 1); outside the map is the zero padding. Returns
    ``(B, O, S, S)`` float32 in channels-last memory, differentiable w.r.t. ``weight`` and
    ``maps.desc``; equal to the dense convolution up to float rounding, at a fraction of its cost
    (K·C·9·O multiply-adds per image instead of S²·C·9·O, and no dense map to build or cast).
    """
    b, _, c = maps.desc.shape
    s, o = maps.size, weight.shape[0]
    dev = maps.desc.device
    px, valid = maps.px.to(dev), maps.valid.to(dev)
    _, win = _winning(px, valid, s)
    img = torch.arange(b, device=dev)[:, None].expand_as(valid)[win]
    x, y = px[..., 0][win], px[..., 1][win]
    with torch.autocast(dev.type, enabled=False):  # accumulate in float32, as the convolution does
        taps = (maps.desc[win].float() @ weight.float().permute(1, 2, 3, 0).reshape(c, 9 * o)).view(-1, 3, 3, o)
    out = taps.new_zeros(b * s * s, o)
    for i in range(3):
        for j in range(3):
            yy, xx = y - i + 1, x - j + 1
            inside = (yy >= 0) & (yy < s) & (xx >= 0) & (xx < s)
            out = out.index_add(0, (img * (s * s) + yy * s + xx)[inside], taps[:, i, j][inside])
    return out.view(b, s, s, o).permute(0, 3, 1, 2)


def winners(px: torch.Tensor, valid: torch.Tensor, size: int) -> torch.Tensor:
    """``(B, K)`` bool: which keypoints survive the collision rule (for inspection and tests)."""
    return _winning(px, valid, size)[1]
