"""One configuration object, its named presets, and YAML round-trips.

Every default of the project lives here, once. The dataclass defaults are the published (``paper``)
settings; ``tiny`` and ``cpu`` are lists of overrides on top of them, so a preset is data, not a
code branch. A run folder always receives the fully resolved config it ran with (``config.yaml``).

Overrides use dotted keys, e.g. ``attack.steps=500`` or ``keypoints.max_keypoints=100``; values are
parsed as YAML scalars (``1e-3``, ``true``, ``[16, 32]``).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


@dataclass
class ImageConf:
    """How photographs become training / attack samples.

    Keypoints and patches are computed on a ``detect_size``² centre crop (the paper's 256²); the
    sparse map and the target image are built at ``size``² (S), with keypoint coordinates scaled
    by ``size / detect_size`` and the image area-averaged.
    """

    size: int = 256
    detect_size: int = 256
    match_max_side: int = 1024  # whole-image extraction (feature files, matching) resizes to this
    flip: bool = True  # horizontal-flip augmentation; descriptors are recomputed on the mirror


@dataclass
class KeypointConf:
    """Detectors. ``detector`` is used on training / attack crops, ``match_*`` on whole images."""

    detector: str = "harris"
    max_keypoints: int = 1000  # per detect_size² crop
    border: int = 16  # patch radius: no keypoint closer than this to the image border
    nms_radius: int = 0  # 0 = the reference behaviour (top Harris pixels, no NMS)
    harris_block_size: int = 2
    harris_sobel_size: int = 5
    harris_k: float = 0.04
    match_detector: str = "dog"
    match_max_keypoints: int = 2000
    match_nms_radius: int = 2  # Harris on whole images needs NMS to spread keypoints
    dog_upright: bool = False  # DoG frames get a dominant orientation unless upright
    dog_threshold: float = 1e-3  # |DoG| at or below this is flat-region noise, not a keypoint


@dataclass
class NinjaConf:
    """NinjaNet (docs/protocols.md): 264,064 parameters at these defaults."""

    dim: int = 128  # the base descriptor's dimension, NinjaNet's input
    # NinjaDesc's dimension, NinjaNet's output (0: ``dim``). Below ``dim`` the map cannot be inverted
    # exactly, and matching happens in the smaller space; with ``residual`` the skip path is then the
    # base descriptors' top principal directions (PCA of the training pairs) instead of the identity
    out_dim: int = 0
    hidden: int = 256
    n_blocks: int = 1
    dropout: float = 0.1
    residual: bool = False  # start at the identity: y = normalise(x + g·NinjaNet(x)), gate g = 0 at init

    @property
    def output_dim(self) -> int:
        """NinjaDesc's dimension: ``out_dim``, or ``dim`` where it is 0."""
        return self.out_dim or self.dim


@dataclass
class InversionConf:
    """The inversion network: ``unet`` or ``uresnet``. ``widths`` only apply to the UNet."""

    arch: str = "unet"
    widths: list[int] = field(default_factory=lambda: [64, 128, 256, 512, 1024])
    pretrained: bool = True  # UResNet: ImageNet ResNet-50 encoder where the weights are available
    weights: str | None = None  # local ResNet-50 ImageNet weight file for the UResNet encoder


@dataclass
class ReconLossConf:
    """``L_recon = MAE + perceptual_weight * mean_k ||psi_k(I_hat) - psi_k(I)||^2``."""

    perceptual: str = "vgg16"  # vgg16 | efficientnet-lite0 | none
    perceptual_weight: float = 1.0
    weights: str | None = None  # local weight file for the perceptual backbone


@dataclass
class PairsConf:
    """Patch pairs for the utility loss.

    ``source``: ``generated`` (cut from the training photos under random homographies),
    ``phototour:ROOT`` (UBC PhotoTour via torchvision), ``sequences:DIR`` (HPatches layout) or
    ``colmap:MODEL_DIR[,MODEL_DIR…]`` (two observations of one 3D point of a COLMAP model).
    """

    source: str = "generated"
    n_train: int = 500_000
    n_val: int = 20_000
    per_image: int = 400  # keypoints sampled per photo and warp
    max_rotation: float = 25.0  # degrees
    max_log_scale: float = 0.35  # scale change exp(U(-a, a))
    max_perspective: float = 0.15  # relative displacement of the image corners
    # affine jitter of the positive's frame (rotation deg, log-scale, log-anisotropy, translation
    # as a share of the frame radius), the misalignment a detector leaves between two views
    jitter: list[float] = field(default_factory=lambda: [20.0, 0.20, 0.20, 0.20])
    photometric: float = 0.25  # brightness / contrast change amplitude
    # 0: random batches; k > 0: every batch is made of chunks of k pairs from one photo each, so the
    # hardest in-batch negatives include look-alikes from the same image (as in whole-image matching)
    group_size: int = 0
    noise: float = 0.01  # Gaussian noise std on [0, 1] intensities
    phototour_train: str = "liberty"
    phototour_val: str = "notredame"


@dataclass
class UtilityStageConf:
    """Stage 1: NinjaNet on pairs, base frozen; selection by validation FPR95."""

    lr: float = 1e-2
    batch: int = 1024
    epochs: int = 200
    # the SOS loss's triplet margin (a distance between unit descriptors, 0..2). At 1 nearly every
    # triplet stays active and the hub descriptors, everyone's hardest negatives, are spread out,
    # which costs whole-image mutual-NN precision. 0.5 keeps more of it and, through the joint stage,
    # conceals more (docs/frontier.md, section 2): the cpu preset's margin; 1 is the paper's
    margin: float = 1.0
    # weight of the base-similarity term in L_util, in stage 1 and in every Θ-step of stage 3
    # (0: the paper's SOS loss alone); see ninjadesc.losses.base_similarity_loss. At 1, 10 and 100
    # it kept less whole-image MMA@3 after stage 1, not more (docs/frontier.md, section 2)
    keep_base: float = 0.0
    # weight of the neighbour term (ninjadesc.losses.neighbour_loss: keep each descriptor's nearest
    # base neighbours, at this softmax temperature on cosine similarities), in the same places; at
    # 10 it kept SIFT's hubs and MMA@3, by keeping NinjaNet near SIFT (docs/frontier.md, section 2)
    keep_neighbours: float = 0.0
    neighbour_temperature: float = 0.05


@dataclass
class InversionStageConf:
    """Stage 2 (and every fresh attacker's default budget): the inversion network alone."""

    lr: float = 1e-4
    batch: int = 64
    epochs: int = 50
    steps_per_epoch: int = 500


@dataclass
class JointStageConf:
    """Stage 3: alternating Θ-step / Φ-step (Algorithm 1, corrected)."""

    lam: float = 1.0  # λ, the privacy parameter: Θ minimises L_util − λ·L_recon
    lr: float = 5e-5
    lr_sift: float = 1e-5  # the paper's rate for SIFT as base
    lr_phi: float | None = None  # Φ's rate; None = the same as Θ's (the paper)
    epochs: int = 20
    steps_per_epoch: int = 500
    patch_batch: int = 968
    image_batch: int = 64
    phi_steps: int = 1  # Φ-steps per Θ-step (each on its own image batch)
    phi_reset_every: int = 0  # re-initialise Φ from scratch every this many steps (0: never) ...
    phi_warmup: int = 100  # ... and train the fresh Φ this many Φ-steps before Θ meets it again
    # μ: Θ also maximises λ·μ · the error of a second, co-trained adversary Ψ, the learned inverse
    # (NinjaDesc → base descriptor, the ``inverse-mlp`` attack's MLP): L_util − λ·(L_recon + μ·L_inv).
    # Relative to λ, so λ stays the one privacy knob; 0: no Ψ
    inverse_ratio: float = 0.0
    # Ψ-steps per Θ-step: the first on the Θ-step's image batch, the others on random batches of
    # training keypoints as the inverse-mlp attack draws them. Θ climbs Ψ's error at every step, so
    # one Ψ-step lets Ψ fall behind a freshly fitted inverse
    psi_steps: int = 1
    # what Θ climbs of Ψ: ``descriptor``, Ψ's error in the base space (:func:`inverse_error`), or
    # ``image``, the reconstruction loss of a raw-base attacker (trained once, on the base
    # descriptors, at stage 3's start) fed Ψ's estimates — the learned-inverse attack's own pipeline,
    # so Θ hides what the attacker would rebuild rather than any direction of the base space
    inverse_target: str = "descriptor"
    # every this many epochs a probe: a fresh learned inverse (the inverse-mlp attack's regressor
    # and budget) fitted from scratch to the current Θ; its validation error is logged beside Ψ's
    # (`probe_inverse` against `inverse`), to tell whether the co-trained Ψ keeps up (0: off)
    probe_every: int = 0
    # project the adversaries' part of Θ's gradient off the direction that raises L_util whenever
    # the two conflict (their dot product is negative), so that at first order the privacy push
    # never costs matching and λ scales only the part of it that does not; off: the plain sum
    utility_projection: bool = False
    # ... and only on the Θ-steps whose L_util is above this (0: on every step): below it the plain
    # sum, so Θ may spend matching down to this level of L_util and is held there
    projection_floor: float = 0.0
    # the Θ-step's pass through Φ (the adversarial gradient) under ``runtime.amp``; false: in fp32
    # whatever ``runtime.amp`` says (the Φ-steps, stage 2 and the attackers stay under it)
    theta_amp: bool = True
    # σ of the noise (``noise:SIGMA:SPEC``, :mod:`ninjadesc.features.noise`) the run's descriptors are
    # sent with, trained for: from stage 3's first step every NinjaDesc that L_util, Φ and Ψ see
    # carries it, so Θ learns to match through it; the run's descriptor (``RUN`` in attack, utility,
    # bench) is then the noisy one. 0: none
    train_noise: float = 0.0
    # which epoch's Θ is kept: ``last`` (consistent with the objective; the paper's FPR95 rule can
    # keep an early, less private epoch) or ``fpr95`` (the paper's rule, for reproductions)
    select: str = "last"


@dataclass
class AttackConf:
    """A fresh attacker trained from scratch on the descriptors under test."""

    arch: str = "unet"
    widths: list[int] = field(default_factory=lambda: [64, 128, 256, 512, 1024])
    lr: float = 1e-4
    lr_schedule: str = "constant"  # constant | cosine (to 2 % of lr at the last step)
    batch: int = 64
    steps: int = 25_000
    val_every: int = 1_000
    n_figure: int = 6  # test images shown in reconstructions.png
    # the learned-inverse attack's regressor trains in rounds of ``inverse_mlp_steps`` Adam steps, each
    # followed by its error on the attacker's validation photos, until two rounds in a row each lower
    # that error by less than 1 % or ``inverse_mlp_max_steps`` is reached (0: one round, a fixed
    # budget); stage 3's Ψ starts from one round, and its probe (``joint_stage.probe_every``) fits one
    inverse_mlp_steps: int = 5_000
    inverse_mlp_max_steps: int = 50_000
    oracle_k: list[int] = field(default_factory=lambda: [1, 2, 4, 8, 16, 32])
    # the bench's attacks when --attacks is not given (a row's privacy is the worst case over them);
    # the learned inverse recovers most of what the direct attack misses; trained to convergence it
    # costs up to ~20 min a row at cpu
    matrix: list[str] = field(default_factory=lambda: ["direct", "inverse-mlp"])


@dataclass
class EvalConf:
    """Utility protocols (docs/protocols.md)."""

    mma_thresholds: int = 10  # MMA at 1..N pixels
    hp_patches_per_seq: int = 500  # reference keypoints per sequence in the patch generator
    # HPatches-style affine jitter per difficulty: rotation (deg), log-scale, log-anisotropy,
    # translation (share of the frame radius), each uniform in ±range
    hp_jitter: dict[str, list[float]] = field(default_factory=lambda: {
        "e": [5.0, 0.05, 0.05, 0.05], "h": [12.0, 0.12, 0.10, 0.12], "t": [20.0, 0.20, 0.15, 0.20]})
    retrieval_distractors: int = 20_000  # pool size cap for the retrieval task
    fpr95_pairs: int = 20_000  # pairs drawn from sequences when PhotoTour is absent


@dataclass
class SfmConf:
    """``ninjadesc sfm`` / ``localize``: whole-image features, matching and COLMAP settings."""

    # defaults measured against COLMAP's own pipeline in docs/sfm.md
    max_side: int = 0  # working resolution: longer side, 0 = native (keypoints are stored in original pixels)
    max_keypoints: int = 4000  # DoG keypoints per image (COLMAP's max_num_features for colmap / colmap-sift)
    # matching (every descriptor, and localize's 2D–3D): mutual nearest neighbours, with COLMAP's
    # tests on the angle arccos(d1·d2) between unit descriptors (0 turns a test off)
    ratio: float = 0.8  # Lowe's ratio test: best angle < ratio × second-best, each way (COLMAP's max_ratio)
    max_distance: float = 0.7  # best angle (radians) at most this (COLMAP's max_distance)
    # auto: images of one size and one EXIF camera (make, model, focal; absent tags count as equal)
    # share one camera; single: every image of one size; per-image: one camera each (what COLMAP's
    # own AUTO gives images without EXIF focal: the largest error in docs/sfm.md)
    camera_mode: str = "auto"
    min_matches: int = 15  # image pairs with fewer matches are not written to the database
    align_max_error_m: float = 0.5  # RANSAC inlier threshold of the similarity to the ground-truth centres
    pose_max_error_px: float = 12.0  # absolute-pose RANSAC threshold (pixels of the original image)
    query_every: int = 2  # localize: every K-th image (sorted by name) is a query (≥ 5 per Strecha scene)
    threads: int = 1  # COLMAP's threads: 1 is deterministic; more (0: all cores) is faster but varies run to run


@dataclass
class SubspaceConf:
    """The ``subspace:NAME`` baseline (Dusmanu et al., CVPR 2021; :mod:`ninjadesc.features.subspace`):
    each descriptor lifted to an affine subspace, matched subspace to subspace."""

    kind: str = "sub-hybrid"  # random | adversarial | hybrid | sub-adversarial | sub-hybrid
    dim: int = 2  # the subspace's dimension (the NinjaDesc paper's comparison: sub-hybrid, 2)
    sub_databases: int = 16  # K clusters of the decoy database (the sub-* kinds)
    database: str | None = None  # folder of photos whose descriptors are the decoys (never the photos under test)
    database_per_image: int = 256  # descriptors sampled from each database photo
    # `attack`: how the attacker turns each subspace back into one descriptor before inverting
    # (features.subspace_attacks): nearest = the subspace's point nearest to the attacker's nearest
    # real descriptor (Dusmanu et al.'s analysis); density = the densest of the projections of its
    # recover_k nearest real descriptors (the default: a little closer to the truth than nearest on
    # lifted RootSIFT). The attacker's real descriptors: the attack's train photos
    recover: str = "density"  # density | nearest
    recover_k: int = 16  # density: candidates (and kernel points) per subspace


@dataclass
class RuntimeConf:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: str = "auto"  # auto (bf16 where the CPU/GPU supports it) | bf16 | off
    threads: int = 0  # 0 = leave torch's default


@dataclass
class Config:
    preset: str = "paper"
    base: str = "sift"
    base_weights: str | None = None  # local weight file of the base (None: download or none needed)
    images: ImageConf = field(default_factory=ImageConf)
    keypoints: KeypointConf = field(default_factory=KeypointConf)
    ninja: NinjaConf = field(default_factory=NinjaConf)
    inversion: InversionConf = field(default_factory=InversionConf)
    recon: ReconLossConf = field(default_factory=ReconLossConf)
    pairs: PairsConf = field(default_factory=PairsConf)
    utility_stage: UtilityStageConf = field(default_factory=UtilityStageConf)
    inversion_stage: InversionStageConf = field(default_factory=InversionStageConf)
    joint_stage: JointStageConf = field(default_factory=JointStageConf)
    attack: AttackConf = field(default_factory=AttackConf)
    eval: EvalConf = field(default_factory=EvalConf)
    sfm: SfmConf = field(default_factory=SfmConf)
    subspace: SubspaceConf = field(default_factory=SubspaceConf)
    runtime: RuntimeConf = field(default_factory=RuntimeConf)

    # ------------------------------------------------------------------ helpers
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def save(self, path: str | Path) -> None:
        from ninjadesc.utils import atomic_write_text

        atomic_write_text(Path(path), self.to_yaml())

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        return _from_dict(cls, _migrate(d), "")

    @classmethod
    def load(cls, path: str | Path) -> Config:
        return cls.from_dict(_read_yaml(path))

    def with_overrides(self, overrides: list[str] | dict[str, Any]) -> Config:
        """Return a copy with dotted-key overrides applied (``["attack.steps=100", ...]``)."""
        items = overrides.items() if isinstance(overrides, dict) else map(_split_override, overrides)
        d = self.to_dict()
        for key, value in items:
            _set_dotted(d, key, value)
        return Config.from_dict(d)

    @property
    def map_scale(self) -> float:
        """Factor from detect-crop pixels to sparse-map pixels."""
        return self.images.size / self.images.detect_size


def config_difference(have: Config, want: Config, sections: tuple[str, ...],
                      ignore: tuple[str, ...] = ()) -> str | None:
    """The first setting under ``sections`` (``"images"``, ``"runtime.seed"``, …) where two
    configs differ, as a sentence; None where they agree. ``ignore``: dotted settings inside those
    sections that do not count (``"attack.inverse_mlp_steps"``)."""
    h_all, w_all = have.to_dict(), want.to_dict()
    for key in ignore:
        section, _, name = key.rpartition(".")
        for d in (h_all, w_all):
            for part in section.split(".") if section else ():
                d = d.get(part) if isinstance(d, dict) else None
            if isinstance(d, dict):
                d.pop(name, None)
    for section in sections:
        h, w = h_all, w_all
        for part in section.split("."):
            h, w = h.get(part) if isinstance(h, dict) else None, w.get(part) if isinstance(w, dict) else None
        if h != w:
            if isinstance(h, dict) and isinstance(w, dict):
                key = next(k for k in {**h, **w} if h.get(k) != w.get(k))
                return f"{section}.{key} is {h.get(key)!r} there, {w.get(key)!r} here"
            return f"{section} is {h!r} there, {w!r} here"
    return None


# --------------------------------------------------------------------------- presets
# Each preset is a set of overrides on top of the paper defaults (the README, Presets).
_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "images.size": 128,
        "images.detect_size": 256,
        "images.match_max_side": 640,
        "keypoints.max_keypoints": 250,
        # NMS spreads the 250 keypoints over the image (the reference's top pixels cluster on the
        # strongest corners: ~160 distinct map pixels of 250); it made the raw attacker much stronger
        "keypoints.nms_radius": 2,
        "keypoints.match_max_keypoints": 1000,
        "inversion.widths": [16, 32, 64, 128, 128],
        # MAE only: a perceptual backbone doubles the step time on two cores
        "recon.perceptual": "none",
        "pairs.n_train": 60_000,
        "pairs.n_val": 5_000,
        "pairs.per_image": 200,
        "utility_stage.epochs": 20,
        "utility_stage.batch": 1024,
        "inversion_stage.lr": 1e-3,
        "inversion_stage.batch": 8,
        # 1,000 steps for stage 2 (Φ's initialisation; every fresh attacker has its own budget below)
        "inversion_stage.epochs": 4,
        "inversion_stage.steps_per_epoch": 250,
        # the recipe chosen on validation (docs/frontier.md): an identity-initialised residual NinjaNet
        # keeps 90 % of raw MMA@3 after stage 1 where the paper's plain MLP keeps 71 %, and λ = 10
        # (λ ≤ 1 hardly moves privacy at this scale: L_recon is ~0.15 against an SOS loss of ~1)
        "ninja.residual": True,
        "joint_stage.lam": 10.0,
        # the SOS loss's margin at 0.5 instead of 1 (stage 1 and every Θ-step): the wider margin's hinge
        # is active on nearly every triplet and evens out the descriptors' hubs, which SIFT's mutual
        # test needs; on validation, with Ψ below, 4,000 joint steps at margin 0.5 close more of the
        # raw→floor gap than 8,000 at margin 1 at more of raw MMA@3 (91 % against 85 %), in half the time
        "utility_stage.margin": 0.5,
        # a 4,000-step joint stage instead of the paper's 20 epochs, at rates 10× the paper's (Φ's as in
        # stage 2); at margin 1 and without Ψ, 1,000 / 4,000 / 8,000 steps close 25 / 44 / 62 % of the
        # gap at 85–89 % of raw MMA@3; a 10× Θ rate instead lets Θ beat its one adversary without hiding more
        "joint_stage.lr": 1e-4,
        "joint_stage.lr_sift": 1e-4,
        "joint_stage.lr_phi": 1e-3,
        "joint_stage.epochs": 16,
        "joint_stage.steps_per_epoch": 250,
        "joint_stage.patch_batch": 512,
        "joint_stage.image_batch": 8,
        # a second adversary from the start of stage 3, the learned inverse Ψ, at λ's weight (μ = 1) and
        # trained five steps per Θ-step. At 0.3 of λ's weight and one step (the packaged model's recipe)
        # the share of the gap closed on validation rose from 62 to 83 % against a fresh attacker and
        # from 22 to 30 % against a 2,000-step inverse, at the same MMA@3 (price: validation FPR95 0.93
        # instead of 0.59); against the inverse trained to convergence μ = 1 with five Ψ-steps closes
        # 30 % [27, 34] of the gap instead of 18 % [16, 20] (paired SSIM −0.029 [−0.034, −0.024]) at
        # 89.6 % of raw MMA@3 on the validation pairs instead of 92.2 % (207 harder pairs: 87.1 against
        # 88.0 %; on test 29 % against 17 %, at 98.3 against 97.6 %); one training seed
        # (docs/frontier.md). Five Ψ-steps alone did not move it (19 %); the price is four more Ψ-steps
        # per Θ-step
        "joint_stage.inverse_ratio": 1.0,
        "joint_stage.psi_steps": 5,
        # the utility projection above L_util 0.5: Θ spends matching down to that level and is held
        # there. On validation it closes 72 % [68, 76] of the raw→floor gap instead of 87 % [83, 90]
        # (still above the 70 % goal) at 92.2 % of raw MMA@3 instead of 90.7 %; in the late epochs the
        # adversaries' gradient pointed mostly against L_util's (mean cosine −0.8 to −0.9;
        # docs/frontier.md, §2's last rows)
        "joint_stage.utility_projection": True,
        "joint_stage.projection_floor": 0.5,
        "attack.widths": [16, 32, 64, 128, 128],
        "attack.lr": 1e-3,
        # 2,000 steps with a cosine decay: raw SIFT's attacker is within ~0.01 validation SSIM of a
        # 4,000-step one there (docs/frontier.md), at half the cost of every cell of the sweep
        "attack.lr_schedule": "cosine",
        "attack.batch": 8,
        "attack.steps": 2_000,
        "attack.val_every": 250,
        "attack.inverse_mlp_steps": 2_000,
        # the learned inverse in 2,000-step rounds until it converges on the attacker's validation
        # photos: on the packaged model 2,000 fixed steps left it far from converged (gap closed on
        # validation 35 % at 2,000 steps, 19 % at 16,000; docs/frontier.md); 32,000 is ~19 min on one thread
        "attack.inverse_mlp_max_steps": 32_000,
        "eval.hp_patches_per_seq": 300,
        "eval.retrieval_distractors": 5_000,
        "eval.fpr95_pairs": 10_000,
    },
    # `ninjadesc demo`: the whole method on the photographs inside scikit-image in a few minutes
    "demo": {
        "images.size": 64,
        "images.detect_size": 128,
        "images.match_max_side": 320,
        # 600 keypoints per 128² crop (the cpu preset has 250 per 256²): at 100 the raw-SIFT attacker
        # hardly beat keypoints alone (test SSIM gap 0.06 with 1,200 steps: 0.08), at 300 / 600 it was 0.12 / 0.15
        "keypoints.max_keypoints": 600,
        "keypoints.match_max_keypoints": 300,
        "inversion.widths": [16, 32, 64, 64],
        # MAE only: EfficientNet-Lite0's term more than doubled stages 2–3 on two cores
        "recon.perceptual": "none",
        "pairs.n_train": 6_000,
        "pairs.n_val": 1_000,
        "pairs.per_image": 300,
        "utility_stage.epochs": 10,
        "utility_stage.batch": 512,
        "utility_stage.lr": 1e-3,  # at 1e-2 the validation FPR95 ended at 0.85 (best 0.51); here 0.09–0.2
        "inversion_stage.lr": 1e-3,
        "inversion_stage.batch": 8,
        "inversion_stage.epochs": 2,
        "inversion_stage.steps_per_epoch": 100,
        # λ chosen on the two validation photos: fresh attackers' validation SSIM for λ = 1 / 10 / 100 /
        # 1000 was 0.199 / 0.194 / 0.146 / 0.120 (raw SIFT 0.190, keypoints only 0.101; 300 joint steps
        # on batches of 8). The price is patch-level (validation FPR95 0.10 after stage 1, 0.73 after
        # stage 3 without Ψ, 0.59 with it); whole-image MMA on the demo's easy pairs hardly shows it
        "joint_stage.lam": 1000.0,
        # the learned-inverse adversary at the cpu preset's 0.3 of λ: on the two validation photos the
        # fresh attacker's best SSIM fell from 0.147 to 0.115 and stage 3's FPR95 from 0.73 to 0.59
        "joint_stage.inverse_ratio": 0.3,
        "joint_stage.lr": 1e-4,
        "joint_stage.lr_sift": 1e-4,
        "joint_stage.lr_phi": 1e-3,
        # 300 joint steps on batches of 4 maps: 200 on batches of 8 took longer and concealed less
        "joint_stage.epochs": 3,
        "joint_stage.steps_per_epoch": 100,
        "joint_stage.patch_batch": 256,
        "joint_stage.image_batch": 4,
        "attack.widths": [16, 32, 64, 64],
        "attack.lr": 1e-3,
        "attack.batch": 8,
        # raw SIFT's attacker is still gaining at 1,000 steps (0.287 test SSIM; 0.331 at 1,200), but
        # three attackers of 1,000 steps are what fits beside the training (~8 min in all on two cores;
        # Ψ took the training from 127 to 261 s)
        "attack.steps": 1_000,
        "attack.val_every": 100,
        "attack.n_figure": 3,
    },
    "tiny": {
        "images.size": 64,
        "images.detect_size": 128,
        "images.match_max_side": 200,
        "keypoints.max_keypoints": 60,
        "keypoints.match_max_keypoints": 150,
        "inversion.widths": [8, 16, 16],
        "recon.perceptual": "none",
        "pairs.n_train": 1_024,
        "pairs.n_val": 256,
        "pairs.per_image": 64,
        "utility_stage.epochs": 2,
        "utility_stage.batch": 128,
        "inversion_stage.lr": 1e-3,
        "inversion_stage.batch": 4,
        "inversion_stage.epochs": 2,
        "inversion_stage.steps_per_epoch": 3,
        "joint_stage.epochs": 2,
        "joint_stage.steps_per_epoch": 3,
        "joint_stage.patch_batch": 64,
        "joint_stage.image_batch": 4,
        "attack.widths": [8, 16, 16],
        "attack.lr": 1e-3,
        "attack.batch": 4,
        "attack.steps": 6,
        "attack.val_every": 3,
        "attack.n_figure": 3,
        "attack.inverse_mlp_steps": 20,
        "attack.inverse_mlp_max_steps": 60,
        "attack.matrix": ["direct"],
        "attack.oracle_k": [1, 4],
        "eval.hp_patches_per_seq": 40,
        "eval.retrieval_distractors": 200,
        "eval.fpr95_pairs": 400,
        "sfm.max_side": 400,
        "sfm.max_keypoints": 600,
    },
}

