"""Homography matching: mean matching accuracy (MMA), the D2-Net protocol.

For every sequence, image 1 is matched to each image k: mutual nearest neighbours on descriptor
similarity (dot product of unit descriptors), image-1 keypoints warped with ``H_1_k``, and the share
of matches whose reprojection error is at most t pixels (a pair without matches scores 0). MMA(t)
is the mean over pairs, reported overall and for the ``i_`` and ``v_`` sequences separately (means
over their pairs), for t = 1 … 10, with the mean keypoints per image and matches per pair.

Beside the protocol, two diagnostics of *why* a descriptor's precision moves (not part of MMA):
at 3 px, each pair's matches split into correct ones, wrong ones whose image-1 keypoint has a
partner (an image-2 keypoint within 3 px of its warp) and wrong ones whose keypoint has none; and
the *hubness* of the descriptors (:func:`hubness`). On hard pairs most keypoints have no partner,
and mutual nearest neighbours reject many of their matches because a few hub descriptors are
the nearest neighbour of many keypoints, of which at most one can be mutual.

Pixel convention: errors are measured in the sequence's **own (native) pixels**, as D2-Net does.
Keypoints are detected and described at a working resolution (longer side ≤ ``match_max_side``,
recorded in the result), then mapped back to native pixels (pixel centres at integers,
``x = (x' + 0.5) / s − 0.5``) and compared with the unscaled ``H_1_k``; so "3 px" means three
pixels of the original images whatever the working size.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ninjadesc.config import Config
from ninjadesc.data.sequences import Sequence
from ninjadesc.evaluation.spec import Descriptor, features_for_image
from ninjadesc.utils import progress


def mutual_nn(d1: torch.Tensor, d2: torch.Tensor, ratio: float = 0.0) -> torch.Tensor:
    """Mutual nearest neighbours of unit descriptors ``(N, D)``, ``(M, D)``: ``(K, 2)`` index pairs.
    With ``ratio > 0``, also Lowe's ratio test both ways: a match is kept only when its distance is
    below ``ratio`` times the second-nearest one, in each image (skipped where there is no second)."""
    if d1.shape[0] == 0 or d2.shape[0] == 0:
        return torch.zeros(0, 2, dtype=torch.long)
    sim = d1.float() @ d2.float().t()
    nn12 = sim.argmax(dim=1)
    nn21 = sim.argmax(dim=0)
    i = torch.arange(d1.shape[0])
    keep = nn21[nn12] == i
    if ratio > 0:
        dist = torch.sqrt(torch.clamp(2 - 2 * sim, min=0))  # unit vectors: |a − b|² = 2 − 2 a·b
        if dist.shape[1] > 1:
            two = dist.topk(2, dim=1, largest=False).values
            keep &= two[:, 0] < ratio * two[:, 1]
        if dist.shape[0] > 1:
            two = dist.t().topk(2, dim=1, largest=False).values
            keep &= (two[:, 0] < ratio * two[:, 1])[nn12]
    return torch.stack([i[keep], nn12[keep]], dim=1)


def match(d1: torch.Tensor, d2: torch.Tensor) -> torch.Tensor:
    """Mutual nearest neighbours of one image pair's descriptors: unit vectors ``(N, D)`` by
    similarity, lifted subspaces ``(N, m + 1, D)`` by the distance between subspaces."""
    if d1.ndim == 3:
        from ninjadesc.features.subspace import mutual_nn_distances, subspace_distances

        return mutual_nn_distances(subspace_distances(d1, d2))
    return mutual_nn(d1, d2)


def warp_points(xy: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Apply a 3×3 homography to ``(N, 2)`` points (float64 result)."""
    h = torch.cat([xy.double(), torch.ones(xy.shape[0], 1, dtype=torch.float64)], dim=1) @ H.double().t()
    return h[:, :2] / h[:, 2:]


