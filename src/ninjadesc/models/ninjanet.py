"""NinjaNet Θ: the small encoder that maps a base descriptor to a NinjaDesc (by default of the same size).

The paper's architecture (docs/protocols.md), at the defaults dim=128, hidden=256, N=1, dropout=0.1 (264,064 parameters)::

    pre : Linear(dim, h) → ReLU → BatchNorm1d(h) → Linear(h, D)
    core: [Linear(D, h) → ReLU → Linear(h, h) → ReLU → Linear(h, D)] × N
    out : Dropout(p) → Linear(D, h) → ReLU → Linear(h, D)
    y   = L2-normalise(BN(out(core(pre(x)))))       BN: BatchNorm1d(D, affine=False)

with ``D = out_dim`` (default ``dim``: the paper's same-size NinjaDesc).

Every Linear is initialised orthogonally with zero bias.

``residual=True`` (an option, off by default) starts NinjaNet at the identity:
``y = L2-normalise(x + g · BN(out(core(pre(x)))))`` with one learnt scalar gate ``g`` initialised
at 0 (one parameter more), so training begins from the base descriptor's own utility. With
``out_dim < dim`` the skip path is a fixed projection ``P (D, dim)`` instead of the identity,
``y = L2-normalise(P·x + g · …)``, set by :meth:`NinjaNet.fit_skip` to the top principal directions
of the training descriptors (PCA keeps the most of their distances a ``D``-dimensional linear map
can), so training begins from PCA-reduced base descriptors.

The parameter-free BatchNorm before the normalisation is ours (HardNet and SOSNet end the same
way): without it the SOS loss contracted every NinjaDesc into a cap of the sphere about 0.01 wide
(its second-order term pulls all distances in when the hardest negatives are almost as close as
the positives), a descriptor whose distances no threshold can use and that low-precision
arithmetic destroys. It adds no parameters.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc.config import NinjaConf
from ninjadesc.utils import NinjaError


class NinjaNet(nn.Module):
    """``forward(x (N, dim) unit base descriptors) -> (N, out_dim)`` unit NinjaDesc."""

    def __init__(self, dim: int = 128, hidden: int = 256, n_blocks: int = 1, dropout: float = 0.1,
                 residual: bool = False, out_dim: int | None = None):
        super().__init__()
        out = out_dim or dim
        if not 0 < out <= dim:
            raise NinjaError(f"ninja.out_dim must be between 1 and the base's {dim} dimensions, got {out}")
        self.dim, self.out_dim = dim, out
        self.residual = residual
        self.pre = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.BatchNorm1d(hidden),
                                 nn.Linear(hidden, out))
        self.core = nn.Sequential(*[
            nn.Sequential(nn.Linear(out, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, out))
            for _ in range(n_blocks)
        ])
        self.out = nn.Sequential(nn.Dropout(dropout), nn.Linear(out, hidden), nn.ReLU(),
                                 nn.Linear(hidden, out))
        self.norm = nn.BatchNorm1d(out, affine=False)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight)
                nn.init.zeros_(m.bias)
        if residual:
            self.gate = nn.Parameter(torch.zeros(()))
            if out < dim:  # a stored buffer, not trained: fit_skip sets it before stage 1
                self.register_buffer("skip", torch.eye(out, dim))

    @classmethod
    def from_conf(cls, c: NinjaConf) -> NinjaNet:
        return cls(c.dim, c.hidden, c.n_blocks, c.dropout, c.residual, c.output_dim)

    @property
    def reduces(self) -> bool:
        """Whether the residual skip path is a projection (``out_dim < dim``)."""
        return hasattr(self, "skip")

    @torch.no_grad()
    def fit_skip(self, x: torch.Tensor) -> None:
        """Set the skip projection to the top ``out_dim`` principal directions of ``x (N, dim)``
        (the eigenvectors of their covariance with the largest eigenvalues, each signed so its
        largest entry is positive, for a deterministic result); a no-op without a projection."""
        if not self.reduces:
            return
        x = x.double()
        if x.ndim != 2 or x.shape[1] != self.dim or x.shape[0] < 2:
            raise NinjaError(f"fitting NinjaNet's skip projection needs (N ≥ 2, {self.dim}) descriptors, "
                             f"got {tuple(x.shape)}")
        _, vecs = torch.linalg.eigh(torch.cov(x.T))
        top = vecs.flip(1)[:, :self.out_dim].T  # (out_dim, dim), rows orthonormal
        sign = torch.sign(top.gather(1, top.abs().argmax(1, keepdim=True)))
        self.skip.copy_((top * sign).to(self.skip.dtype))

    def forward(self, x: torch.Tensor, stats_rows: int | None = None) -> torch.Tensor:
        """``stats_rows=k`` (training mode): the BatchNorms take their batch statistics — and update
        their running statistics — from the first ``k`` rows only, and normalise every row with
        them. Joint training passes patch pairs first and image keypoints after them, so the
        deployed normalisation is that of the matching patches, as in stage 1."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"NinjaNet expects {self.dim}-D descriptors, got {x.shape[-1]}-D")
        if x.shape[0] == 0:
            return x.new_zeros(0, self.out_dim)
        x = x.float()
        h = self.pre[3](_batch_norm(self.pre[2], self.pre[1](self.pre[0](x)), stats_rows))
        y = _batch_norm(self.norm, self.out(self.core(h)), stats_rows)
        if self.residual:
            y = (x @ self.skip.T if self.reduces else x) + self.gate * y
        return F.normalize(y.float(), dim=-1, eps=1e-12)

    @torch.no_grad()
    def encode(self, x: torch.Tensor, batch: int = 65536) -> torch.Tensor:
        """Inference on many descriptors (eval mode, chunked); restores the previous mode."""
        was = self.training
        self.eval()
        dev = next(self.parameters()).device
        out = [self(x[i:i + batch].to(dev)).cpu() for i in range(0, x.shape[0], batch)]
        self.train(was)
        return torch.cat(out) if out else x.new_zeros(0, self.out_dim)


def _batch_norm(bn: nn.BatchNorm1d, x: torch.Tensor, rows: int | None) -> torch.Tensor:
    """``bn(x)``, except that in training mode with ``rows`` set the statistics come from
    ``x[:rows]`` (same running-statistics update as ``nn.BatchNorm1d`` on those rows)."""
    if not bn.training or rows is None or rows >= x.shape[0]:
        return bn(x)
    ref = x[:rows]
    mean, var = ref.mean(0), ref.var(0, unbiased=False)
    with torch.no_grad():
        m = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked + 1)
        bn.running_mean.mul_(1 - m).add_(m * mean.detach())
        bn.running_var.mul_(1 - m).add_(m * ref.detach().var(0, unbiased=True))
        bn.num_batches_tracked.add_(1)
    y = (x - mean) / torch.sqrt(var + bn.eps)
    return y * bn.weight + bn.bias if bn.affine else y


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