PRESETS = tuple(_PRESET_OVERRIDES)


def get_preset(name: str) -> Config:
    """The resolved :class:`Config` of a named preset (``tiny``, ``cpu`` or ``paper``)."""
    if name not in _PRESET_OVERRIDES:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = Config(preset=name)
    return cfg.with_overrides(_PRESET_OVERRIDES[name])


def load_config(preset: str | None = None, config_file: str | Path | None = None,
                overrides: list[str] | None = None) -> Config:
    """Resolve a config: a YAML file (if given) or a preset, then dotted overrides.

    A file written before ``attack.inverse_mlp_max_steps`` existed loads with 0 (the fixed budget
    it ran, so that old bench cells are recognised as such); given here, as the settings of a new
    command, it gets its preset's cap instead, so that the learned inverse trains to convergence."""
    if config_file is not None:
        raw = _read_yaml(config_file)
        cfg = Config.from_dict(raw)
        if _predates_inverse_cap(raw):
            cap = (get_preset(cfg.preset) if cfg.preset in _PRESET_OVERRIDES else Config()).attack.inverse_mlp_max_steps
            import logging

            logging.getLogger("ninjadesc").warning(
                "%s predates the converged learned inverse: attack.inverse_mlp_max_steps set to %d (its preset's); "
                "--set attack.inverse_mlp_max_steps=0 runs the fixed budget it recorded", config_file, cap)
            cfg = cfg.with_overrides({"attack.inverse_mlp_max_steps": cap})
    else:
        cfg = get_preset(preset or "cpu")
    if overrides:
        cfg = cfg.with_overrides(list(overrides))
    return cfg