def match_errors(xy1: torch.Tensor, xy2: torch.Tensor, matches: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Reprojection error ``(M,)`` (float64, pixels of image 2) of each match ``(M, 2)`` under ``H``."""
    return (warp_points(xy1[matches[:, 0]], H) - xy2[matches[:, 1]].double()).norm(dim=1)


BREAKDOWN_PX = 3.0  # the threshold of the match breakdown (MMA@3's)


def match_breakdown(xy1: torch.Tensor, xy2: torch.Tensor, matches: torch.Tensor, H: torch.Tensor,
                    t: float = BREAKDOWN_PX) -> dict[str, int]:
    """Counts for one pair at ``t`` pixels: ``correct`` matches, ``wrong_with_partner`` (wrong, but
    the image-1 keypoint has a partner: some image-2 keypoint within ``t`` of its warp),
    ``wrong_without_partner``, and ``with_partner``, the image-1 keypoints that have one."""
    if xy1.shape[0] == 0 or xy2.shape[0] == 0:
        partner = torch.zeros(xy1.shape[0], dtype=torch.bool)
    else:
        partner = torch.cdist(warp_points(xy1, H), xy2.double()).min(dim=1).values <= t
    ok = match_errors(xy1, xy2, matches, H) <= t if matches.shape[0] else torch.zeros(0, dtype=torch.bool)
    has = partner[matches[:, 0]]
    return {"correct": int(ok.sum()), "wrong_with_partner": int((~ok & has).sum()),
            "wrong_without_partner": int((~ok & ~has).sum()), "with_partner": int(partner.sum())}


def hubness(desc: torch.Tensor, k: int = 10, max_n: int = 4000, seed: int = 0) -> float:
    """Skewness of the k-occurrence distribution (Radovanović et al., JMLR 2010) of unit
    descriptors ``(N, D)``: how often each one is among the ``k`` nearest neighbours (by cosine,
    itself excluded) of the others. 0 for an even spread; large when a few descriptors are the
    neighbours of many. At most ``max_n`` descriptors, a seeded random subset. NaN below k + 2."""
    if desc.shape[0] > max_n:
        desc = desc[torch.randperm(desc.shape[0], generator=torch.Generator().manual_seed(seed))[:max_n]]
    n = desc.shape[0]
    if n < k + 2:
        return float("nan")
    sim = desc.double() @ desc.double().t()
    sim.fill_diagonal_(-float("inf"))
    occ = torch.bincount(sim.topk(k, dim=1).indices.flatten(), minlength=n).double()
    dev = occ - occ.mean()
    sd = dev.pow(2).mean().sqrt()
    return float(dev.pow(3).mean() / sd.pow(3)) if sd > 0 else 0.0


def pair_accuracy(xy1: torch.Tensor, xy2: torch.Tensor, matches: torch.Tensor, H: torch.Tensor,
                  thresholds: list[int]) -> list[float]:
    """Share of matches within each threshold (0 for every threshold when there is no match)."""
    if matches.shape[0] == 0:
        return [0.0 for _ in thresholds]
    err = match_errors(xy1, xy2, matches, H)
    return [float((err <= t).float().mean()) for t in thresholds]


def evaluate_mma(descriptor: Descriptor, sequences: list[Sequence], cfg: Config,
                 detector: str | None = None) -> dict[str, Any]:
    thresholds = list(range(1, cfg.eval.mma_thresholds + 1))
    rows: list[dict[str, Any]] = []
    n_kp: list[int] = []
    scales: list[float] = []
    descs: list[torch.Tensor] = []

    def native(name: str, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        kp, desc, s = features_for_image(descriptor, name, img, cfg, detector)
        n_kp.append(len(kp))
        scales.append(min(s))
        if desc.ndim == 2:  # hubness is a property of vectors (lifted subspaces have none)
            descs.append(desc.detach().float().cpu())
        return to_native(kp.xy, s), desc

    for seq in progress(sequences, desc=f"MMA {descriptor.label}", unit="seq"):
        xy1, d1 = native(f"{seq.name}/{seq.images[0].name}", seq.load(0))
        for k in range(1, len(seq.images)):
            xy2, d2 = native(f"{seq.name}/{seq.images[k].name}", seq.load(k))
            m = match(d1, d2)
            acc = pair_accuracy(xy1, xy2, m, seq.H[k], thresholds)
            rows.append({"sequence": seq.name, "category": seq.category, "k": k + 1, "matches": int(m.shape[0]),
                         "accuracy": acc, **match_breakdown(xy1, xy2, m, seq.H[k])})

    def mean_curve(sel: list[dict]) -> dict[str, float] | None:
        if not sel:
            return None
        a = np.mean([r["accuracy"] for r in sel], axis=0)
        return {str(t): float(v) for t, v in zip(thresholds, a)}

    return {
        "mma": mean_curve(rows),
        "mma_i": mean_curve([r for r in rows if r["category"] == "i"]),
        "mma_v": mean_curve([r for r in rows if r["category"] == "v"]),
        "mean_keypoints": float(np.mean(n_kp)) if n_kp else 0.0,
        "mean_matches": float(np.mean([r["matches"] for r in rows])) if rows else 0.0,
        # the breakdown at BREAKDOWN_PX, means per pair
        **{f"mean_{key}": float(np.mean([r[key] for r in rows])) if rows else 0.0
           for key in ("correct", "wrong_with_partner", "wrong_without_partner", "with_partner")},
        "breakdown_px": BREAKDOWN_PX,
        "hubness": _finite_or_none(hubness(torch.cat(descs))) if descs else None,  # pooled over every image
        "n_pairs": len(rows),
        "n_pairs_i": sum(r["category"] == "i" for r in rows),
        "n_pairs_v": sum(r["category"] == "v" for r in rows),
        "mma_pixels": "native",
        "working_max_side": cfg.images.match_max_side,
        "working_scale_range": [min(scales), max(scales)] if scales else None,
        "per_sequence": {seq.name: {"mma": mean_curve(sel), "n_pairs": len(sel),
                                    "mean_matches": float(np.mean([r["matches"] for r in sel]))}
                         for seq in sequences if (sel := [r for r in rows if r["sequence"] == seq.name])},
        "pairs": rows,
    }


def _finite_or_none(v: float) -> float | None:
    return v if np.isfinite(v) else None


def to_native(xy: torch.Tensor, scale: tuple[float, float]) -> torch.Tensor:
    """Working-resolution pixels ``(N, 2)`` → native pixels of an image resized by ``(sx, sy)``."""
    return (xy.double() + 0.5) / torch.tensor(scale, dtype=torch.float64) - 0.5
