"""The three training stages of NinjaDesc (docs/protocols.md; Algorithm 1 corrected).

1. Utility initialisation: NinjaNet Θ on patch pairs (base frozen), SOS loss; keep the epoch with
   the lowest validation FPR95.
2. Inversion initialisation: Φ on sparse maps of stage-1 NinjaDescs (Θ frozen); keep the best
   validation SSIM (the same routine that trains every fresh attacker).
3. Joint adversarial training, per step:
   (i)  Θ-step: ``L_util(patch batch; Θ) − λ · L_recon(image batch; Θ, Φ)`` with Φ frozen (eval
        mode, no gradient into its weights);
   (ii) Φ-step: ``L_recon(image batch; Θ′, Φ)`` with Θ′ — the just-updated Θ, in eval mode as it
        will be deployed — detached.
   With ``joint_stage.inverse_ratio`` μ > 0 (and λ > 0) a second adversary joins: Ψ, the learned
   inverse (NinjaDesc → base descriptor, the ``inverse-mlp`` attack's MLP). The Θ-step then minimises
   ``L_util − λ · (L_recon + μ · L_inv(image batch; Θ, Ψ))`` — μ is relative to λ, so λ stays the one
   privacy knob and λ = 0 has no adversary at all — and (iii) a Ψ-step minimises ``L_inv`` on the
   Φ-step's keypoints with Θ′ detached. Ψ starts as the attack does: fitted to the Θ that
   stage 3 starts from, on every training keypoint (``attack.inverse_mlp_steps`` steps). With
   ``joint_stage.inverse_target = image`` L_inv is instead ``L_recon(image batch; Φ_b ∘ Ψ ∘ Θ)``,
   Φ_b a raw-base attacker trained once at the stage's start (stage 2's budget, on the base
   descriptors) and frozen: the learned-inverse attack's own pipeline.
   With ``joint_stage.utility_projection`` the adversaries' share of the Θ-step's gradient is
   projected off L_util's wherever the two conflict (:func:`project_off_utility`) — on every step,
   or with ``joint_stage.projection_floor`` only on steps whose L_util is above it, so that Θ may
   spend matching down to that level and no further.
   With ``joint_stage.train_noise`` σ every NinjaDesc of stage 3 — in L_util, in the adversaries'
   terms and in their own steps, in validation — carries the noise it will be sent with
   (:class:`SentNinja`), so Θ learns to match through it and Φ, Ψ attack what a server receives.
   Adam optimisers, one per network. The last epoch is kept (``joint_stage.select=last``;
   ``fpr95`` is the paper's rule, which ignores privacy); every epoch logs both validation curves —
   FPR95 and the co-trained adversary's SSIM, with L_util and L_recon (and Ψ's error) — so the
   choice can be inspected. With λ = 0 the Θ-steps are exactly stage-1 steps (the adversarial
   terms are skipped, not multiplied by zero).
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ninjadesc.config import Config
from ninjadesc.engine import DistInfo, Stage, epoch_batches, grouped_batches, run_stage, unwrap, wrap_ddp
from ninjadesc.evaluation.image_metrics import batch_metrics, summarise
from ninjadesc.evaluation.patch_metrics import fpr95, pair_distances
from ninjadesc.features.noise import add_noise
from ninjadesc.features.samples import SampleSet
from ninjadesc.features.sparse import SparseMaps
from ninjadesc.inverter import InversionBudget, predict, recon_loss_from_config, train_inversion
from ninjadesc.losses import ReconstructionLoss, UtilityTerms, utility_loss
from ninjadesc.models.inverse import (INVERSE_LR, InverseMLP, draw_batch, fit_inverse, inverse_error, inverse_step,
                                     train_inverse_mlp)
from ninjadesc.models.inversion import apply_inversion, build_inversion
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.training.data import LabelledDescriptors, PairDescriptors, pair_sources
from ninjadesc.utils import NinjaError, amp_dtype, autocast, make_generator, progress, stable_int

log = logging.getLogger("ninjadesc")
PAIR_STREAM = "pairs"  # the patch-pair order depends on (seed, epoch) only, in stage 1 and stage 3


class MultiForward(nn.Module):
    """Runs NinjaNet on several inputs as **one** concatenated batch and splits the output.

    One forward per step is what DistributedDataParallel expects, and it keeps NinjaNet's
    BatchNorm honest: every input of a step is normalised with the same batch statistics, taken
    from the first ``stats_inputs`` inputs (the anchors and positives), and the running statistics
    that eval mode (deployment) uses are updated once per step from them — never from whichever
    batch came last. So the image keypoints of a Θ-step do not shift the deployed normalisation,
    and a λ = 0 step is exactly a stage-1 step (without ``joint_stage.train_noise``)."""

    def __init__(self, net: nn.Module, stats_inputs: int = 2):
        super().__init__()
        self.net = net
        self.stats_inputs = stats_inputs

    def forward(self, *xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        rows = sum(x.shape[0] for x in xs[: self.stats_inputs])
        out = self.net(torch.cat(xs), stats_rows=rows)
        return tuple(out.split([x.shape[0] for x in xs]))


class SentNinja(nn.Module):
    """NinjaNet followed by the noise its descriptors are sent with (``joint_stage.train_noise``,
    :func:`~ninjadesc.features.noise.add_noise`, through which gradients flow): what stage 3's loss
    terms see. The same parameters, modes and calls (``forward(x, stats_rows)``, ``encode``) as the
    NinjaNet it wraps; checkpoints hold the NinjaNet alone."""

    def __init__(self, net: NinjaNet, sigma: float):
        super().__init__()
        self.net, self.sigma = net, sigma

    def forward(self, x: torch.Tensor, stats_rows: int | None = None) -> torch.Tensor:
        return add_noise(self.net(x, stats_rows=stats_rows), self.sigma)

    def encode(self, x: torch.Tensor, batch: int = 65536) -> torch.Tensor:
        return add_noise(self.net.encode(x, batch), self.sigma)


def train_noise(cfg: Config) -> float:
    """``joint_stage.train_noise``, checked: 0 (off) or a positive σ."""
    sigma = cfg.joint_stage.train_noise
    if not (math.isfinite(sigma) and sigma >= 0):
        raise NinjaError(f"joint_stage.train_noise must be 0 (off) or a positive sigma, got {sigma}")
    return sigma


def sent_descriptors(ninja: NinjaNet, cfg: Config) -> nn.Module:
    """What stage 3's loss terms see: ``ninja`` itself, or under ``joint_stage.train_noise`` its
    descriptors as sent (:class:`SentNinja`)."""
    sigma = train_noise(cfg)
    return SentNinja(ninja, sigma) if sigma else ninja


def pair_batches(pairs: PairDescriptors, batch: int, cfg: Config, epoch: int, d: DistInfo,
                 n_steps: int | None = None):
    """The patch-pair batches of an epoch: random (``pairs.group_size=0``) or made of chunks cut
    from one photo each. Stage 1 and stage 3 draw from the same stream, so λ = 0 replays stage 1
    (without ``joint_stage.train_noise``)."""
    gs = cfg.pairs.group_size
    if gs and any(kind == "phototour" for kind, _ in pair_sources(cfg)):
        # a PhotoTour group is one 3D point: a chunk of it would hold only matching patches
        raise NinjaError("pairs.group_size needs pairs cut from photos (pairs.source=generated); "
                         "set pairs.group_size=0 for PhotoTour")
    if gs:
        return grouped_batches(pairs.group, batch, gs, cfg.runtime.seed, PAIR_STREAM, epoch, d, n_steps)
    return epoch_batches(len(pairs), batch, cfg.runtime.seed, PAIR_STREAM, epoch, d, n_steps)


def validate_fpr95(ninja: NinjaNet, val: LabelledDescriptors) -> float:
    """FPR95 of NinjaDesc on labelled validation pairs (the evaluation module's single FPR95)."""
    x, y = ninja.encode(val.x), ninja.encode(val.y)
    return fpr95(pair_distances(x, y), val.label)


def utility_terms(cfg: Config) -> UtilityTerms:
    """L_util's settings as ``utility_stage`` sets them (the same in stage 1 and stage 3)."""
    sc = cfg.utility_stage
    if not 0 < sc.margin <= 2:
        raise NinjaError(f"utility_stage.margin must be in (0, 2] (a distance between unit descriptors), got {sc.margin}")
    for key in ("keep_base", "keep_neighbours"):
        if getattr(sc, key) < 0:
            raise NinjaError(f"utility_stage.{key} must be 0 (off) or positive, got {getattr(sc, key)}")
    if sc.neighbour_temperature <= 0:
        raise NinjaError(f"utility_stage.neighbour_temperature must be positive, got {sc.neighbour_temperature}")
    return UtilityTerms(sc.margin, sc.keep_base, sc.keep_neighbours, sc.neighbour_temperature)


def validate_util(ninja: NinjaNet, val: LabelledDescriptors, batch: int, terms: UtilityTerms | None = None) -> float:
    """Mean ``L_util`` (:func:`~ninjadesc.losses.utility_loss`) of eval-mode NinjaDesc over the positive
    validation pairs, in batches of ``batch`` (the training batch, so that its hardest-in-batch
    mining is comparable)."""
    a, p = val.x[val.label], val.y[val.label]
    x, y = ninja.encode(a), ninja.encode(p)
    losses = [float(utility_loss(x[i:i + batch], y[i:i + batch], a[i:i + batch], p[i:i + batch], terms)[0])
              for i in range(0, x.shape[0] - 1, batch) if x[i:i + batch].shape[0] >= 2]
    return sum(losses) / len(losses) if losses else float("nan")


@torch.no_grad()
def batched_recon(recon: ReconstructionLoss, pred: torch.Tensor, target: torch.Tensor, batch: int,
                  dev: torch.device, amp: torch.dtype | None) -> float:
    """Mean L_recon over image batches (a perceptual backbone on a whole set at once would not fit)."""
    tot = 0.0
    for i in range(0, pred.shape[0], batch):
        with autocast(dev, amp):
            r, _ = recon(pred[i:i + batch].to(dev), target[i:i + batch].to(dev))
        tot += float(r) * pred[i:i + batch].shape[0]
    return tot / max(1, pred.shape[0])


def joint_lr(cfg: Config) -> float:
    return cfg.joint_stage.lr_sift if cfg.base == "sift" else cfg.joint_stage.lr


def theta_step_amp(cfg: Config, amp: torch.dtype | None) -> torch.dtype | None:
    """The autocast dtype of the Θ-step's pass through Φ: stage 3's ``amp``, or None (fp32) where
    ``joint_stage.theta_amp`` is off."""
    return amp if cfg.joint_stage.theta_amp else None


def inverse_weight(cfg: Config, lam: float) -> float:
    """Ψ's term's own weight in the Θ-step: λ · ``joint_stage.inverse_ratio`` (0 without λ: no Ψ)."""
    return lam * cfg.joint_stage.inverse_ratio


# --------------------------------------------------------------------------- stage 1
def stage_utility(ninja: NinjaNet, pairs: PairDescriptors, val: LabelledDescriptors, cfg: Config, folder: Path,
                  d: DistInfo, resume: bool = False, metadata: dict | None = None) -> dict[str, Any]:
    sc = cfg.utility_stage
    seed = cfg.runtime.seed
    dev = d.device
    ninja.to(dev)
    model = wrap_ddp(MultiForward(ninja), d)
    opt = torch.optim.Adam(ninja.parameters(), lr=sc.lr, betas=(0.9, 0.999))
    n_steps = max(1, len(pairs) // sc.batch)
    terms = utility_terms(cfg)

    def train_epoch(epoch: int) -> dict[str, float]:
        tot = {"loss": 0.0, "fos": 0.0, "sos": 0.0}  # and every other part utility_loss reports
        bar = progress(pair_batches(pairs, sc.batch, cfg, epoch, d), total=n_steps,
                       desc=f"stage 1 utility {epoch + 1}/{sc.epochs}", unit="step")
        steps = 0
        for idx in bar:
            xa, xp = pairs.a[idx].to(dev), pairs.p[idx].to(dev)
            a, p = model(xa, xp)
            loss, parts = utility_loss(a, p, xa, xp, terms)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot["loss"] += float(loss.detach())
            for k, v in parts.items():
                tot[k] = tot.get(k, 0.0) + v
            steps += 1
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        return {k: v / max(1, steps) for k, v in tot.items()}

    def validate(epoch: int) -> dict[str, float]:
        f = validate_fpr95(ninja, val)
        return {"score": f, "fpr95": f}

    stage = Stage("stage1_utility", {"ninjanet": ninja}, {"ninjanet": opt}, sc.epochs, train_epoch, validate,
                  higher_is_better=False, seed=seed, metadata=metadata or {})
    return run_stage(stage, folder, d, resume)


# --------------------------------------------------------------------------- stage 2
def encoded_samples(ninja: NinjaNet, base_samples: SampleSet) -> SampleSet:
    """``base_samples`` with Θ's (eval mode) NinjaDescs as its descriptors (photos shared, not copied)."""
    return base_samples.with_desc(ninja.encode(base_samples.desc[base_samples.valid]))


def stage_inversion(ninja: NinjaNet, train: SampleSet, val: SampleSet, cfg: Config, folder: Path, d: DistInfo,
                    resume: bool = False, metadata: dict | None = None,
                    recon: ReconstructionLoss | None = None) -> tuple[nn.Module, dict[str, Any]]:
    ninja.eval()
    return train_inversion(encoded_samples(ninja, train), encoded_samples(ninja, val), cfg,
                           InversionBudget.stage2(cfg), folder, d, cfg.runtime.seed, "stage2_inversion",
                           resume, metadata, recon=recon)


# --------------------------------------------------------------------------- stage 3
def _sparse_maps(enc: torch.Tensor, batch: dict[str, torch.Tensor], size: int) -> SparseMaps:
    """Sparse maps of an image batch whose valid keypoints carry the descriptors ``enc`` (V, D)."""
    desc, valid = batch["desc"], batch["valid"]
    full = torch.zeros(desc.shape[0], desc.shape[1], enc.shape[-1], device=desc.device, dtype=enc.dtype)
    full[valid] = enc
    return SparseMaps(batch["px"], full, valid, size)


def theta_step(ninja: NinjaNet, theta: nn.Module, phi: nn.Module, opt: torch.optim.Optimizer, lam: float,
               a: torch.Tensor, p: torch.Tensor, batch: dict[str, torch.Tensor], recon: ReconstructionLoss,
               size: int, amp: torch.dtype | None = None, psi: nn.Module | None = None,
               mu: float = 0.0, terms: UtilityTerms | None = None, project: bool = False,
               floor: float = 0.0, phi_base: nn.Module | None = None) -> dict[str, float]:
    """(i) One Θ-step: minimise ``L_util(a, p; Θ) − λ·L_recon(batch; Θ, Φ) − μ·L_inv(batch; Θ, Ψ)``
    with Φ and Ψ frozen. ``lam`` and ``mu`` are the two terms' own weights (:func:`stage_joint`
    passes μ = λ · ``joint_stage.inverse_ratio``); ``terms`` are L_util's settings
    (:func:`utility_terms`, the same as in stage 1). With ``project`` the adversarial terms'
    gradient is projected off L_util's where they conflict (:func:`project_off_utility`), on the
    steps whose L_util is above ``floor`` (0: on every step). With ``phi_base`` (a frozen raw-base
    attacker) Ψ's term is the reconstruction loss of ``phi_base`` fed Ψ's estimates instead of
    Ψ's error (``joint_stage.inverse_target = image``).

    ``theta`` is Θ wrapped for one forward per step (:class:`MultiForward`, DDP when distributed);
    Φ runs in eval mode and ``backward(inputs=Θ's parameters)`` leaves the adversaries' weights'
    gradients alone. A term whose weight is 0 is skipped, so with λ = μ = 0 the step is exactly a
    stage-1 step (``ninja`` and ``theta`` without :class:`SentNinja`'s noise).
    """
    dev = a.device
    ninja.train()
    phi.eval()
    out = {"recon_theta": 0.0, "inverse_theta": 0.0}
    loss = torch.zeros((), device=dev)
    adversarial = lam != 0 or mu != 0
    project = project and adversarial
    ddp = isinstance(theta, nn.parallel.DistributedDataParallel)
    if adversarial:
        # Θ in full precision, as in stage 1; only Φ and the loss under autocast. The projection
        # takes two gradients instead of one backward, so DDP must not sync them itself
        x = batch["desc"][batch["valid"]]
        with theta.no_sync() if project and ddp else contextlib.nullcontext():
            za, zp, enc = theta(a, p, x)
        if lam != 0:
            with autocast(dev, amp):
                r, _ = recon(apply_inversion(phi, _sparse_maps(enc, batch, size)), batch["image"])
            loss = loss - lam * r
            out["recon_theta"] = float(r.detach())
        if mu != 0:
            psi.eval()
            est = psi(enc)
            if phi_base is None:
                inv = inverse_error(est, x)
            else:
                with autocast(dev, amp):
                    inv, _ = recon(apply_inversion(phi_base, _sparse_maps(est, batch, size)), batch["image"])
            loss = loss - mu * inv
            out["inverse_theta"] = float(inv.detach())
    else:
        za, zp = theta(a, p)
    util, _ = utility_loss(za, zp, a, p, terms)
    opt.zero_grad(set_to_none=True)
    params = list(ninja.parameters())
    if project:
        g_util, g_adv = _flat_grad(util, params, retain=True), _flat_grad(loss, params)
        u = util.detach().reshape(1)
        if ddp:  # the mean over ranks, as DDP's own all-reduce gives it, before the projection
            both = torch.cat([g_util, g_adv, u])
            torch.distributed.all_reduce(both)
            g_util, g_adv, u = (both / torch.distributed.get_world_size()).split([g_util.numel()] * 2 + [1])
        g_adv, diag = project_off_utility(g_util, g_adv, active=bool(u > floor))
        _set_grad(params, g_util + g_adv)
        out.update(diag)
    else:
        (util + loss).backward(inputs=params)
    opt.step()
    out["util"] = float(util.detach())
    return out


def _flat_grad(loss: torch.Tensor, params: list[nn.Parameter], retain: bool = False) -> torch.Tensor:
    """∂loss/∂params as one flat vector (zeros for parameters the loss does not reach)."""
    grads = torch.autograd.grad(loss, params, retain_graph=retain, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(q)).reshape(-1) for g, q in zip(grads, params)])


