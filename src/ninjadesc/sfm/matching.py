"""Image pairs and descriptor matching for SfM (mutual nearest neighbours, optional ratio test)."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import torch

from ninjadesc.utils import NinjaError


def match_descriptors(d1: torch.Tensor | np.ndarray, d2: torch.Tensor | np.ndarray, ratio: float = 0.0) -> np.ndarray:
    """Mutual nearest neighbours of unit descriptors ``(N, D)``, ``(M, D)`` in Euclidean distance,
    keeping (with ``ratio > 0``) only matches whose nearest distance is below ``ratio`` times the
    second nearest, both ways. Returns ``(K, 2)`` int64 index pairs."""
    a = torch.as_tensor(d1, dtype=torch.float32)
    b = torch.as_tensor(d2, dtype=torch.float32)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64)
    sim = a @ b.t()
    nn12, nn21 = sim.argmax(1), sim.argmax(0)
    i = torch.arange(len(a))
    keep = nn21[nn12] == i
    if ratio > 0:
        dist = torch.sqrt(torch.clamp(2 - 2 * sim, min=0))  # unit vectors: |a − b|² = 2 − 2 a·b
        if dist.shape[1] > 1:
            two = dist.topk(2, dim=1, largest=False).values
            keep &= two[:, 0] < ratio * two[:, 1]
        if dist.shape[0] > 1:
            two = dist.t().topk(2, dim=1, largest=False).values
            keep &= (two[:, 0] < ratio * two[:, 1])[nn12]
    return torch.stack([i[keep], nn12[keep]], 1).numpy()


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    return list(combinations(names, 2))


def read_pairs(path: str | Path, names: list[str]) -> list[tuple[str, str]]:
    """An image-pair list: one ``name1 name2`` per line (hloc's format; ``#`` comments). Refuses
    names that are not images of the scene; drops repeats and self-pairs."""
    path = Path(path)
    if not path.is_file():
        raise NinjaError(f"pair list {path} does not exist")
    known = set(names)
    pairs: dict[frozenset, tuple[str, str]] = {}
    for k, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#")[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise NinjaError(f"{path}:{k}: a pair line holds two image names, got {line!r}")
        bad = [p for p in parts if p not in known]
        if bad:
            raise NinjaError(f"{path}:{k}: {bad[0]!r} is not an image of the scene")
        if parts[0] != parts[1]:
            pairs.setdefault(frozenset(parts), (parts[0], parts[1]))
    if not pairs:
        raise NinjaError(f"pair list {path} holds no pairs")
    return list(pairs.values())
