"""Training and running an inversion network Φ on sparse descriptor maps.

The one routine behind both uses of Φ: the defender's adversary (training stages 2 and 3) and
every fresh attacker of ``ninjadesc attack``. It sits beside :mod:`ninjadesc.engine` so that
training and evaluation both use it and neither imports the other. Φ trains on (sparse map →
image) pairs of ``train`` samples, keeps the checkpoint with the best mean validation SSIM, and
:func:`predict` reconstructs any sample set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ninjadesc.config import Config
from ninjadesc.engine import DistInfo, Stage, epoch_batches, run_stage, wrap_ddp
from ninjadesc.evaluation.image_metrics import batch_metrics, summarise
from ninjadesc.features.samples import SampleSet
from ninjadesc.losses import ReconstructionLoss
from ninjadesc.models.inversion import build_inversion, invert
from ninjadesc.models.perceptual import build_perceptual
from ninjadesc.utils import NinjaError, amp_dtype, autocast, progress


@dataclass
class InversionBudget:
    """How a Φ is trained: architecture and optimisation budget (one place: the config)."""

    arch: str
    widths: list[int]
    lr: float
    batch: int
    steps: int
    val_every: int
    schedule: str = "constant"  # constant | cosine (decays to lr_floor·lr over the steps)

    @classmethod
    def attack(cls, cfg: Config, arch: str | None = None, steps: int | None = None) -> InversionBudget:
        a = cfg.attack
        # steps=0 scores the initial network as it is (an adaptive attacker's starting point)
        return cls(arch or a.arch, list(a.widths), a.lr, a.batch, a.steps if steps is None else steps, a.val_every,
                   a.lr_schedule)

    @classmethod
    def stage2(cls, cfg: Config) -> InversionBudget:
        s = cfg.inversion_stage
        return cls(cfg.inversion.arch, list(cfg.inversion.widths), s.lr, s.batch,
                   s.epochs * s.steps_per_epoch, s.steps_per_epoch)

    def lr_at(self, step: int) -> float:
        """The learning rate of step ``step`` (0-based): a pure function of the step, so resuming
        needs no scheduler state."""
        if self.schedule == "constant":
            return self.lr
        if self.schedule == "cosine":
            t = min(1.0, step / max(1, self.steps))
            return self.lr * (LR_FLOOR + (1 - LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * t)))
        raise NinjaError(f"unknown learning-rate schedule {self.schedule!r}; use constant or cosine")


LR_FLOOR = 0.02  # the cosine schedule ends at 2 % of the initial rate


def recon_loss_from_config(cfg: Config, device: torch.device) -> ReconstructionLoss:
    backbone = build_perceptual(cfg.recon.perceptual, cfg.recon.weights)
    return ReconstructionLoss(backbone, cfg.recon.perceptual_weight).to(device)


def to_channels_last(m: nn.Module) -> nn.Module:
    return m.to(memory_format=torch.channels_last)


# --------------------------------------------------------------------------- training Φ
def train_inversion(train: SampleSet, val: SampleSet, cfg: Config, budget: InversionBudget, folder: Path,
                    d: DistInfo, seed: int, stream: str = "attack", resume: bool = False,
                    metadata: dict[str, Any] | None = None, phi: nn.Module | None = None,
                    recon: ReconstructionLoss | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """Train Φ on ``train`` samples (their ``desc`` are the descriptors under test), selecting the
    checkpoint with the best mean SSIM on ``val``. Returns (Φ in eval mode, history)."""
    dev = d.device
    torch.manual_seed(seed)  # Φ's initial weights depend on the seed only
    if phi is None:
        phi = build_inversion(budget.arch, train.desc.shape[-1], budget.widths, cfg.inversion.pretrained,
                              cfg.inversion.weights)
    phi = to_channels_last(phi.to(dev))
    encoder_weights = getattr(phi, "encoder_weights", None)
    model = wrap_ddp(phi, d)
    opt = torch.optim.Adam(phi.parameters(), lr=budget.lr, betas=(0.9, 0.999))
    recon = recon or recon_loss_from_config(cfg, dev)
    amp = amp_dtype(cfg.runtime.amp, dev)
    size = train.size
    epochs = max(1, math.ceil(budget.steps / budget.val_every))

    def train_epoch(epoch: int) -> dict[str, float]:
        n_steps = min(budget.val_every, budget.steps - epoch * budget.val_every)
        tot = {"loss": 0.0, "mae": 0.0, "perceptual": 0.0}
        bar = progress(epoch_batches(len(train), budget.batch, seed, stream, epoch, d, n_steps),
                       total=n_steps, desc=f"{stream} {epoch + 1}/{epochs}", unit="step")
        for i, idx in enumerate(bar):
            for g in opt.param_groups:
                g["lr"] = budget.lr_at(epoch * budget.val_every + i)
            b = train[idx]
            with autocast(dev, amp):
                pred = invert(model, b["px"], b["desc"].to(dev), b["valid"], size)
                loss, parts = recon(pred, b["image"].to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot["loss"] += float(loss.detach())
            for k in ("mae", "perceptual"):
                tot[k] += parts[k]
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        return {k: v / max(1, n_steps) for k, v in tot.items()}

    def validate(epoch: int) -> dict[str, float]:
        pred = predict(phi, val, budget.batch, dev, amp)
        m = summarise(batch_metrics(pred, val.images))
        return {"score": m["ssim"], "ssim": m["ssim"], "psnr": m["psnr"], "mae": m["mae"]}

    stage = Stage(stream, {"phi": phi}, {"phi": opt}, epochs, train_epoch, validate, higher_is_better=True,
                  seed=seed, metadata=metadata or {})
    result = run_stage(stage, folder, d, resume=resume)
    result["encoder_weights"] = encoder_weights
    result["amp"] = str(amp).replace("torch.", "") if amp else "fp32"
    return phi.eval(), result


@torch.no_grad()
def predict(phi: nn.Module, samples: SampleSet, batch: int, device: torch.device,
            amp: torch.dtype | None = None) -> torch.Tensor:
    """Φ's reconstructions ``(N, 3, S, S)`` of a sample set (eval mode, batched)."""
    was = phi.training
    phi.eval()
    out = []
    for i in range(0, len(samples), batch):
        idx = torch.arange(i, min(i + batch, len(samples)))
        b = samples[idx]
        with autocast(device, amp):
            out.append(invert(phi, b["px"], b["desc"].to(device), b["valid"], samples.size).float().cpu())
    phi.train(was)
    return torch.cat(out) if out else torch.zeros(0, 3, samples.size, samples.size)