# --------------------------------------------------------------------------- internals
def _split_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ValueError(f"override {item!r} must look like section.key=value")
    key, raw = item.split("=", 1)
    value = yaml.safe_load(raw)
    # YAML 1.1 reads on/off/yes/no as booleans: on the command line only true/false are, so that
    # `--set runtime.amp=off` means the string (a bool key still refuses "off" with its type's message)
    if isinstance(value, bool) and raw.strip().lower() not in ("true", "false"):
        value = raw.strip()
    return key.strip(), value


def _set_dotted(d: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = d
    for i, p in enumerate(parts[:-1]):
        if p not in node or not isinstance(node[p], dict):
            raise ValueError(f"unknown config key {key!r} (no section {'.'.join(parts[:i + 1])!r})")
        node = node[p]
    if parts[-1] not in node:
        raise ValueError(f"unknown config key {key!r}; known keys here: {', '.join(node)}")
    node[parts[-1]] = copy.deepcopy(value)


def _read_yaml(path: str | Path) -> Any:
    """A config file's YAML, as written (before :func:`_migrate`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    return yaml.safe_load(path.read_text()) or {}


def _predates_inverse_cap(d: Any) -> bool:
    """Whether config dict ``d`` was written when the learned inverse trained a fixed budget (no cap)."""
    att = d.get("attack") if isinstance(d, dict) else None
    return isinstance(att, dict) and "inverse_mlp_steps" in att and "inverse_mlp_max_steps" not in att


def _migrate(d: Any) -> Any:
    """Read a config written before a key was renamed or added: ``joint_stage.inverse_weight`` was Ψ's
    weight beside λ (Θ: L_util − λ·L_recon − w·L_inv); ``inverse_ratio`` is relative to λ, so it is
    w / λ. An ``attack.inverse_mlp_steps`` without ``inverse_mlp_max_steps`` was a fixed budget (one round)."""
    if _predates_inverse_cap(d):
        d = {**d, "attack": {**d["attack"], "inverse_mlp_max_steps": 0}}
    js = d.get("joint_stage") if isinstance(d, dict) else None
    if not isinstance(js, dict) or "inverse_weight" not in js:
        return d
    js = dict(js)
    w = float(js.pop("inverse_weight"))
    lam = float(js.get("lam", JointStageConf.lam))
    if w and not lam:
        raise ValueError(f"joint_stage.inverse_weight={w:g} with lam=0 has no inverse_ratio equivalent (Ψ now "
                         "needs λ > 0); set joint_stage.inverse_ratio and lam instead")
    js.setdefault("inverse_ratio", w / lam if w else 0.0)
    return {**d, "joint_stage": js}


def _from_dict(cls: type, d: dict[str, Any], prefix: str) -> Any:
    if not isinstance(d, dict):
        raise ValueError(f"config section {prefix or '<root>'!r} must be a mapping, got {d!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"unknown config key(s) {sorted(unknown)} in section {prefix or '<root>'!r}")
    kwargs = {}
    for name, value in d.items():
        f = fields[name]
        sub = _SECTIONS.get((cls.__name__, name))
        kwargs[name] = _from_dict(sub, value, f"{prefix}{name}.") if sub else _coerce(value, f.type, prefix + name)
    return cls(**kwargs)


def _coerce(value: Any, type_name: Any, key: str) -> Any:
    """Match a YAML value to the field's annotated type (YAML reads ``1e-3`` as a string)."""
    t = str(type_name).replace(" ", "")
    optional = t.endswith("|None")
    t = t.removesuffix("|None")
    if value is None:
        if optional:
            return None
        raise ValueError(f"config key {key!r} cannot be empty")
    if t == "str" and isinstance(value, bool):  # an unquoted off / no / yes / on in a YAML file
        raise ValueError(f"config key {key!r} must be a string, got {value!r}: YAML reads unquoted "
                         "on / off / yes / no as booleans, so quote the value (e.g. 'off')")
    try:
        if t == "float" and not isinstance(value, bool):
            return float(value)
        if t == "int" and not isinstance(value, bool):
            f = float(value)
            if f != int(f):
                raise ValueError
            return int(f)
        if t == "bool":
            if isinstance(value, bool):
                return value
            raise ValueError
        if t == "str":
            return str(value)
        if t.startswith("list[") and not isinstance(value, list):
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"config key {key!r} must be of type {t}, got {value!r}") from None
    return value


_SECTIONS: dict[tuple[str, str], type] = {
    ("Config", f.name): f.default_factory  # type: ignore[misc]
    for f in dataclasses.fields(Config)
    if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory)
}
