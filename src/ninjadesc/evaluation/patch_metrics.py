"""Patch-level utility metrics (docs/protocols.md): FPR95 and average precision.

FPR95: with the labelled pairs' descriptor distances, the threshold is the smallest distance that
keeps at least 95 % of the positives (the sorted positive distances at index ceil(0.95·n⁺) − 1,
i.e. the ceil(0.95·n⁺)-th smallest); FPR95 is the share of negatives at or below it. (The
published helper ranks pairs by negated distance, the wrong direction.)

AP: the area under the precision–recall curve by the trapezoid rule, as hpatches-benchmark
computes it — items ranked by descending score (stable, so ties keep their input order), the curve
starting at (recall 0, precision 1), and ``num_positives`` larger than the positives present when
some positives were never retrieved (they cap the reachable recall).
"""

from __future__ import annotations

import math

import numpy as np
import torch


def pair_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Row-wise L2 distances of two ``(N, D)`` descriptor sets."""
    return (x.float() - y.float()).norm(dim=1)


def fpr95(distances: torch.Tensor | np.ndarray, labels: torch.Tensor | np.ndarray) -> float:
    """False-positive rate at 95 % recall of labelled pairs (True = matching pair)."""
    d = np.asarray(distances, dtype=np.float64).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    if d.shape != y.shape:
        raise ValueError("distances and labels differ in length")
    pos, neg = np.sort(d[y]), d[~y]
    if pos.size == 0 or neg.size == 0:
        raise ValueError("FPR95 needs both positive and negative pairs")
    if not np.isfinite(d).all():
        raise ValueError("FPR95: distances contain NaN or inf")
    k = math.ceil(0.95 * pos.size)  # the k-th smallest positive keeps >= 95 % of them
    threshold = pos[k - 1]
    return float((neg <= threshold).mean())


def average_precision(scores: np.ndarray | torch.Tensor, labels: np.ndarray | torch.Tensor,
                      num_positives: int | None = None) -> float:
    """Trapezoid-rule AP of a ranking by descending ``scores`` (hpatches-benchmark definition)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).astype(bool).ravel()
    n_pos = int(y.sum()) if num_positives is None else int(num_positives)
    if n_pos < int(y.sum()):
        raise ValueError(f"num_positives={n_pos} is smaller than the {int(y.sum())} positives ranked")
    if n_pos <= 0:
        return 0.0
    order = np.argsort(-s, kind="mergesort")
    y = y[order]
    tp = np.concatenate([[0], np.cumsum(y)])
    fp = np.concatenate([[0], np.cumsum(~y)])
    recall = tp / max(n_pos, 1e-10)
    precision = np.maximum(tp, 1e-10) / np.maximum(tp + fp, 1e-10)
    return float(np.trapezoid(precision, recall) if hasattr(np, "trapezoid") else np.trapz(precision, recall))
