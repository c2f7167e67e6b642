"""``ninjadesc train``: the three stages into one run folder.

Run folder layout (every step talks through these files)::

    RUN/config.yaml                 the exact resolved config
    RUN/stage1_utility/             per-epoch checkpoint (last), best weights, log.json
    RUN/stage2_inversion/           likewise for Φ's initialisation
    RUN/stage3_joint/               likewise for the joint training
    RUN/stage3_base_inversion/      Φ_b, the raw-base attacker (``joint_stage.inverse_target = image`` only)
    RUN/ninjanet.safetensors        the selected NinjaNet (metadata: base, λ, preset)
    RUN/inversion.safetensors       the co-trained adversary (never used to measure privacy)
    RUN/metrics.json                validation history of every stage, times, settings

Stages 1 and 2 do not depend on λ: :func:`train_stages_12` can write them once into a shared
folder, and :func:`train_stage_3` start any number of λ runs from there (the benchmark does so).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config, config_difference
from ninjadesc.data.images import RUN_PHOTOS, ImageSet
from ninjadesc.engine import DistInfo, load_weights, save_weights
from ninjadesc.inverter import recon_loss_from_config
from ninjadesc.features.descriptors import BaseDescriptor, build_base
from ninjadesc.features.samples import SampleSet, prepare_samples
from ninjadesc.losses import ReconstructionLoss
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.training.data import LabelledDescriptors, PairDescriptors, utility_pairs
from ninjadesc.training.stages import (inverse_target, joint_inversion, stage_inversion, stage_joint, stage_utility,
                                       train_noise, utility_terms)
from ninjadesc.utils import NinjaError, environment, read_json, seed_everything, write_json

log = logging.getLogger("ninjadesc")


@dataclass
class TrainData:
    """Everything the stages consume, computed once: base descriptors of pairs and of crops."""

    cfg: Config
    base: BaseDescriptor
    pairs: PairDescriptors
    val_pairs: LabelledDescriptors
    train: SampleSet  # base descriptors, with mirrored copies when flips are on
    val: SampleSet
    recon: ReconstructionLoss
    seconds: float
    fingerprints: dict[str, str]  # content digests of the training / validation photos


def prepare(cfg: Config, train_images: ImageSet, val_images: ImageSet, d: DistInfo,
            cache_dir: str | Path | None = None, skip_bad: bool = False) -> TrainData:
    t0 = time.perf_counter()
    utility_terms(cfg)  # bad L_util settings are refused before minutes of preparation
    train_noise(cfg)
    inverse_target(cfg)
    seed_everything(cfg.runtime.seed)
    base = build_base(cfg.base, cfg.base_weights, "cpu")
    pairs, val_pairs = utility_pairs(cfg, base, train_images, val_images, cache_dir, skip_bad)
    train = prepare_samples(train_images, base, cfg, cfg.images.flip, cache_dir, skip_bad, "train crops")
    val = prepare_samples(val_images, base, cfg, False, cache_dir, skip_bad, "val crops")
    recon = recon_loss_from_config(cfg, d.device)
    fps = {"train_fingerprint": train_images.fingerprint(), "val_fingerprint": val_images.fingerprint()}
    return TrainData(cfg, base, pairs, val_pairs, train, val, recon, time.perf_counter() - t0, fps)


def _metadata(data: TrainData) -> dict[str, Any]:
    """Stored with every stage's weights; resuming or reusing stages refuses a mismatch."""
    return {"base": data.base.key, "preset": data.cfg.preset, "perceptual": data.cfg.recon.perceptual,
            "protocol": PROTOCOL_VERSION, **data.fingerprints}


SKIP_FIT_ROWS = 50_000  # about this many anchors (evenly strided, every photo) fit the skip projection's PCA


