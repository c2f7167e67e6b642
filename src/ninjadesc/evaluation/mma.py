"""Homography matching: mean matching accuracy (MMA), the D2-Net protocol.

For every sequence, image 1 is matched to each image k: mutual nearest neighbours on descriptor
similarity (dot product of unit descriptors), image-1 keypoints warped with ``H_1_k``, and the share
of matches whose reprojection error is at most t pixels (a pair without matches scores 0). MMA(t)
is the mean over pairs, reported overall and for the ``i_`` and ``v_`` sequences separately (means
over their pairs), for t = 1 … 10, with the mean keypoints per image and matches per pair.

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


def warp_points(xy: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Apply a 3×3 homography to ``(N, 2)`` points (float64 result)."""
    h = torch.cat([xy.double(), torch.ones(xy.shape[0], 1, dtype=torch.float64)], dim=1) @ H.double().t()
    return h[:, :2] / h[:, 2:]


def match_errors(xy1: torch.Tensor, xy2: torch.Tensor, matches: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Reprojection error ``(M,)`` (float64, pixels of image 2) of each match ``(M, 2)`` under ``H``."""
    return (warp_points(xy1[matches[:, 0]], H) - xy2[matches[:, 1]].double()).norm(dim=1)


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

    def native(name: str, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        kp, desc, s = features_for_image(descriptor, name, img, cfg, detector)
        n_kp.append(len(kp))
        scales.append(min(s))
        return to_native(kp.xy, s), desc

    for seq in progress(sequences, desc=f"MMA {descriptor.label}", unit="seq"):
        xy1, d1 = native(f"{seq.name}/{seq.images[0].name}", seq.load(0))
        for k in range(1, len(seq.images)):
            xy2, d2 = native(f"{seq.name}/{seq.images[k].name}", seq.load(k))
            m = mutual_nn(d1, d2)
            acc = pair_accuracy(xy1, xy2, m, seq.H[k], thresholds)
            rows.append({"sequence": seq.name, "category": seq.category, "k": k + 1, "matches": int(m.shape[0]),
                         "accuracy": acc})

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


def to_native(xy: torch.Tensor, scale: tuple[float, float]) -> torch.Tensor:
    """Working-resolution pixels ``(N, 2)`` → native pixels of an image resized by ``(sx, sy)``."""
    return (xy.double() + 0.5) / torch.tensor(scale, dtype=torch.float64) - 0.5
