"""Image pairs and descriptor matching for SfM and localisation (COLMAP's rule: cross-check, ratio, max distance)."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import torch

from ninjadesc.utils import NinjaError


CHUNK = 2048  # rows of the similarity computed at once: memory O(CHUNK × M), not O(N × M)


def _top2(x: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Best value, its index and the second-best value along ``dim`` (−inf where there is none)."""
    if x.shape[dim] >= 2:
        v, i = x.topk(2, dim=dim)
        return v.select(dim, 0), i.select(dim, 0), v.select(dim, 1)
    v, i = x.max(dim=dim)
    return v, i, torch.full_like(v, -float("inf"))


def match_descriptors(d1: torch.Tensor | np.ndarray, d2: torch.Tensor | np.ndarray, ratio: float = 0.0,
                      max_distance: float = 0.0, groups: torch.Tensor | np.ndarray | None = None,
                      chunk: int = CHUNK) -> np.ndarray:
    """COLMAP's SIFT matching rule on unit descriptors ``(N, D)``, ``(M, D)``: mutual nearest
    neighbours (cross-check) whose angular distance ``arccos(d1·d2)`` (radians) is at most
    ``max_distance`` and below ``ratio`` × the second-nearest one, each way (0 turns either test
    off; the ratio is skipped where there is no second neighbour).

    ``groups`` ``(M,)`` (ids in ``[0, G)``) matches against groups of rows instead, a group's
    similarity being its best row's: the second neighbour is then another *group* (a map's 3D
    point and not another view of the same one), and the result indexes groups.

    The similarity is computed ``chunk`` rows at a time. Returns ``(K, 2)`` int64 ``(i, j)``."""
    d1, d2 = torch.as_tensor(d1).float(), torch.as_tensor(d2).float()
    g = None if groups is None else torch.as_tensor(groups).long()
    n_cols = d2.shape[0] if g is None else (int(g.max()) + 1 if len(g) else 0)
    if d1.shape[0] == 0 or n_cols == 0:
        return np.zeros((0, 2), np.int64)
    best = torch.empty(d1.shape[0]), torch.empty(d1.shape[0], dtype=torch.long), torch.empty(d1.shape[0])
    col_v = torch.full((n_cols,), -float("inf"))  # running best / second-best per column
    col_i = torch.zeros(n_cols, dtype=torch.long)
    col_v2 = torch.full((n_cols,), -float("inf"))
    for s in range(0, d1.shape[0], chunk):
        sim = d1[s:s + chunk] @ d2.t()  # (c, M)
        if g is not None:
            sim = torch.full((sim.shape[0], n_cols), -float("inf")).scatter_reduce(
                1, g.expand(sim.shape[0], -1), sim, "amax")  # (c, G)
        v, i, v2 = _top2(sim, 1)
        best[0][s:s + len(v)], best[1][s:s + len(v)], best[2][s:s + len(v)] = v, i, v2
        cv, ci, cv2 = _top2(sim, 0)
        ci = ci + s
        new_best = cv > col_v
        col_v2 = torch.where(new_best, torch.maximum(col_v, cv2), torch.maximum(col_v2, cv))
        col_i = torch.where(new_best, ci, col_i)
        col_v = torch.where(new_best, cv, col_v)
    v, j, v2 = best
    i = torch.arange(d1.shape[0])
    keep = col_i[j] == i

    def angle(x: torch.Tensor) -> torch.Tensor:
        return torch.arccos(x.clamp(-1.0, 1.0))  # −inf (no second neighbour) → π: never rejects

    if max_distance > 0:
        keep &= angle(v) <= max_distance
    if ratio > 0:
        keep &= angle(v) < ratio * angle(v2)
        keep &= angle(col_v[j]) < ratio * angle(col_v2[j])
    return torch.stack([i[keep], j[keep]], dim=1).numpy()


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
