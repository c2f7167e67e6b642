"""The descriptor under test: one way to name what is evaluated, shared by every evaluation command.

SPEC forms:

- ``raw:NAME``       a base descriptor (``raw:sift``; ``--weights FILE`` where it needs weights);
- ``RUN``            a run folder of ``ninjadesc train`` (its base + trained NinjaNet);
- ``run:RUN``        the same, explicitly;
- ``pretrained:NAME`` a model shipped in the package (:mod:`ninjadesc.pretrained`), used as a run folder;
- ``file:PATH.h5``   bring-your-own descriptors from a feature file (keypoints included);
- ``kponly:NAME``    keypoint-only: NAME's keypoints, every descriptor replaced by one constant
  unit vector, so an attacker sees positions only;
- ``mean-image``     no descriptors at all: the attack predicts the mean training image;
- ``subspace:NAME``  the affine-subspace baseline: NAME's descriptors, each lifted to a subspace
  (``subspace.*`` settings; decoys from the photos of ``subspace.database``), matched subspace to
  subspace (:mod:`ninjadesc.features.subspace`). An attack lifts each photo's descriptors as
  matching does, recovers one descriptor per subspace with the attacker's real descriptors
  (``subspace.recover``, :mod:`ninjadesc.features.subspace_attacks`; prepared by
  :meth:`Descriptor.prepare_recovery`) and inverts the recovered maps;
- ``noise:SIGMA:SPEC`` SPEC (``raw:NAME``, a run folder or ``pretrained:NAME``) with Gaussian noise
  of relative norm SIGMA on every descriptor, a pseudo-random function of the descriptor
  (:mod:`ninjadesc.features.noise`): the information lever, for raw SIFT as for NinjaDesc.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ninjadesc.config import Config
from ninjadesc.data.images import ImageSet
from ninjadesc.engine import load_weights
from ninjadesc.features.descriptors import DESCRIPTOR_DIM, BaseDescriptor, build_base
from ninjadesc.features.featurefile import FeatureFile, open_features
from ninjadesc.features.keypoints import Keypoints
from ninjadesc.features.samples import SampleSet, prepare_samples
from ninjadesc.features.sparse import map_pixels
from ninjadesc.models.ninjanet import NinjaNet
from ninjadesc.utils import NinjaError, stable_int

log = logging.getLogger("ninjadesc")

KINDS = ("raw", "run", "file", "kponly", "mean-image")


def constant_descriptor(dim: int = DESCRIPTOR_DIM) -> torch.Tensor:
    """The one unit vector every keypoint carries in a keypoint-only map."""
    return torch.full((dim,), dim ** -0.5)


@dataclass
class Descriptor:
    """A resolved SPEC. ``encode`` maps base descriptors ``(N, 128)`` to the descriptors under test."""

    spec: str
    kind: str
    base: BaseDescriptor | None = None
    ninjanet: NinjaNet | None = None
    features: FeatureFile | None = None
    run: Path | None = None
    encoder: Any = None  # the encoder ``--precision`` chose (models.inference.build_encoder; None: eager fp32)
    database: list[torch.Tensor] | None = None  # subspace: the decoy sub-databases, built on first use
    recovery: Any = None  # subspace attacks: the attacker's real descriptors (subspace_attacks.AttackerDatabase)
    noise: float = 0.0  # noise:SIGMA:…: the relative norm of the noise on every descriptor (0: none)

    @property
    def label(self) -> str:
        if self.kind == "run" and self.run is not None:
            name = f"ninjadesc:{self.run.name}"
            return f"{name} + noise {self.noise:g}" if self.noise else name
        return self.spec

    @property
    def has_patches(self) -> bool:
        """Can it describe arbitrary patches (needed by the patch tasks and FPR95)? A lifted
        subspace is not a vector, so it cannot."""
        return self.base is not None and self.kind != "subspace"

    def encode(self, base_desc: torch.Tensor) -> torch.Tensor:
        """Base descriptors ``(N, 128)`` → the descriptors under test ``(N, D)`` (with ``noise``, the
        noisy ones a client would send)."""
        if self.kind == "kponly":
            return constant_descriptor(base_desc.shape[-1]).expand_as(base_desc).clone()
        if self.encoder is not None:
            out = self.encoder(base_desc.to(self.encoder.device)).to(base_desc.device)
        elif self.ninjanet is not None:
            out = self.ninjanet.encode(base_desc)
        else:
            out = base_desc
        if self.noise:
            from ninjadesc.features.noise import add_noise

            out = add_noise(out, self.noise)
        return out

    def describe_patches(self, patches: torch.Tensor) -> torch.Tensor:
        if self.base is None:
            raise NinjaError(f"{self.spec} cannot describe patches (it has no descriptor network)")
        return self.encode(self.base.describe(patches))

    # ------------------------------------------------------------------ samples for attacks
    def samples(self, images: ImageSet, cfg: Config, flips: bool = False, cache_dir: str | Path | None = None,
                skip_bad: bool = False, desc: str = "prepare") -> SampleSet:
        """Training / attack samples whose ``desc`` are the descriptors under test."""
        if self.kind == "file":
            if flips:
                log.info("feature files cannot be recomputed on mirrored images: flips are off for %s", self.spec)
            return samples_from_features(self.features, images, cfg)  # type: ignore[arg-type]
        if self.base is None:
            raise NinjaError(f"{self.spec} has no descriptors to build samples from")
        s = prepare_samples(images, self.base, cfg, flips, cache_dir, skip_bad, desc)
        if self.kind == "subspace":
            s.desc = self._recovered(s, images, cfg, desc)
            return s
        enc = self.encode(s.desc.view(-1, s.desc.shape[-1])).view(*s.desc.shape[:-1], -1)
        s.desc = enc * s.valid[..., None]
        return s

    def prepare_recovery(self, cfg: Config, train: ImageSet, test: ImageSet, cache_dir: str | Path | None = None,
                         skip_bad: bool = False, device: torch.device | str = "cpu") -> dict[str, Any]:
        """subspace: what :meth:`samples` needs to attack it: the lifting's decoy database (from
        ``subspace.database``, refused if it holds a test photo) and the attacker's real
        descriptors (the attack's ``train`` photos, refused likewise; on ``device``, where the
        recovery's distances are computed). Returns what the attack records about them."""
        from ninjadesc.data.images import image_set
        from ninjadesc.features.subspace import build_database
        from ninjadesc.features.subspace_attacks import RECOVERIES, attacker_database

        if self.kind != "subspace" or self.base is None:
            raise NinjaError(f"{self.spec} is not a lifted descriptor (subspace:NAME)")
        sc = cfg.subspace
        if sc.recover not in RECOVERIES:
            raise NinjaError(f"unknown subspace.recover {sc.recover!r}; choose one of {', '.join(RECOVERIES)}")
        under_test = set(test.by_content())
        self.database = build_database(cfg, self.base, exclude=under_test, cache_dir=cache_dir)
        self.recovery = attacker_database(train, self.base, cfg, under_test, cache_dir, skip_bad, device)
        overlap = len(set(image_set(sc.database).by_content()) & set(train.by_content()))  # type: ignore[arg-type]
        if overlap:
            log.info("%d photo(s) of subspace.database are among the attacker's training photos: the decoys resemble "
                     "real descriptors of its database", overlap)
        return {"recovery": sc.recover, "recover_k": sc.recover_k if sc.recover == "density" else None,
                "lifting": {"kind": sc.kind, "dim": sc.dim, "sub_databases": sc.sub_databases},
                "recovery_database_size": len(self.recovery), "decoy_photos_in_attacker_database": overlap}

    def _recovered(self, s: SampleSet, images: ImageSet, cfg: Config, desc: str) -> torch.Tensor:
        """Each sample's descriptors lifted exactly as matching lifts them (same decoys, same
        per-image seed; a mirrored copy seeded apart), then one descriptor recovered per subspace
        with the attacker's database, the photo's own descriptors left out."""
        from ninjadesc.features.subspace import lift
        from ninjadesc.features.subspace_attacks import recover
        from ninjadesc.utils import progress

        if self.recovery is None or self.database is None:
            raise NinjaError(f"{self.spec}: attacking lifted subspaces needs the attacker's database first "
                             f"(Descriptor.prepare_recovery, as `ninjadesc attack` does)")
        sc = cfg.subspace
        content = dict(zip(images.names, images.content_hashes()))
        out = torch.zeros_like(s.desc)
        for i in progress(range(len(s)), desc=f"{desc}: recover ({sc.recover})", unit="img"):
            v = s.valid[i]
            if not v.any():
                continue
            name = s.names[i]
            seed = stable_int(cfg.runtime.seed, "lift", name, "flip") if s.flipped[i] else \
                stable_int(cfg.runtime.seed, "lift", name)
            lifted = lift(s.desc[i][v], sc.kind, sc.dim, self.database, seed)
            out[i][v] = recover(lifted, self.recovery.desc, sc.recover, sc.recover_k,
                                self.recovery.owned_by(content[name]))
        return out


def samples_from_features(ff: FeatureFile, images: ImageSet, cfg: Config) -> SampleSet:
    """Samples from a feature file: its keypoints (original pixels) moved into the S×S crop."""
    from ninjadesc.data.images import crop_transform, downsample_to, read_image, resize_crop

    kmax, s, det = cfg.keypoints.max_keypoints, cfg.images.size, cfg.images.detect_size
    n = len(images)
    out_img = torch.empty(n, 3, s, s)
    px = torch.zeros(n, kmax, 2, dtype=torch.long)
    desc = torch.zeros(n, kmax, DESCRIPTOR_DIM)
    valid = torch.zeros(n, kmax, dtype=torch.bool)
    for i, (name, path) in enumerate(zip(images.names, images.paths)):
        key = ff.find(name)
        if key is None:
            raise NinjaError(f"image {name!r} has no entry in feature file {ff.path}; extract features "
                             f"for the same image folder")
        img = read_image(path)
        f = ff.get(key)
        if f.descriptors.shape[1] != DESCRIPTOR_DIM:
            raise NinjaError(f"{ff.path}: descriptors of {name!r} are {f.descriptors.shape[1]}-D; "
                             f"{DESCRIPTOR_DIM}-D descriptors are expected")
        sx, sy, left, top = crop_transform(*img.shape[-2:], det)  # where resize_crop sends each pixel
        xy = (torch.from_numpy(f.keypoints) + 0.5) * torch.tensor([sx, sy]) - 0.5 - torch.tensor([left, top])
        inside = (xy >= 0).all(1) & (xy <= det - 1).all(1)
        order = torch.argsort(torch.from_numpy(f.scores), descending=True, stable=True)
        order = order[inside[order]][:kmax]
        m = order.numel()
        out_img[i] = downsample_to(resize_crop(img, det), s)
        px[i, :m] = map_pixels(xy[order], s / det, s)
        d = torch.from_numpy(f.descriptors)[order]
        desc[i, :m] = torch.nn.functional.normalize(d, dim=1)
        valid[i, :m] = True
    return SampleSet(out_img, px, desc, valid, list(images.names), torch.zeros(n, dtype=torch.bool),
                     f"file:{ff.path.name}")


# --------------------------------------------------------------------------- resolving
def read_run(run: str | Path) -> tuple[Config, NinjaNet, dict[str, str]]:
    """A trained run folder's config, its NinjaNet (on the CPU, as built) and the metadata of its
    weights, without building the base descriptor. ``pretrained:NAME`` reads the packaged model
    (its files checked against their checksums first)."""
    from ninjadesc.pretrained import run_dir

    run = run_dir(run)
    cfg_file, net_file = run / "config.yaml", run / "ninjanet.safetensors"
    if not cfg_file.is_file() or not net_file.is_file():
        raise NinjaError(f"{run} is not a training run folder (needs config.yaml and ninjanet.safetensors; "
                         f"is training finished?)")
    cfg = Config.load(cfg_file)
    net = NinjaNet.from_conf(cfg.ninja)
    meta = load_weights(net_file, {"ninjanet": net})
    return cfg, net, meta


def refuse_sent_noise(cfg: Config, run: str | Path, what: str) -> None:
    """Refuse ``what`` (a command that writes NinjaNet's own output) on a run trained to be sent with
    noise (``joint_stage.train_noise``): without the noise its descriptors are not the ones it was
    trained and audited as."""
    if cfg.joint_stage.train_noise:
        raise NinjaError(f"{run} was trained to be sent with noise (joint_stage.train_noise = "
                         f"{cfg.joint_stage.train_noise:g}), which {what} does not add: evaluate it with attack, "
                         f"utility or bench (they send it with its noise), or use a run trained without noise")


def load_run(run: str | Path, device: torch.device | str = "cpu",
             weights: str | Path | None = None, what: str | None = "this command") -> tuple[Config, BaseDescriptor, NinjaNet]:
    """A trained run folder: its config, its base descriptor and its NinjaNet (eval mode).

    Refuses a NinjaNet trained on another base (name or weights) than the one it is paired with, and
    (unless ``what`` is None: the caller sends it with its noise) one trained to be sent with noise.
    """
    cfg, net, meta = read_run(run)
    if what is not None:
        refuse_sent_noise(cfg, run, what)
    base = build_base(cfg.base, weights if weights is not None else cfg.base_weights, device)
    trained_on = meta.get("base")
    if trained_on and trained_on != base.key:
        raise NinjaError(f"{Path(run) / 'ninjanet.safetensors'} was trained on base {trained_on}, but the base here "
                         f"is {base.key}; pass the weight file it was trained with")
    return cfg, base, net.to(device).eval()


def resolve(spec: str, weights: str | Path | None = None, device: torch.device | str = "cpu",
            precision: str | None = None) -> Descriptor:
    """Parse a SPEC (see module docstring) into a :class:`Descriptor`. ``precision`` (fp32 | bf16 |
    auto, :func:`ninjadesc.models.inference.build_encoder`) runs a run's NinjaNet folded; None runs
    it eager in fp32, the reference."""
    spec = spec.strip()
    if spec == "mean-image":
        return Descriptor(spec, "mean-image")
    kind, _, rest = spec.partition(":")
    if kind == "noise":
        return _noisy(spec, weights, device, precision)
    if kind == "raw" and rest:
        return Descriptor(spec, "raw", base=build_base(rest, weights, device))
    if kind == "subspace" and rest:
        return Descriptor(spec, "subspace", base=build_base(rest, weights, device))
    if kind == "kponly" and rest:
        return Descriptor(spec, "kponly", base=build_base(rest, weights, device))
    if kind == "file" and rest:
        ff = open_features(rest)
        return Descriptor(spec, "file", features=ff)
    if kind == "pretrained":
        from ninjadesc.pretrained import model_dir

        path = model_dir(spec)  # checked against its card's checksums; unknown names are refused
    else:
        path = Path(rest if kind == "run" else spec)
    if path.is_dir():
        cfg, base, net = load_run(path, device, weights, what=None)
        enc = None
        if precision is not None:
            from ninjadesc.models.inference import build_encoder

            enc = build_encoder(net, precision, device)
        # a run trained to be sent with noise is its noisy descriptors
        return Descriptor(spec, "run", base=base, ninjanet=net, run=path, encoder=enc,
                          noise=cfg.joint_stage.train_noise)
    raise NinjaError(f"cannot understand descriptor {spec!r}: use raw:NAME, kponly:NAME, subspace:NAME, "
                     f"file:PATH.h5, mean-image, pretrained:NAME or a training run folder")


def split_noise(spec: str) -> tuple[float, str]:
    """``noise:SIGMA:SPEC`` → ``(SIGMA, SPEC)``; any other spec → ``(0.0, spec)``."""
    kind, _, rest = spec.strip().partition(":")
    if kind != "noise":
        return 0.0, spec.strip()
    sigma, _, inner = rest.partition(":")
    try:
        value = float(sigma)
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value > 0) or not inner:
        raise NinjaError(f"cannot understand descriptor {spec!r}: write noise:SIGMA:SPEC with SIGMA a positive "
                         f"number (the noise's norm relative to the descriptor's, e.g. 0.5) and SPEC raw:NAME, a "
                         f"run folder or pretrained:NAME")
    return value, inner


