"""The learned inverse Ψ: an MLP that maps NinjaDesc back to its base descriptor.

It is the ``inverse-mlp`` attack (a regressor trained on an attacker's own photos, whose output a
raw-descriptor attacker inverts) and, with ``joint_stage.inverse_ratio > 0``, the second adversary
of stage 3, whose error Θ maximises.

Shapes: descriptors ``(N, dim)`` in, L2-normalised ``(N, dim)`` out.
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

    def __init__(self, dim: int = 128, hidden: int = 512):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, dim))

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
    mlp.train()
    for _ in progress(range(steps), desc="inverse MLP", unit="step"):
        idx = torch.randint(0, ninja.shape[0], (min(batch, ninja.shape[0]),), generator=g)
        loss = inverse_error(mlp(ninja[idx].to(dev)), base[idx].to(dev))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return mlp.eval()


def train_inverse_mlp(ninja: torch.Tensor, base: torch.Tensor, steps: int, seed: int) -> InverseMLP:
    """A fresh Ψ (seeded) trained on ``ninja`` → ``base``: the ``inverse-mlp`` attack's regressor."""
    torch.manual_seed(seed)
    return fit_inverse(InverseMLP(ninja.shape[1]), ninja, base, steps, seed)
