"""The learned inverse Ψ: an MLP that maps NinjaDesc back to its base descriptor.

It is the ``inverse-mlp`` attack (a regressor trained on an attacker's own photos, whose output a
raw-descriptor attacker inverts) and, with ``joint_stage.inverse_ratio > 0``, the second adversary
of stage 3, whose error Θ maximises.

Shapes: NinjaDescs ``(N, dim)`` in, L2-normalised base descriptors ``(N, out_dim)`` out (``out_dim``
defaults to ``dim``; a NinjaNet with a smaller output maps 128 → 64, say, and Ψ 64 → 128).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc.utils import make_generator, progress

INVERSE_LR = 1e-3  # Adam's rate for Ψ, in the attack and in stage 3
INVERSE_BATCH = 1024


class InverseMLP(nn.Module):
    """NinjaDesc → base descriptor regressor, L2-normalised output."""

    def __init__(self, dim: int = 128, hidden: int = 512, out_dim: int | None = None):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, out_dim or dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(x), dim=-1)


def inverse_error(estimate: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """Mean squared L2 distance between Ψ's estimates and the true base descriptors (both
    ``(N, dim)``, unit length, so in [0, 4]); Ψ's training loss."""
    return (estimate - base).pow(2).sum(1).mean()


def fit_inverse(mlp: InverseMLP, ninja: torch.Tensor, base: torch.Tensor, steps: int, seed: int,
                opt: torch.optim.Optimizer | None = None, batch: int = INVERSE_BATCH) -> InverseMLP:
    """Train ``mlp`` for ``steps`` Adam steps on random batches of rows of ``ninja`` → ``base``
    (both (N, D), on any device; each batch moves to Ψ's)."""
    opt = opt or torch.optim.Adam(mlp.parameters(), lr=INVERSE_LR)
    g = make_generator(seed, "inverse-mlp")
    dev = next(mlp.parameters()).device
    for _ in progress(range(steps), desc="inverse MLP", unit="step"):
        idx = draw_batch(ninja.shape[0], g, batch)
        inverse_step(mlp, opt, ninja[idx].to(dev), base[idx].to(dev))
    return mlp.eval()


def draw_batch(n_rows: int, g: torch.Generator, batch: int = INVERSE_BATCH) -> torch.Tensor:
    """Row indices of one inverse-MLP batch: ``min(batch, n_rows)`` draws with replacement."""
    return torch.randint(0, n_rows, (min(batch, n_rows),), generator=g)


def inverse_step(mlp: nn.Module, opt: torch.optim.Optimizer, enc: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """One optimiser step of ``mlp`` (train mode) on ``enc`` → ``base`` ((B, D) each, on its device);
    returns the step's loss, detached."""
    mlp.train()
    loss = inverse_error(mlp(enc), base)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach()


def train_inverse_mlp(ninja: torch.Tensor, base: torch.Tensor, steps: int, seed: int,
                      device: torch.device | str = "cpu") -> InverseMLP:
    """A fresh Ψ (seeded) trained on ``ninja`` → ``base`` on ``device``: the ``inverse-mlp`` attack's regressor."""
    torch.manual_seed(seed)
    return fit_inverse(InverseMLP(ninja.shape[1], out_dim=base.shape[1]).to(device), ninja, base, steps, seed)