def _noisy(spec: str, weights, device, precision) -> Descriptor:
    """``noise:SIGMA:SPEC``: SPEC resolved, with its descriptors' noise set."""
    value, inner = split_noise(spec)
    d = resolve(inner, weights, device, precision)
    if d.kind == "run" and d.noise:
        raise NinjaError(f"{inner} is already sent with noise (trained with joint_stage.train_noise = {d.noise:g}): "
                         f"give it without noise:SIGMA:")
    if d.kind not in ("raw", "run") or d.noise:
        raise NinjaError(f"noise:SIGMA:SPEC adds noise to descriptors a network computes: SPEC must be raw:NAME, a "
                         f"run folder or pretrained:NAME, got {inner!r}")
    d.spec, d.noise = spec, value
    return d


def features_for_image(d: Descriptor, name: str, img: torch.Tensor, cfg: Config,
                       detector: str | None = None) -> tuple[Keypoints, torch.Tensor, tuple[float, float]]:
    """Keypoints and descriptors of one whole image at its working resolution (for matching).

    Returns (keypoints in working pixels, descriptors ``(N, D)``, working scale ``(sx, sy)``).
    """
    from ninjadesc.data.images import resize_max_side
    from ninjadesc.features.extract import describe_whole

    if d.kind == "file":
        key = d.features.find(name)  # type: ignore[union-attr]
        if key is None:
            raise NinjaError(f"image {name!r} has no entry in feature file {d.features.path}")  # type: ignore[union-attr]
        f = d.features.get(key)  # type: ignore[union-attr]
        _, scale = resize_max_side(img, cfg.images.match_max_side)
        kp = torch.from_numpy(f.keypoints)
        xy = (kp + 0.5) * torch.tensor(scale) - 0.5
        n = xy.shape[0]
        lafs = torch.zeros(n, 2, 3)
        lafs[:, :, 2] = xy
        desc = torch.nn.functional.normalize(torch.from_numpy(np.ascontiguousarray(f.descriptors)), dim=1)
        return Keypoints(xy, torch.from_numpy(f.scores), lafs), desc, scale
    if d.base is None:
        raise NinjaError(f"{d.spec} has no descriptors to match with")
    kps, base_desc, scale = describe_whole(img, d.base, cfg, detector)
    if d.kind == "subspace":  # each descriptor lifted, seeded by the image: (N, dim + 1, D)
        from ninjadesc.features.subspace import build_database, lift

        if d.database is None:
            d.database = build_database(cfg, d.base)
        sc = cfg.subspace
        return kps, lift(base_desc, sc.kind, sc.dim, d.database, stable_int(cfg.runtime.seed, "lift", name)), scale
    return kps, d.encode(base_desc) if len(kps) else base_desc, scale