def _set_grad(params: list[nn.Parameter], flat: torch.Tensor) -> None:
    for q, g in zip(params, flat.split([q.numel() for q in params])):
        q.grad = g.view_as(q).clone()


def project_off_utility(g_util: torch.Tensor, g_adv: torch.Tensor,
                        active: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
    """The adversarial gradient ``g_adv`` (of ``−λ·L_recon − μ·L_inv``) with its component along
    L_util's gradient ``g_util`` removed when the two conflict (``g_util · g_adv < 0``: a step down
    ``g_adv`` would raise L_util) and ``active``, else unchanged; both flat (P,). After the
    projection ``g_util · g_adv = 0``, so the adversaries move Θ only along directions that leave
    L_util unchanged at first order (for a plain gradient step; Adam's per-parameter scaling bends it).

    Also returns the step's diagnostics: ``cos_adv_util``, the cosine of the two gradients before the
    projection, ``adv_to_util``, the ratio of their norms, and ``projected`` (1.0 or 0.0)."""
    dot = torch.dot(g_util, g_adv)
    nu, na = g_util.norm(), g_adv.norm()
    conflict = bool(dot < 0) and active
    diag = {"cos_adv_util": float(dot / (nu * na).clamp_min(1e-30)), "adv_to_util": float(na / nu.clamp_min(1e-30)),
            "projected": float(conflict)}
    if conflict and nu > 0:
        g_adv = g_adv - (dot / nu.square()) * g_util
    return g_adv, diag


def encode_valid(ninja: NinjaNet, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Θ′ (eval mode, as deployed, no gradient) on the valid keypoints of an image batch: (V, D)."""
    ninja.eval()
    with torch.no_grad():
        return ninja(batch["desc"][batch["valid"]])


def phi_step(ninja: NinjaNet, phi: nn.Module, phi_fwd: nn.Module, opt: torch.optim.Optimizer,
             batch: dict[str, torch.Tensor], recon: ReconstructionLoss, size: int,
             amp: torch.dtype | None = None) -> float:
    """(ii) One Φ-step: minimise ``L_recon(batch; Θ′, Φ)`` with Θ′ (eval mode, as deployed) detached.

    ``phi_fwd`` is Φ itself, or its DDP wrapper when distributed."""
    enc = encode_valid(ninja, batch)
    phi.train()
    with autocast(enc.device, amp):
        r, _ = recon(apply_inversion(phi_fwd, _sparse_maps(enc, batch, size)), batch["image"])
    opt.zero_grad(set_to_none=True)
    r.backward()
    opt.step()
    return float(r.detach())


def probe_inverse(ninja: NinjaNet, train, enc_val: torch.Tensor, base_val: torch.Tensor, cfg: Config) -> float:
    """The validation error (:func:`inverse_error`) of a fresh learned inverse fitted from scratch to
    the current Θ on every training keypoint, as the ``inverse-mlp`` attack fits it (same regressor,
    steps and seed): the attack Ψ has to keep up with. ``enc_val``, ``base_val``: ``(N, dim)``
    NinjaDescs and base descriptors of the validation keypoints. Leaves every random stream alone."""
    x = train.desc[train.valid]
    dev = enc_val.device
    with torch.no_grad():
        enc = ninja.encode(x.to(dev))
    # validation runs under no_grad; the probe's own fit needs gradients
    with torch.random.fork_rng(devices=[]), torch.enable_grad():
        fresh = train_inverse_mlp(enc, x, cfg.attack.inverse_mlp_steps, cfg.runtime.seed, dev)  # the attack's own fit
    with torch.no_grad():
        return float(inverse_error(fresh(enc_val), base_val))


def psi_step(ninja: NinjaNet, psi: nn.Module, opt: torch.optim.Optimizer, batch: dict[str, torch.Tensor]) -> float:
    """(iii) One Ψ-step: minimise ``L_inv(batch; Θ′, Ψ)`` with Θ′ (eval mode) detached."""
    return float(inverse_step(psi, opt, encode_valid(ninja, batch), batch["desc"][batch["valid"]]))


def psi_pool_steps(ninja: NinjaNet, psi: nn.Module, opt: torch.optim.Optimizer, pool: torch.Tensor, n: int,
                   g: torch.Generator) -> None:
    """``n`` further Ψ-steps, each on a random batch of ``pool`` (``(N, dim)`` base descriptors of
    training keypoints) drawn as the inverse-mlp attack draws its batches, through Θ′ as deployed."""
    dev = next(unwrap(psi).parameters()).device
    ninja.eval()
    for _ in range(n):
        x = pool[draw_batch(pool.shape[0], g)].to(dev)
        with torch.no_grad():
            enc = ninja(x)
        inverse_step(psi, opt, enc, x)


def _groups(it, k: int):
    """Consecutive groups of ``k`` items of an iterator."""
    group = []
    for x in it:
        group.append(x)
        if len(group) == k:
            yield group
            group = []


INVERSE_TARGETS = ("descriptor", "image")  # joint_stage.inverse_target


def inverse_target(cfg: Config) -> str:
    """``joint_stage.inverse_target``, checked (``prepare`` calls it before minutes of preparation)."""
    t = cfg.joint_stage.inverse_target
    if t not in INVERSE_TARGETS:
        raise NinjaError(f"unknown joint_stage.inverse_target {t!r}; choose one of {', '.join(INVERSE_TARGETS)}")
    return t


def base_attacker(train: SampleSet, val: SampleSet, cfg: Config, folder: Path, d: DistInfo, resume: bool,
                  metadata: dict | None, recon: ReconstructionLoss) -> nn.Module:
    """Φ_b of ``joint_stage.inverse_target = image``: the config's inversion network trained on the
    base descriptors themselves (stage 2's budget and selection, into ``folder``, resumable), frozen."""
    phi_b, _ = train_inversion(train, val, cfg, InversionBudget.stage2(cfg), folder, d, cfg.runtime.seed,
                               "stage3_base_inversion", resume, metadata, recon=recon)
    return phi_b.eval().requires_grad_(False)


def joint_inversion(cfg: Config) -> nn.Module:
    """A fresh Φ of stages 2–3: the config's inversion network on NinjaDesc's ``ninja.output_dim`` channels."""
    return build_inversion(cfg.inversion.arch, cfg.ninja.output_dim, cfg.inversion.widths, cfg.inversion.pretrained,
                           cfg.inversion.weights)


def joint_inverse(cfg: Config) -> InverseMLP:
    """A fresh Ψ of stage 3: NinjaDesc (``ninja.output_dim``) → base descriptor (``ninja.dim``)."""
    return InverseMLP(cfg.ninja.output_dim, out_dim=cfg.ninja.dim)


def reset_adversary(phi: nn.Module, opt: torch.optim.Optimizer, cfg: Config, seed: int, step: int) -> None:
    """Re-initialise Φ from scratch (seeded by the step) and forget its optimiser state, so that Θ
    keeps meeting a freshly trained adversary instead of adapting to one."""
    with torch.random.fork_rng(devices=[]):  # the dropout RNG stream stays as it was
        torch.manual_seed(stable_int(seed, "phi_reset", step) % (2**63))
        fresh = joint_inversion(cfg)
    unwrap(phi).load_state_dict(fresh.state_dict())
    opt.state.clear()


# the per-step diagnostics of the projected Θ-step, averaged into each epoch's log
PROJECTION_LOG = ("cos_adv_util", "adv_to_util", "projected")

# the joint-stage settings a checkpoint must share to be resumed
JOINT_RESUME_KEYS = ("lr", "lr_sift", "lr_phi", "steps_per_epoch", "patch_batch", "image_batch", "phi_steps",
                     "phi_reset_every", "phi_warmup", "select", "inverse_ratio")


def joint_resume_metadata(cfg: Config) -> dict[str, Any]:
    """The settings a stage-3 checkpoint must share with the config that resumes it: the joint
    stage's :data:`JOINT_RESUME_KEYS`, and L_util's settings where they differ from the paper's
    (only then, so that checkpoints from before those options still resume), and the utility
    projection where it is on (likewise), and an fp32 Θ-step where it is asked for (likewise)."""
    jc, terms = cfg.joint_stage, utility_terms(cfg)
    joint = {k: getattr(jc, k) for k in JOINT_RESUME_KEYS}
    if terms.margin != 1.0:
        joint["margin"] = terms.margin
    if terms.keep_base:
        joint["keep_base"] = terms.keep_base
    if terms.keep_neighbours:
        joint["keep_neighbours"] = terms.keep_neighbours
        joint["neighbour_temperature"] = terms.temperature
    if jc.utility_projection:
        joint["utility_projection"] = True
        joint["projection_floor"] = jc.projection_floor
    if not jc.theta_amp:
        joint["theta_amp"] = False
    if jc.psi_steps != 1:
        joint["psi_steps"] = jc.psi_steps
    if jc.train_noise:
        joint["train_noise"] = jc.train_noise
    if inverse_target(cfg) != "descriptor":
        joint["inverse_target"] = jc.inverse_target
    return joint


def stage_joint(ninja: NinjaNet, phi: nn.Module, lam: float, pairs: PairDescriptors, val_pairs: LabelledDescriptors,
                train: SampleSet, val: SampleSet, cfg: Config, folder: Path, d: DistInfo, resume: bool = False,
                metadata: dict | None = None, recon: ReconstructionLoss | None = None) -> dict[str, Any]:
    jc = cfg.joint_stage
    seed = cfg.runtime.seed
    dev = d.device
    amp = amp_dtype(cfg.runtime.amp, dev)
    theta_amp = theta_step_amp(cfg, amp)
    ninja.to(dev)
    phi.to(dev)
    sent = sent_descriptors(ninja, cfg)  # what the loss terms see; the checkpoints keep `ninja` itself
    theta = wrap_ddp(MultiForward(sent), d)
    phi_fwd = wrap_ddp(phi, d)
    lr = joint_lr(cfg)
    opt_theta = torch.optim.Adam(ninja.parameters(), lr=lr, betas=(0.9, 0.999))
    opt_phi = torch.optim.Adam(phi.parameters(), lr=jc.lr_phi if jc.lr_phi is not None else lr,
                               betas=(0.9, 0.999))
    recon = recon or recon_loss_from_config(cfg, dev)
    size = train.size

    if jc.phi_steps < 1:
        raise NinjaError(f"joint_stage.phi_steps must be at least 1, got {jc.phi_steps}")
    if jc.inverse_ratio < 0:
        raise NinjaError(f"joint_stage.inverse_ratio must be 0 (off) or positive, got {jc.inverse_ratio}")
    if jc.psi_steps < 1:
        raise NinjaError(f"joint_stage.psi_steps must be at least 1, got {jc.psi_steps}")
    mu = inverse_weight(cfg, lam)  # none without λ, so λ = 0 trains no Ψ
    terms = utility_terms(cfg)
    project = bool(jc.utility_projection)
    if jc.projection_floor < 0:
        raise NinjaError(f"joint_stage.projection_floor must be 0 (project every step) or a positive L_util, "
                         f"got {jc.projection_floor}")
    models, optimizers = {"ninjanet": ninja, "phi": phi}, {"ninjanet": opt_theta, "phi": opt_phi}
    psi = opt_psi = None
    if mu:
        with torch.random.fork_rng(devices=[]):  # Ψ's initialisation leaves the other streams alone
            torch.manual_seed(stable_int(seed, "psi") % (2**63))
            psi = joint_inverse(cfg).to(dev)
        opt_psi = torch.optim.Adam(psi.parameters(), lr=INVERSE_LR)
        models["psi"], optimizers["psi"] = psi, opt_psi
    psi_fwd = wrap_ddp(psi, d) if psi is not None else None
    phi_base = None
    if psi is not None and inverse_target(cfg) == "image":  # beside stage3_joint, so a resume finds it
        phi_base = base_attacker(train, val, cfg, Path(folder).parent / "stage3_base_inversion", d, resume,
                                 metadata, recon)
    psi_pool = train.desc[train.valid] if psi is not None and jc.psi_steps > 1 else None

    def fit_psi() -> None:
        """Ψ's start: the attack's learned inverse of the current Θ, fitted on every training keypoint."""
        x = train.desc[train.valid]
        with torch.no_grad():
            enc = sent.encode(x)
        fit_inverse(psi, enc, x, cfg.attack.inverse_mlp_steps, seed, opt_psi)

    def train_epoch(epoch: int) -> dict[str, float]:
        tot = {"util": 0.0, "recon_theta": 0.0, "recon_phi": 0.0}
        if psi is not None:
            tot.update(inverse_theta=0.0, inverse_psi=0.0)
            if epoch == 0:  # a fresh stage (a resumed one restores Ψ from its checkpoint)
                fit_psi()
        k = jc.phi_steps
        pairs_it = pair_batches(pairs, jc.patch_batch, cfg, epoch, d, jc.steps_per_epoch)
        image_batches = epoch_batches(len(train), jc.image_batch, seed, "joint_images", epoch, d,
                                      jc.steps_per_epoch * k)
        bar = progress(zip(pairs_it, _groups(image_batches, k)), total=jc.steps_per_epoch,
                       desc=f"stage 3 joint λ={lam:g} {epoch + 1}/{jc.epochs}", unit="step")
        for i, (pidx, iidxs) in enumerate(bar):
            step = epoch * jc.steps_per_epoch + i
            batches = [{key: v.to(dev) for key, v in train[idx].items()} for idx in iidxs]
            t = theta_step(sent, theta, phi, opt_theta, lam, pairs.a[pidx].to(dev), pairs.p[pidx].to(dev),
                           batches[0], recon, size, theta_amp, psi, mu, terms=terms, project=project,
                           floor=jc.projection_floor, phi_base=phi_base)
            for key in PROJECTION_LOG:
                if key in t:
                    tot[key] = tot.get(key, 0.0) + t[key]
            r = sum(phi_step(sent, phi, phi_fwd, opt_phi, b, recon, size, amp) for b in batches) / k
            if psi is not None:
                tot["inverse_theta"] += t["inverse_theta"]
                tot["inverse_psi"] += psi_step(sent, psi_fwd, opt_psi, batches[0])
                if jc.psi_steps > 1:  # seeded by the step, so a resumed run draws the same batches
                    psi_pool_steps(sent, psi_fwd, opt_psi, psi_pool, jc.psi_steps - 1,
                                   make_generator(seed, "psi_pool", d.rank, step))
            if jc.phi_reset_every and (step + 1) % jc.phi_reset_every == 0 and step + 1 < jc.epochs * jc.steps_per_epoch:
                # a fresh Φ, trained on the current Θ before the next Θ-step relies on it
                reset_adversary(phi, opt_phi, cfg, seed, step)
                warm = epoch_batches(len(train), jc.image_batch, seed, "phi_warmup", step, d, jc.phi_warmup)
                for idx in warm:
                    phi_step(sent, phi, phi_fwd, opt_phi, {key: v.to(dev) for key, v in train[idx].items()},
                             recon, size, amp)
            tot["util"] += t["util"]
            tot["recon_theta"] += t["recon_theta"]
            tot["recon_phi"] += r
            bar.set_postfix(util=f"{t['util']:.3f}", recon=f"{r:.3f}")
        ninja.train()
        return {key: v / jc.steps_per_epoch for key, v in tot.items()}

    def validate(epoch: int) -> dict[str, float]:
        f = validate_fpr95(sent, val_pairs)
        enc_val = encoded_samples(sent, val)
        pred = predict(phi, enc_val, cfg.attack.batch, dev, amp)
        m = summarise(batch_metrics(pred, val.images))
        r = batched_recon(recon, pred, val.images, cfg.attack.batch, dev, amp)
        u = validate_util(sent, val_pairs, jc.patch_batch, terms)
        out = {"score": f, "fpr95": f, "adversary_ssim": m["ssim"], "util": u, "recon": r, "objective": u - lam * r}
        enc = enc_val.desc[enc_val.valid].to(dev)  # Θ′ on val's keypoints, as Φ saw them above
        if psi is not None:
            est = psi(enc)
            out["inverse"] = float(inverse_error(est, val.desc[val.valid].to(dev)))
            if phi_base is None:
                out["objective"] -= mu * out["inverse"]
            else:  # the learned-inverse attack as Θ meets it: Φ_b's reconstructions from Ψ's estimates
                pred_b = predict(phi_base, val.with_desc(est), cfg.attack.batch, dev, amp)
                out["inverse_ssim"] = summarise(batch_metrics(pred_b, val.images))["ssim"]
                out["inverse_recon"] = batched_recon(recon, pred_b, val.images, cfg.attack.batch, dev, amp)
                out["objective"] -= mu * out["inverse_recon"]
        if jc.probe_every and (epoch + 1) % jc.probe_every == 0:
            out["probe_inverse"] = probe_inverse(sent, train, enc, val.desc[val.valid].to(dev), cfg)
        return out

    if jc.select not in ("last", "fpr95"):
        raise NinjaError(f"unknown joint_stage.select {jc.select!r}; use last or fpr95")
    joint = joint_resume_metadata(cfg)
    stage = Stage("stage3_joint", models, optimizers, jc.epochs, train_epoch, validate, higher_is_better=False,
                  seed=seed, metadata={**(metadata or {}), "lambda": lam, "joint": joint},
                  keep="last" if jc.select == "last" else "best")
    result = run_stage(stage, folder, d, resume)
    unwrap(phi).eval()
    return result
