"""The learned inverse Ψ: an MLP that maps NinjaDesc back to its base descriptor.

It is the ``inverse-mlp`` attack (a regressor trained on an attacker's own photos, whose output a
raw-descriptor attacker inverts) and, with ``joint_stage.inverse_ratio > 0``, the second adversary
of stage 3, whose error Θ maximises.

Shapes: NinjaDescs ``(N, dim)`` in, L2-normalised base descriptors ``(N, out_dim)`` out (``out_dim``
defaults to ``dim``; a NinjaNet with a smaller output maps 128 → 64, say, and Ψ 64 → 128).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ninjadesc.utils import NinjaError, make_generator, progress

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
                opt: torch.optim.Optimizer | None = None, batch: int = INVERSE_BATCH,
                g: torch.Generator | None = None, desc: str = "inverse MLP") -> InverseMLP:
    """Train ``mlp`` for ``steps`` Adam steps on random batches of rows of ``ninja`` → ``base``
    (both (N, D), on any device; each batch moves to Ψ's). ``g``: the batch stream to continue
    (a fresh one from ``seed`` if None)."""
    opt = opt or torch.optim.Adam(mlp.parameters(), lr=INVERSE_LR)
    g = g or make_generator(seed, "inverse-mlp")
    dev = next(mlp.parameters()).device
    for _ in progress(range(steps), desc=desc, unit="step"):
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


INVERSE_CONVERGED_GAIN = 0.01  # a round that lowers the best validation error by less than this share ...
INVERSE_PATIENCE = 2  # ... this many rounds in a row: converged (one such round can be noise)


def train_inverse_converged(ninja: torch.Tensor, base: torch.Tensor, val_ninja: torch.Tensor, val_base: torch.Tensor,
                            round_steps: int, max_steps: int, seed: int,
                            device: torch.device | str = "cpu") -> tuple[InverseMLP, dict]:
    """The ``inverse-mlp`` attack's regressor, trained until its error on the attacker's validation
    photos (``val_ninja`` → ``val_base``, ``(M, dim)`` / ``(M, out_dim)``) stops falling.

    Rounds of ``round_steps`` Adam steps, one optimiser and one batch stream throughout (so the first
    round is :func:`train_inverse_mlp`'s fit), each followed by the validation error. Training stops
    once ``INVERSE_PATIENCE`` rounds in a row each lower the best error so far by less than
    ``INVERSE_CONVERGED_GAIN`` of it (converged), or when the next round would pass ``max_steps``
    (≤ ``round_steps``: one round, a fixed budget). The weights of the round with the lowest
    validation error are returned, with the curve
    ``{"steps": [...], "val_error": [...], "steps_run", "best_step", "converged", "rule"}``.
    """
    if val_ninja.shape[0] == 0:
        raise NinjaError("the attacker's validation photos have no keypoints, so the learned inverse cannot "
                         "tell when it has converged; give --val-images photos with keypoints")
    if round_steps < 1:
        raise NinjaError(f"attack.inverse_mlp_steps must be at least 1 (the regressor's steps per round), "
                         f"got {round_steps}")
    torch.manual_seed(seed)
    mlp = InverseMLP(ninja.shape[1], out_dim=base.shape[1]).to(device)
    opt = torch.optim.Adam(mlp.parameters(), lr=INVERSE_LR)
    g = make_generator(seed, "inverse-mlp")
    steps, errors, best, best_state, flat = [], [], float("inf"), None, 0
    for r in range(max(1, max_steps // round_steps)):
        fit_inverse(mlp, ninja, base, round_steps, seed, opt, g=g, desc=f"inverse MLP (round {r + 1})")
        with torch.no_grad():
            err = float(inverse_error(mlp(val_ninja.to(device)), val_base.to(device)))
        steps.append((r + 1) * round_steps)
        errors.append(err)
        if not math.isfinite(err):  # no later round can recover from it: stop now, not at the cap
            break
        flat = flat + 1 if r and (best - err) < INVERSE_CONVERGED_GAIN * best else 0
        if err < best:
            best, best_state = err, {k: v.detach().clone() for k, v in mlp.state_dict().items()}
        if flat >= INVERSE_PATIENCE:
            break
    if best_state is None:
        raise NinjaError(f"the learned inverse's validation error is {errors[-1]} after {steps[-1]} steps: "
                         "the descriptors under attack hold NaN or infinite values")
    mlp.load_state_dict(best_state)
    return mlp.eval(), {"steps": steps, "val_error": errors, "steps_run": steps[-1],
                        "best_step": steps[errors.index(best)], "converged": flat >= INVERSE_PATIENCE,
                        "rule": f"{INVERSE_PATIENCE} rounds of {round_steps} steps in a row each lower the best "
                                f"validation error by < {INVERSE_CONVERGED_GAIN:.0%}"}
