"""NinjaNet Θ: the small encoder that maps a base descriptor to a NinjaDesc of the same size.

The paper's architecture (docs/protocols.md), at the defaults dim=128, hidden=256, N=1, dropout=0.1 (264,064 parameters)::

    pre : Linear(dim, h) → ReLU → BatchNorm1d(h) → Linear(h, dim)
    core: [Linear(dim, h) → ReLU → Linear(h, h) → ReLU → Linear(h, dim)] × N
    out : Dropout(p) → Linear(dim, h) → ReLU → Linear(h, dim)
    y   = L2-normalise(BN(out(core(pre(x)))))       BN: BatchNorm1d(dim, affine=False)

Every Linear is initialised orthogonally with zero bias.

``residual=True`` (an option, off by default) starts NinjaNet at the identity:
``y = L2-normalise(x + g · BN(out(core(pre(x)))))`` with one learnt scalar gate ``g`` initialised
at 0 (one parameter more), so training begins from the base descriptor's own utility.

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


class NinjaNet(nn.Module):
    """``forward(x (N, dim) unit base descriptors) -> (N, dim)`` unit NinjaDesc."""

    def __init__(self, dim: int = 128, hidden: int = 256, n_blocks: int = 1, dropout: float = 0.1,
                 residual: bool = False):
        super().__init__()
        self.dim = dim
        self.residual = residual
        self.pre = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.BatchNorm1d(hidden),
                                 nn.Linear(hidden, dim))
        self.core = nn.Sequential(*[
            nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, dim))
            for _ in range(n_blocks)
        ])
        self.out = nn.Sequential(nn.Dropout(dropout), nn.Linear(dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, dim))
        self.norm = nn.BatchNorm1d(dim, affine=False)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight)
                nn.init.zeros_(m.bias)
        if residual:
            self.gate = nn.Parameter(torch.zeros(()))

    @classmethod
    def from_conf(cls, c: NinjaConf) -> NinjaNet:
        return cls(c.dim, c.hidden, c.n_blocks, c.dropout, c.residual)

    def forward(self, x: torch.Tensor, stats_rows: int | None = None) -> torch.Tensor:
        """``stats_rows=k`` (training mode): the BatchNorms take their batch statistics — and update
        their running statistics — from the first ``k`` rows only, and normalise every row with
        them. Joint training passes patch pairs first and image keypoints after them, so the
        deployed normalisation is that of the matching patches, as in stage 1."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"NinjaNet expects {self.dim}-D descriptors, got {x.shape[-1]}-D")
        if x.shape[0] == 0:
            return x.new_zeros(0, self.dim)
        x = x.float()
        h = self.pre[3](_batch_norm(self.pre[2], self.pre[1](self.pre[0](x)), stats_rows))
        y = _batch_norm(self.norm, self.out(self.core(h)), stats_rows)
        if self.residual:
            y = x + self.gate * y
        return F.normalize(y.float(), dim=-1, eps=1e-12)

    @torch.no_grad()
    def encode(self, x: torch.Tensor, batch: int = 65536) -> torch.Tensor:
        """Inference on many descriptors (eval mode, chunked); restores the previous mode."""
        was = self.training
        self.eval()
        dev = next(self.parameters()).device
        out = [self(x[i:i + batch].to(dev)).cpu() for i in range(0, x.shape[0], batch)]
        self.train(was)
        return torch.cat(out) if out else x.new_zeros(0, self.dim)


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
