"""The two losses of NinjaDesc (docs/protocols.md).

Utility: the SOSNet loss — first-order triplet loss with hardest-in-batch negatives over four
distance matrices, plus the second-order similarity regulariser on a kNN mask. Means, not sums,
so that λ carries over between batch sizes.

Reconstruction: ``MAE(Î, I) + w · mean_k MSE(ψ_k(Î), ψ_k(I))`` with a frozen perceptual backbone ψ.

Optionally the utility loss also holds on to the base descriptor's arrangement, neither part of the
paper: all its pairwise similarities (:func:`base_similarity_loss`, ``utility_stage.keep_base``) or
each descriptor's nearest neighbours (:func:`neighbour_loss`, ``utility_stage.keep_neighbours``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

MINING_GUARD = 0.008  # distances at or below this are treated as duplicates, never as negatives
_EPS = 1e-6


def distance_matrix(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``D_ij = sqrt(|2 - 2 x_i·y_j| + 1e-6)`` for unit rows ``x (N, D)``, ``y (M, D)``."""
    return torch.sqrt((2.0 - 2.0 * x @ y.t()).abs() + _EPS)


def _knn_mask(d: torch.Tensor, k: int) -> torch.Tensor:
    """Boolean ``(N, N)``: the k nearest columns of each row, the diagonal excluded."""
    n = d.shape[0]
    d = d.detach().clone()
    d.fill_diagonal_(float("inf"))
    idx = torch.topk(d, k=min(k, n - 1), dim=1, largest=False).indices
    return torch.zeros(n, n, dtype=torch.bool, device=d.device).scatter_(1, idx, True)


def sos_loss(anchor: torch.Tensor, positive: torch.Tensor, margin: float = 1.0, knn: int = 8,
             return_parts: bool = False):
    """SOSNet utility loss for N matching pairs of unit descriptors ``(N, D)``.

    ``L_FOS = mean_i max(0, margin + d+_i - d-_i)^2`` with ``d+_i = LR_ii`` and ``d-_i`` the
    hardest of row i of LR, row i of L, column i of LR and column i of R (mined on detached copies,
    excluding the diagonal and entries <= 0.008). ``R_SOS = mean_i sqrt(sum_j A_ij (L_ij - R_ij)^2
    + 1e-6)`` with A the symmetrised kNN mask of L, R and LR, diagonal removed.
    """
    n = anchor.shape[0]
    if n < 2:
        raise ValueError("the SOS loss needs at least two pairs per batch")
    L = distance_matrix(anchor, anchor)
    R = distance_matrix(positive, positive)
    LR = distance_matrix(anchor, positive)
    d_pos = LR.diagonal()

    eye = torch.eye(n, dtype=torch.bool, device=anchor.device)

    def hardest(d: torch.Tensor) -> torch.Tensor:
        """Index of the hardest valid negative in each row of ``d`` (mined without gradient)."""
        m = d.detach().masked_fill(eye | (d.detach() <= MINING_GUARD), float("inf"))
        return m.argmin(dim=1)

    rows = torch.arange(n, device=anchor.device)
    candidates = torch.stack([
        LR[rows, hardest(LR)],  # min_j LR_ij
        L[rows, hardest(L)],  # min_j L_ij
        LR.t()[rows, hardest(LR.t())],  # min_j LR_ji
        R.t()[rows, hardest(R.t())],  # min_j R_ji
    ], dim=1)
    # Rows whose candidates were all excluded (every entry a duplicate) have no negative.
    usable = torch.stack([
        ((~eye) & (d.detach() > MINING_GUARD)).any(1) for d in (LR, L, LR.t(), R.t())
    ], dim=1)
    d_neg = candidates.masked_fill(~usable, float("inf")).min(dim=1).values
    fos = F.relu(margin + d_pos - d_neg).pow(2)
    fos = fos[torch.isfinite(d_neg)].mean() if torch.isfinite(d_neg).any() else d_pos.sum() * 0

    with torch.no_grad():
        a = _knn_mask(L, knn) | _knn_mask(R, knn) | _knn_mask(LR, knn)
        a = (a | a.t()) & ~eye
    sos = torch.sqrt(((L - R).pow(2) * a).sum(dim=1) + _EPS).mean()
    total = fos + sos
    if return_parts:
        return total, {"fos": float(fos.detach()), "sos": float(sos.detach())}
    return total