def train_stages_12(data: TrainData, folder: Path, d: DistInfo, resume: bool = False) -> tuple[NinjaNet, nn.Module, dict]:
    """Stages 1 and 2 into ``folder``; returns (Θ, Φ, their results)."""
    cfg = data.cfg
    folder = Path(folder)
    torch.manual_seed(cfg.runtime.seed)
    ninja = NinjaNet.from_conf(cfg.ninja)
    a = data.pairs.a
    ninja.fit_skip(a[::max(1, a.shape[0] // SKIP_FIT_ROWS)])  # a smaller NinjaDesc's PCA start (a resume reloads it)
    t0 = time.perf_counter()
    r1 = stage_utility(ninja, data.pairs, data.val_pairs, cfg, folder / "stage1_utility", d, resume, _metadata(data))
    r1["seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    phi, r2 = stage_inversion(ninja, data.train, data.val, cfg, folder / "stage2_inversion", d, resume,
                              _metadata(data), recon=data.recon)
    r2["seconds"] = time.perf_counter() - t0
    return ninja, phi, {"stage1_utility": r1, "stage2_inversion": r2}


# the settings stages 1–2 depend on (not stage 3's, nor the runtime's; another seed for stage 3 is fine)
STAGES12_SECTIONS = ("base", "base_weights", "images", "keypoints", "ninja", "inversion", "recon", "pairs",
                     "utility_stage", "inversion_stage")
# ... and the seed: the settings stage 1–2 checkpoints must share to be resumed or reused
STAGES12_RESUME_SECTIONS = (*STAGES12_SECTIONS, "runtime.seed")


def stages_12_mismatch(folder: Path, cfg: Config) -> str | None:
    """Why the stage 1–2 checkpoints in ``folder`` cannot be resumed under ``cfg``, as a sentence;
    None where they can or where there are none. Their weights record only the base, preset and
    photos, so another stage-1–2 setting (an SOS margin, a patch count) or seed is read from the
    ``config.yaml`` they were trained under."""
    folder = Path(folder)
    started = any((folder / s / "last.safetensors").is_file() for s in STAGE_FOLDERS[:2])
    if not started or not (folder / "config.yaml").is_file():
        return None
    return config_difference(Config.load(folder / "config.yaml"), cfg, STAGES12_RESUME_SECTIONS)


def load_stages_12(data: TrainData, folder: Path) -> tuple[NinjaNet, nn.Module]:
    """Θ and Φ as selected by stages 1 and 2 in ``folder`` (a run folder or a bench ``stages12``);
    refuses stages trained on another base, preset or stage-1–2 settings."""
    cfg = data.cfg
    folder = Path(folder)
    files = [folder / "stage1_utility" / "best.safetensors", folder / "stage2_inversion" / "best.safetensors"]
    if not all(f.is_file() for f in files):
        raise NinjaError(f"{folder} holds no finished stages 1–2 (expected {files[0].relative_to(folder)} and "
                         f"{files[1].relative_to(folder)})")
    if (folder / "config.yaml").is_file():
        why = config_difference(Config.load(folder / "config.yaml"), cfg, STAGES12_SECTIONS)
        if why is not None:
            raise NinjaError(f"{folder} trained stages 1–2 with other settings ({why}); train stages 1–2 for "
                             f"these settings or start stage 3 from a matching folder")
    ninja = NinjaNet.from_conf(cfg.ninja)
    phi = joint_inversion(cfg)
    for f, mods in zip(files, ({"ninjanet": ninja}, {"phi": phi})):
        meta = load_weights(f, mods)
        for key, want in _metadata(data).items():
            want = want if isinstance(want, str) else json.dumps(want)
            if meta.get(key) != want:
                raise NinjaError(f"{f} was trained with {key}={meta.get(key)}, this run uses {want}; train stages 1–2 "
                                 f"for these settings or start stage 3 from a matching folder")
    return ninja, phi


def stages_12_results(folder: Path) -> dict[str, Any]:
    """The stage 1–2 results recorded in ``folder`` (bench ``stages12.json`` or a run's metrics.json)."""
    folder = Path(folder)
    for name in ("stages12.json", "metrics.json"):
        if (folder / name).is_file():
            m = read_json(folder / name)
            m = m.get("stages", m)
            return {k: v for k, v in m.items() if k in ("stage1_utility", "stage2_inversion")}
    return {}


def train_stage_3(data: TrainData, ninja: NinjaNet, phi: nn.Module, out: Path, d: DistInfo,
                  resume: bool = False) -> dict[str, Any]:
    """Stage 3 at ``cfg.joint_stage.lam`` into ``out``; writes the final run artefacts."""
    cfg = data.cfg
    t0 = time.perf_counter()
    r3 = stage_joint(ninja, phi, cfg.joint_stage.lam, data.pairs, data.val_pairs, data.train, data.val, cfg,
                     Path(out) / "stage3_joint", d, resume, _metadata(data), recon=data.recon)
    r3["seconds"] = time.perf_counter() - t0
    if d.is_main:
        meta = {**_metadata(data), "lambda": cfg.joint_stage.lam}
        save_weights(Path(out) / "ninjanet.safetensors", {"ninjanet": ninja}, meta)
        save_weights(Path(out) / "inversion.safetensors", {"phi": phi}, meta)
    return r3


STAGE_FOLDERS = ("stage1_utility", "stage2_inversion", "stage3_joint")  # inside a run folder


def holds_run(folder: str | Path) -> bool:
    """Whether ``folder`` holds a training run, finished or not (its config or any stage's folder)."""
    folder = Path(folder)
    return (folder / "config.yaml").is_file() or any((folder / s).is_dir() for s in STAGE_FOLDERS)


def main(cfg: Config, train_images: ImageSet, val_images: ImageSet, out: str | Path, d: DistInfo,
         resume: bool = False, cache_dir: str | Path | None = None, skip_bad: bool = False,
         stages_from: str | Path | None = None) -> dict[str, Any]:
    """Run the three stages (or stage 3 only, from the stages 1–2 of ``stages_from``)."""
    out = Path(out)
    t0 = time.perf_counter()
    if resume and stages_from is None:  # checked before config.yaml is overwritten
        why = stages_12_mismatch(out, cfg)
        if why is not None:
            raise NinjaError(f"cannot resume {out}: its stages 1–2 were trained with other settings ({why}); "
                             f"resume with the same settings, or train into a new --out")
    if d.is_main:
        out.mkdir(parents=True, exist_ok=True)
        cfg.save(out / "config.yaml")
    data = prepare(cfg, train_images, val_images, d, cache_dir, skip_bad)
    if d.is_main:  # which photos Θ and Φ saw, so that attacks can refuse to test on them
        write_json(out / RUN_PHOTOS, {"train": train_images.by_content(), "val": val_images.by_content()})
    if stages_from is None:
        ninja, phi, results = train_stages_12(data, out, d, resume)
    else:
        ninja, phi = load_stages_12(data, Path(stages_from))
        results = stages_12_results(Path(stages_from))
    results["stage3_joint"] = train_stage_3(data, ninja, phi, out, d, resume)
    metrics = {
        "protocol": PROTOCOL_VERSION,
        "base": cfg.base, "base_key": data.base.key, "lambda": cfg.joint_stage.lam, "preset": cfg.preset,
        "perceptual": cfg.recon.perceptual,
        "perceptual_source": getattr(data.recon.backbone, "source", None),
        "n_train_images": len(train_images), "n_val_images": len(val_images),
        "n_train_samples": len(data.train), "n_train_pairs": len(data.pairs), "n_val_pairs": int(data.val_pairs.label.numel()),
        "mean_keypoints": data.train.mean_keypoints(), "prepare_seconds": data.seconds,
        "stages": results, "final_val_fpr95": results["stage3_joint"]["best_score"],
        "stage3_select": cfg.joint_stage.select, "stage3_selected_epoch": results["stage3_joint"]["best_epoch"],
        "stages12_from": str(stages_from) if stages_from is not None else None,
        "wall_s": time.perf_counter() - t0, "world_size": d.world, "environment": environment(),
    }
    if d.is_main:
        write_json(out / "metrics.json", metrics)
    return metrics
