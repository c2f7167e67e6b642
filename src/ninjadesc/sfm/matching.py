"""Image pairs and descriptor matching for SfM (mutual nearest neighbours, optional ratio test)."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import torch

from ninjadesc.evaluation.mma import mutual_nn
from ninjadesc.utils import NinjaError


def match_descriptors(d1: torch.Tensor | np.ndarray, d2: torch.Tensor | np.ndarray, ratio: float = 0.0) -> np.ndarray:
    """:func:`~ninjadesc.evaluation.mma.mutual_nn` (with its optional ratio test) of unit
    descriptors ``(N, D)``, ``(M, D)`` given as arrays: ``(K, 2)`` int64 index pairs."""
    return mutual_nn(torch.as_tensor(d1), torch.as_tensor(d2), ratio).numpy()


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