def base_similarity_loss(z: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean squared change of the pairwise cosine similarities from base descriptors ``x (N, D0)``
    to their NinjaDescs ``z (N, D)`` (unit rows), over the ``N (N − 1)`` off-diagonal pairs.

    Whole-image matching keeps a match only when it is a *mutual* nearest neighbour among every
    keypoint of both images, so it depends on how all descriptors sit relative to each other, not
    only on the matching pairs the SOS loss sees; this term holds that arrangement near the base's.
    """
    n = z.shape[0]
    if n < 2:
        raise ValueError("the base-similarity loss needs at least two descriptors")
    xn = F.normalize(x.float(), dim=1)
    diff = z.float() @ z.float().t() - xn @ xn.t()
    sq = diff.pow(2)
    # the sum minus the diagonal: gathering the off-diagonal entries by a mask took 2.3× as long
    return (sq.sum() - sq.diagonal().sum()) / (n * (n - 1))


def neighbour_loss(z: torch.Tensor, x: torch.Tensor, temperature: float = 0.05) -> torch.Tensor:
    """Mean over the ``N`` descriptors of ``KL(P_i ‖ Q_i)``, where ``P_i`` is the softmax over
    ``j ≠ i`` of the base descriptors' cosine similarities ``x_i·x_j / temperature`` (``x (N, D0)``,
    normalised here) and ``Q_i`` the same for the NinjaDescs ``z (N, D)`` (unit rows).

    Mutual-nearest-neighbour matching of whole images, where most keypoints have no partner in the
    other image, rejects many wrong matches because SIFT's neighbourhoods are uneven: a few *hub*
    descriptors are the nearest neighbour of many, and only one of those can be mutual. This term
    asks NinjaDesc to keep each descriptor's nearest neighbours (the hubs with them); a small
    ``temperature`` looks only at the closest few.
    """
    n = z.shape[0]
    if n < 2:
        raise ValueError("the neighbour loss needs at least two descriptors")
    if temperature <= 0:
        raise ValueError("the neighbour loss's temperature must be positive")
    xn = F.normalize(x.float(), dim=1)
    # a large negative logit on the diagonal: a descriptor is not its own neighbour (exp → 0, and
    # unlike −inf it leaves log P − log Q finite there)
    off = torch.eye(n, device=z.device, dtype=torch.float32) * 1e4
    log_p = F.log_softmax((xn @ xn.t()) / temperature - off, dim=1)
    log_q = F.log_softmax((z.float() @ z.float().t()) / temperature - off, dim=1)
    return (log_p.exp() * (log_p - log_q)).sum(dim=1).mean()


@dataclass(frozen=True)
class UtilityTerms:
    """``L_util``'s settings (``utility_stage``'s): the SOS loss's triplet margin, and the weights of
    the optional :func:`base_similarity_loss` and :func:`neighbour_loss` with the latter's
    temperature. The defaults (margin 1, zero weights) are the paper's loss."""

    margin: float = 1.0
    keep_base: float = 0.0
    keep_neighbours: float = 0.0
    temperature: float = 0.05


def utility_loss(za: torch.Tensor, zp: torch.Tensor, a: torch.Tensor, p: torch.Tensor,
                 terms: UtilityTerms | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """``L_util``: the SOS loss of NinjaDesc pairs ``za, zp (N, D)`` at margin ``terms.margin``,
    plus, over all 2N descriptors and their base descriptors ``a, p (N, D0)``, ``terms.keep_base`` ×
    the base-similarity loss and ``terms.keep_neighbours`` × the neighbour loss; a term is skipped,
    not multiplied by zero, when its weight is 0. Returns the total and its parts."""
    terms = terms or UtilityTerms()
    total, parts = sos_loss(za, zp, margin=terms.margin, return_parts=True)
    if terms.keep_base or terms.keep_neighbours:
        z, x = torch.cat([za, zp]), torch.cat([a, p])
        if terms.keep_base:
            keep = base_similarity_loss(z, x)
            total = total + terms.keep_base * keep
            parts["keep"] = float(keep.detach())
        if terms.keep_neighbours:
            nb = neighbour_loss(z, x, terms.temperature)
            total = total + terms.keep_neighbours * nb
            parts["neighbours"] = float(nb.detach())
    return total, parts


class ReconstructionLoss(nn.Module):
    """``MAE(pred, target) + weight * mean_k MSE(psi_k(pred), psi_k(target))``.

    pred, target: ``(B, 3, H, W)`` in [0, 1]. ``backbone`` is a frozen module returning a list of
    feature maps, or None for MAE only. ``forward`` returns the total and its parts.
    """

    def __init__(self, backbone: nn.Module | None = None, weight: float = 1.0):
        super().__init__()
        self.backbone = backbone
        self.weight = weight

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        mae = (pred.float() - target.float()).abs().mean()
        if self.backbone is None or self.weight == 0:
            return mae, {"mae": float(mae.detach()), "perceptual": 0.0}
        with torch.no_grad():
            ft = self.backbone(target)
        fp = self.backbone(pred)
        perc = torch.stack([F.mse_loss(a.float(), b.float()) for a, b in zip(fp, ft)]).mean()
        return mae + self.weight * perc, {"mae": float(mae.detach()), "perceptual": float(perc.detach())}
