"""The cells of a bench: where each lives, what it computes, and when a finished one is stale.

A cell is finished when its ``metrics.json`` (``stages12.json`` for stages 1–2) exists under this
protocol version and its ``config.yaml`` agrees with the bench's on every setting the cell depends
on; otherwise it is moved to ``<cell>.stale`` and recomputed (an older ``.stale`` is replaced when it is
a cell the bench wrote, and anything else of that name is refused, never deleted).
"""

from __future__ import annotations

import copy
import logging
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config, config_difference
from ninjadesc.data.images import RUN_PHOTOS, ImageSet
from ninjadesc.engine import DistInfo
from ninjadesc.evaluation.attack import run_attack
from ninjadesc.evaluation.spec import resolve
from ninjadesc.evaluation.utility import UtilityData, evaluate_utility
from ninjadesc.training.train import (STAGES12_RESUME_SECTIONS, STAGES12_SECTIONS, prepare, stages_12_mismatch,
                                      train_stage_3, train_stages_12)
from ninjadesc.utils import NinjaError, read_json, write_json

log = logging.getLogger("ninjadesc")

# the config sections each kind of cell depends on (runtime threads / device / amp only change speed)
ATTACK_SECTIONS = ("preset", "base", "base_weights", "images", "keypoints", "recon", "attack")
UTILITY_SECTIONS = ("preset", "base", "base_weights", "images", "keypoints", "eval")
# (stage 3's Ψ starts from one round of the learned inverse: attack.inverse_mlp_steps)
LAM_SECTIONS = ("preset", *STAGES12_SECTIONS, "joint_stage", "attack.inverse_mlp_steps", "runtime.seed")
# ... and the attack settings an attack cell does not read: which attacks a bench runs, and the
# learned inverse's budget everywhere but in the inverse-mlp cells
NOT_READ_BY_ATTACKS = ("attack.matrix",)
INVERSE_ONLY = ("attack.inverse_mlp_steps", "attack.inverse_mlp_max_steps")
# SfM detects DoG keypoints with the keypoint settings (border, DoG threshold and orientation, …);
# the working size and keypoint budget come from sfm (sfm_config), so images is not one of them
SFM_SECTIONS = ("preset", "base", "base_weights", "keypoints", "sfm", "runtime.seed")

# The attack matrix (``bench --attacks``): each a cell ``attack_<name>/`` beside ``attack/``.
# needs_run: only NinjaDesc rows (the attack inverts a run's encoder or starts from its adversary).
ATTACKS: dict[str, dict[str, Any]] = {
    "direct": {"mode": "direct"},  # a fresh attacker (attack/, with the extra seeds)
    "long": {"mode": "direct", "steps_factor": 4},  # the same at 4× the steps
    "uresnet": {"mode": "direct", "arch": "uresnet"},  # another architecture, same steps
    "adaptive": {"mode": "adaptive", "needs_run": True},  # fine-tuned from the co-trained Φ
    "inverse-mlp": {"mode": "inverse-mlp", "needs_run": True},  # recover the base, invert it
    "nn": {"mode": "nn", "needs_run": True},  # nearest base descriptor of a database, invert it
    "transfer": {"mode": "transfer", "needs_run": True},  # raw's attacker on the descriptors as they are
}


# The subspace baseline (``bench --baselines subspace``): the base lifted to affine subspaces of
# these dimensions (Dusmanu et al., CVPR 2021; the NinjaDesc paper compares m = 2), rows
# ``subspace_m<m>``. Its attacks: ``attack/``, a fresh attacker on the descriptors the config's
# recovery (``subspace.recover``) gets back; ``attack_<recovery>/``, the same through each other
# recovery; ``attack_transfer/``, raw's attacker on the recovered descriptors. The worst case is over them.
SUBSPACE_DIMS = (2, 4)
# The noise baseline (``bench --baselines noise``): the base with Gaussian noise of these relative
# norms on every descriptor (``noise:SIGMA:raw:NAME``, :mod:`ninjadesc.features.noise`), rows
# ``noise_<σ>``: information removed, which no inverse restores. Its attacks: ``attack/``, a fresh
# attacker trained on the noisy descriptors; ``attack_transfer/``, raw's attacker on them.
NOISE_SIGMAS = (0.1, 0.25)
BASELINES = ("subspace", "noise")

# ``bench --model SPEC``: a trained NinjaDesc (a run folder or pretrained:NAME) benched as its λ's row
# instead of training one; the row's folder records which model its cells measured
MODEL_FILE = "model.json"


def subspace_row(m: int) -> str:
    return f"subspace_m{m}"


def noise_row(sigma: float) -> str:
    return f"noise_{sigma:g}"


def lam_name(lam: float) -> str:
    return f"lam_{lam:g}"


def train_suffix(train_seed: int | None, base_seed: int) -> str:
    """The folder suffix of a training seed's cells: none for the config's seed, ``_train<s>`` else."""
    return "" if train_seed is None or train_seed == base_seed else f"_train{train_seed}"


def attack_folder(seed: int, base_seed: int) -> str:
    return "attack" if seed == base_seed else f"attack_seed{seed}"


def default_lams(cfg: Config) -> list[float]:
    """The λ sweep when none is given: 0 (stage 1 alone), the preset's λ (``joint_stage.lam``) and
    ten times it, so that the default λ is always a cell and the curve spans a decade."""
    lam = cfg.joint_stage.lam
    return [0.0, lam, 10.0 * lam] if lam > 0 else [0.0]


def lam_config(cfg: Config, lam: float) -> Config:
    """A λ cell's config. λ = 0 is stage 1 alone: a joint stage without the adversary's term
    would only continue stage 1 at a lower rate, at the cost of a full joint stage; and without a
    joint stage nothing was trained through ``joint_stage.train_noise``, so it is sent without it."""
    alone = {"joint_stage.epochs": 0, "joint_stage.train_noise": 0.0} if lam == 0 else {}
    return cfg.with_overrides({"joint_stage.lam": lam, **alone})


def stale_reason(folder: Path, metrics: dict[str, Any], cfg: Config, sections: tuple[str, ...],
                 expect: dict[str, Any] | None = None, ignore: tuple[str, ...] = ()) -> str | None:
    """Why a finished cell cannot be reused (None: it can): another protocol, another value of a
    result key in ``expect`` (the attacker seed, the sequences; absent keys pass), or another setting
    (of ``sections``, less ``ignore``)."""
    if metrics.get("protocol") != PROTOCOL_VERSION:
        return f"measured under protocol {metrics.get('protocol')}, not {PROTOCOL_VERSION}"
    for key, want in (expect or {}).items():
        if metrics.get(key, want) != want:
            return f"{key} {metrics[key]!r}, not {want!r}"
    if not (folder / "config.yaml").is_file():
        return "no config.yaml beside its results"
    return config_difference(Config.load(folder / "config.yaml"), cfg, sections, ignore)


def attack_ignores(mode: str) -> tuple[str, ...]:
    """The attack settings a cell of this attack mode does not read (:func:`stale_reason`'s ``ignore``)."""
    return NOT_READ_BY_ATTACKS if mode == "inverse-mlp" else (*NOT_READ_BY_ATTACKS, *INVERSE_ONLY)


def reusable(folder: Path, results: str, cfg: Config, sections: tuple[str, ...]) -> bool:
    """``folder/results`` exists and nothing makes it stale."""
    f = folder / results
    return f.is_file() and stale_reason(folder, read_json(f), cfg, sections) is None


def retire(folder: Path, root: Path) -> None:
    """Move a stale cell (results and the attacker checkpoints a resume would pick up) to
    ``<folder>.stale``. An older ``<folder>.stale`` is deleted only when it is one the bench wrote:
    a real folder (no link) inside the bench's ``root`` holding a cell's ``config.yaml``; anything
    else there is the user's, and the bench refuses rather than delete it."""
    if not folder.exists():
        return
    old = folder.with_name(folder.name + ".stale")
    if old.exists() or old.is_symlink():
        why = _not_a_retired_cell(old, root)
        if why is not None:
            raise NinjaError(f"bench: {folder} is stale, but {old} {why}, so the bench did not write it and will not "
                             f"delete it: move it out of the way and rerun")
        shutil.rmtree(old)
    folder.replace(old)


def _not_a_retired_cell(old: Path, root: Path) -> str | None:
    """Why ``old`` is not a retired cell of the bench in ``root`` (None: it is one)."""
    if old.is_symlink():
        return "is a link"
    if not old.is_dir():
        return "is not a folder"
    top = Path(root).resolve()
    if top not in old.resolve().parents:
        return f"is not inside the bench's folder {root}"
    if not (old / "config.yaml").is_file():
        return "holds no config.yaml (every cell writes one first)"
    return None


def record_floor(folder: Path, floor: float) -> None:
    f = folder / "metrics.json"
    m = read_json(f)
    if m.get("floor_ssim") != floor:
        m["floor_ssim"] = floor
        write_json(f, m)


class Cells:
    """The bench's settings and every kind of cell it computes, each in its own folder under ``out``.

    Every cell method computes its cell when it is missing or stale and does nothing otherwise;
    :mod:`.plan` calls them (through :meth:`cell`) in dependency order, :mod:`.summary` reads the
    finished cells back."""

    def __init__(self, cfg: Config, images: dict[str, ImageSet], sequences: str | Path | list[str | Path], bases: list[str],
                 weights: dict[str, str], lams: list[float], out: Path, d: DistInfo,
                 cache_dir: str | Path | None = None, command: str = "", skip_bad: bool = False,
                 seeds: list[int] | None = None, sfm_dir: str | Path | None = None,
                 attacks: list[str] | None = None, faces: ImageSet | None = None, jobs: int = 1,
                 train_seeds: list[int] | None = None, baselines: list[str] | None = None,
                 model: str | None = None):
        from ninjadesc.bench.inputs import sfm_scenes

        self.cfg, self.images = cfg, images
        self.sequences = [Path(sequences)] if isinstance(sequences, (str, Path)) else [Path(p) for p in sequences]
        # repeats dropped: each base and λ is one set of cells
        self.bases, self.weights, self.lams = list(dict.fromkeys(bases)), weights, list(dict.fromkeys(lams))
        self.out, self.d, self.cache_dir, self.command, self.skip_bad = Path(out), d, cache_dir, command, skip_bad
        self.did_work = False
        self.sfm_scenes = sfm_scenes(sfm_dir) if sfm_dir is not None else []
        self.face_images = faces
        self.attack_names = list(dict.fromkeys(["direct", *(cfg.attack.matrix if attacks is None else attacks)]))
        unknown = [a for a in self.attack_names if a not in ATTACKS]
        if unknown:
            raise NinjaError(f"unknown attack {unknown[0]!r}; choose from {', '.join(ATTACKS)}")
        self.baselines = list(dict.fromkeys(baselines or []))
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise NinjaError(f"unknown baseline {bad[0]!r}; choose from {', '.join(BASELINES)}")
        if "subspace" in self.baselines and not cfg.subspace.database:
            raise NinjaError("the subspace baseline lifts descriptors with decoys from photos not under test: "
                             "--set subspace.database=DIR (e.g. the validation photos' folder)")
        self._utility_data: UtilityData | None = None
        # the last stages 1–2 prepared in this process, (base, training seed) → (data, Θ, Φ, results),
        # so that one process trains every λ from them without preparing the data again
        self._stages12: tuple[tuple[str, int | None], tuple] | None = None
        if jobs < 1:
            raise NinjaError(f"--jobs must be at least 1, got {jobs}")
        if jobs > 1 and d.enabled:
            raise NinjaError("--jobs runs cells side by side on one machine; under torchrun use --jobs 1")
        self.jobs = jobs
        # a trained model benched as the one λ row (its λ is the only one; nothing is trained)
        self.model = model
        if model is not None and (len(self.lams) != 1 or len(self.bases) != 1 or train_seeds):
            raise NinjaError("bench --model benches one trained model: its base and λ are the only ones, and it "
                             "has no further training seeds")
        base_seed = cfg.runtime.seed
        self.seeds = list(dict.fromkeys([base_seed, *(seeds or [])]))  # the config's seed first, no repeats
        self.train_seeds = list(dict.fromkeys([base_seed, *(train_seeds or [])]))
        if len(self.seeds) > 1 and cfg.joint_stage.lam not in lams:
            log.warning("bench: the default λ = %g (joint_stage.lam) is not in --lams; only raw and keypoints-only "
                        "get the extra seeds", cfg.joint_stage.lam)

    # ------------------------------------------------------------------ folders and settings
    def base_cfg(self, base: str, train_seed: int | None = None) -> Config:
        """The base's config; under ``train_seed`` (default the config's seed) for its training cells."""
        over = {"base": base, "base_weights": self.weights.get(base)}
        if train_seed is not None:
            over["runtime.seed"] = train_seed
        return self.cfg.with_overrides(over)

    def mean_dir(self) -> Path:
        return self.out / "mean-image" / "attack"

    def stages12_dir(self, base: str, train_seed: int | None = None) -> Path:
        return self.out / base / ("stages12" + train_suffix(train_seed, self.train_seeds[0]))

    def run_dir(self, base: str, lam: float, train_seed: int | None = None) -> Path:
        """A λ's run folder: ``lam_<λ>`` under the config's training seed (or None), ``lam_<λ>_train<s>`` under another."""
        return self.out / base / (lam_name(lam) + train_suffix(train_seed, self.train_seeds[0]))

    def row_cell(self, base: str, row: str | float, train_seed: int | None = None) -> tuple[str, Path]:
        """``(descriptor spec, cell folder)`` of a row: ``raw``, ``kponly`` or a λ (under ``train_seed``;
        with ``--model``, the model's spec and its row's folder)."""
        if row in ("raw", "kponly"):
            return f"{row}:{base}", self.out / base / str(row)
        run = self.run_dir(base, float(row), train_seed)
        return (self.model if self.model is not None else str(run)), run

    def claim_model_row(self) -> None:
        """With ``--model``: the λ row's folder holds the cells of this model. A folder that holds a
        trained run, or another model's cells (other weights), is retired first, so that no cell of
        another NinjaNet is read back as this model's."""
        if self.model is None or not self.d.is_main:
            return
        from ninjadesc.pretrained import sha256

        folder, sigma = self.model_parts()
        want = {"model": self.model, "ninjanet_sha256": sha256(folder / "ninjanet.safetensors")}
        if sigma:  # the same weights with noise on their output are another descriptor
            want["noise"] = sigma
        row = self.run_dir(self.bases[0], self.lams[0])
        have = read_json(row / MODEL_FILE) if (row / MODEL_FILE).is_file() else None
        same = have is not None and all(have.get(k, 0.0) == want.get(k, 0.0) for k in ("ninjanet_sha256", "noise"))
        if row.exists() and not same:
            log.warning("bench: %s holds %s: moved to %s.stale", row,
                        f"the cells of {have['model']}" if have else "a trained run's cells", row.name)
            retire(row, self.out)
        row.mkdir(parents=True, exist_ok=True)
        self.base_cfg(self.bases[0]).save(row / "config.yaml")  # as every cell's folder has (see retire)
        write_json(row / MODEL_FILE, want)

    def model_parts(self) -> tuple[Path, float]:
        """With ``--model``: the model's run folder and the noise σ on its descriptors (0: none;
        ``--model noise:SIGMA:SPEC`` benches SPEC's NinjaDesc as sent with noise)."""
        from ninjadesc.evaluation.spec import split_noise
        from ninjadesc.pretrained import run_dir

        sigma, inner = split_noise(self.model)
        return run_dir(inner), sigma

    def subspace_dims(self) -> list[int]:
        """The subspace baseline's dimensions (none without ``--baselines subspace``)."""
        return list(SUBSPACE_DIMS) if "subspace" in self.baselines else []

    def noise_sigmas(self) -> list[float]:
        """The noise baseline's noise levels (none without ``--baselines noise``)."""
        return list(NOISE_SIGMAS) if "noise" in self.baselines else []

    def noise_attack(self, base: str, sigma: float, name: str | None = None) -> None:
        """A noise row's attack: ``attack/`` (None: a fresh attacker on the noisy descriptors) or
        ``attack_transfer/`` (raw's attacker on them)."""
        folder = self.out / base / noise_row(sigma) / ("attack" if name is None else f"attack_{name}")
        transfer = name == "transfer"
        self.attack(f"noise:{sigma:g}:raw:{base}", self.weights.get(base), folder, self.floor_of(base),
                    name="transfer" if transfer else "direct", raw_attack=self.raw_direct(base) if transfer else None)

    def noise_utility(self, base: str, sigma: float) -> None:
        self.utility(f"noise:{sigma:g}:raw:{base}", self.weights.get(base),
                     self.out / base / noise_row(sigma) / "utility")

    def subspace_attacks(self) -> dict[str, str | None]:
        """The subspace rows' attacks besides ``attack/``, ``{name: recovery}``: a fresh attacker
        through each other recovery, and ``transfer`` (raw's attacker, the config's recovery)."""
        from ninjadesc.features.subspace_attacks import RECOVERIES

        return {**{r: r for r in RECOVERIES if r != self.cfg.subspace.recover}, "transfer": None}

    def subspace_cfg(self, base: str, m: int, recover: str | None = None) -> Config:
        over: dict[str, Any] = {"subspace.dim": m}
        if recover is not None:
            over["subspace.recover"] = recover
        return self.base_cfg(base).with_overrides(over)

    def seeds_for(self, row: str | float) -> list[int]:
        """Attacker seeds of a row: all of them for the headline rows (raw, keypoints only, the
        default λ), the config's seed for the rest."""
        return self.seeds if row in ("raw", "kponly", self.cfg.joint_stage.lam) else self.seeds[:1]

    def matrix_names(self, row: str | float) -> list[str]:
        """The attacks besides ``direct`` on a row (raw and keypoints only: those that need no run)."""
        extra = [n for n in self.attack_names if n != "direct"]
        return [n for n in extra if not ATTACKS[n].get("needs_run")] if row in ("raw", "kponly") else extra

    def raw_direct(self, base: str) -> Path:
        """Raw's direct attack of the config's seed: the attacker that the matrix's attacks reuse."""
        return self.out / base / "raw" / attack_folder(self.seeds[0], self.seeds[0])

    def floor_of(self, base: str) -> float:
        """The base's floor SSIM: the higher of keypoints only (mean over its seeds) and the mean image."""
        kp = [read_json(self.out / base / "kponly" / attack_folder(s, self.seeds[0]) / "metrics.json")
              for s in self.seeds]
        mean = read_json(self.mean_dir() / "metrics.json")
        return max(float(np.mean([a["ssim"] for a in kp])), mean["ssim"])

    def utility_data(self) -> UtilityData:
        if self._utility_data is None:
            self._utility_data = UtilityData(self.cfg, self.sequences, seed=self.cfg.runtime.seed)
        return self._utility_data

    # ------------------------------------------------------------------ one cell
    def cell(self, kind: str, base: str | None = None, *args) -> None:
        """Compute one cell of the plan (a :class:`~ninjadesc.jobs.Task` names this method)."""
        if kind not in ("stages12", "train"):
            self._stages12 = None  # the training data is not needed again: free it
        if kind == "mean-image":
            self.attack("mean-image", None, self.mean_dir())
        elif kind == "stages12":
            self.stages12(base, *args)
        elif kind == "train":
            self.train_lam(base, *args)
        elif kind == "utility":
            row, train_seed = args
            spec, folder = self.row_cell(base, row, train_seed)
            self.utility(spec, self.weights.get(base), folder / "utility")
        elif kind == "attack":
            self.row_attack(base, *args)
        elif kind in ("sfm", "localize"):
            self.scene(kind, base, *args)
        elif kind == "subspace-attack":
            self.subspace_attack(base, *args)
        elif kind == "subspace-utility":
            self.subspace_utility(base, *args)
        elif kind == "noise-attack":
            self.noise_attack(base, *args)
        elif kind == "noise-utility":
            self.noise_utility(base, *args)
        else:
            raise NinjaError(f"unknown bench cell kind {kind!r}")

    def _cell(self, folder: Path, what: str, fn: Callable[[], Any], cfg: Config, sections: tuple[str, ...],
              expect: dict[str, Any] | None = None,
              check: Callable[[dict[str, Any]], str | None] | None = None, ignore: tuple[str, ...] = ()) -> None:
        """Run ``fn`` unless ``folder`` holds a finished cell that nothing makes stale (``check``:
        one more reason, from its results; ``ignore``: settings of ``sections`` that do not count)."""
        done = folder / "metrics.json"
        if done.is_file():
            m = read_json(done)
            why = stale_reason(folder, m, cfg, sections, expect, ignore) or (check(m) if check else None)
            if why is None:
                log.info("bench: %s done, skipping", what)
                return
            log.warning("bench: %s is stale (%s): recomputing; the old results are in %s.stale", what, why,
                        folder.name)
            retire(folder, self.out)
        log.info("bench: %s", what)
        self.did_work = True
        fn()

    def _same_test_photos(self, metrics: dict[str, Any]) -> str | None:
        """Per-image figures are paired across cells by photo: a cell scored on other test photos is stale
        (with --skip-bad-images a cell may lack the photos that could not be read)."""
        got = (metrics.get("per_image") or {}).get("names")
        want = self.images["test"].names
        if got is None or got == want or (self.skip_bad and set(got) <= set(want)):
            return None
        other = next((n for n in got if n not in set(want)), None)
        return (f"scored on {len(got)} test photos, not the {len(want)} of --test-images"
                + (f" ({other!r} is not one of them)" if other is not None else ""))

    def attack(self, spec: str, weights: str | None, folder: Path, floor: float | None = None,
               seed: int | None = None, name: str = "direct", raw_attack: Path | None = None,
               cfg: Config | None = None) -> None:
        """One attack cell; ``cfg``: the row's own settings (a subspace row's lifting), else the bench's."""
        a = ATTACKS[name]
        cfg = cfg or self.cfg
        steps = cfg.attack.steps * a.get("steps_factor", 1)
        sections = (*ATTACK_SECTIONS, "subspace") if spec.startswith("subspace:") else ATTACK_SECTIONS

        def fn():
            desc = resolve(spec, weights)
            run_attack(cfg, desc, self.images["train"], self.images["val"], self.images["test"], folder,
                       self.d, a["mode"], a.get("arch"), steps, seed=seed, cache_dir=self.cache_dir,
                       resume=True, skip_bad=self.skip_bad, raw_attack=raw_attack, floor_ssim=floor)

        expect = {"seed": cfg.runtime.seed if seed is None else seed, "mode": a["mode"]}
        if spec != "mean-image":
            expect["steps"] = steps
        what = f"attack {spec}" + (f" ({name})" if name != "direct" else "") + (f" (seed {seed})" if seed is not None else "")
        self._cell(folder, what, fn, cfg, sections, expect, self._same_test_photos, attack_ignores(a["mode"]))

    def subspace_attack(self, base: str, m: int, name: str | None = None) -> None:
        """A subspace row's attack: ``attack/`` (None), or one of :meth:`subspace_attacks` in ``attack_<name>/``."""
        folder = self.out / base / subspace_row(m) / ("attack" if name is None else f"attack_{name}")
        recover = self.subspace_attacks()[name] if name is not None else None
        transfer = name == "transfer"
        self.attack(f"subspace:{base}", self.weights.get(base), folder, self.floor_of(base),
                    name="transfer" if transfer else "direct", raw_attack=self.raw_direct(base) if transfer else None,
                    cfg=self.subspace_cfg(base, m, recover))

    def subspace_utility(self, base: str, m: int) -> None:
        self.utility(f"subspace:{base}", self.weights.get(base), self.out / base / subspace_row(m) / "utility",
                     self.subspace_cfg(base, m))

    def row_attack(self, base: str, row: str | float, seed: int | None, name: str = "direct",
                   train_seed: int | None = None) -> None:
        """A row's attack: direct under attacker ``seed`` (``attack/`` or ``attack_seed<s>/``), or the
        matrix's ``name`` (``attack_<name>/``, the config's seed). NinjaDesc rows know their floor."""
        spec, folder = self.row_cell(base, row, train_seed)
        w = self.weights.get(base)
        floor = None if row in ("raw", "kponly") else self.floor_of(base)
        if name == "direct":
            self.attack(spec, w, folder / attack_folder(seed, self.seeds[0]), floor, seed)
        else:
            self.attack(spec, w, folder / f"attack_{name}", floor, None, name, self.raw_direct(base))

    def utility(self, spec: str, weights: str | None, folder: Path, cfg: Config | None = None) -> None:
        sequences = ", ".join(str(p) for p in self.sequences)  # as `ninjadesc utility` records them
        cfg = cfg or self.cfg
        sections = (*UTILITY_SECTIONS, "subspace") if spec.startswith("subspace:") else UTILITY_SECTIONS

        def fn():
            data = self.utility_data()
            if cfg is not self.cfg:  # the same sequences and patches, matched under the row's settings
                data = copy.copy(data)
                data.cfg = cfg
            m = {**evaluate_utility(resolve(spec, weights), data), "sequences": sequences}
            folder.mkdir(parents=True, exist_ok=True)
            cfg.save(folder / "config.yaml")
            write_json(folder / "metrics.json", m)

        self._cell(folder, f"utility {spec}", fn, cfg, sections, {"sequences": sequences})

    def scene(self, kind: str, base: str, key: str, scene: str | Path) -> None:
        """``sfm`` or ``localize`` (a scene with ``gt_cameras/``) of row ``key`` (raw or ``lam_<λ>``) on one
        ``--sfm`` scene, in ``OUT/<base>/<key>/<kind>/<scene>/``."""
        from ninjadesc.sfm.localize import run_localize
        from ninjadesc.sfm.reconstruct import run_sfm

        scene = Path(scene)
        cfg, w = self.base_cfg(base), self.weights.get(base)
        spec = f"raw:{base}" if key == "raw" else (self.model or str(self.out / base / key))
        folder = self.out / base / key / kind / scene.name
        gt = scene / "gt_cameras" if (scene / "gt_cameras").is_dir() else None

        def fn():
            folder.mkdir(parents=True, exist_ok=True)
            cfg.save(folder / "config.yaml")
            if kind == "sfm":
                run_sfm(cfg, scene, spec, folder, gt, None, w)
            else:
                run_localize(cfg, scene, gt, spec, folder, None, w)

        self._cell(folder, f"{kind} {scene.name} {spec}", fn, cfg, SFM_SECTIONS)

    # ------------------------------------------------------------------ training
    def stages12(self, base: str, train_seed: int | None = None):
        """``(data, Θ, Φ, results)`` of the base's stages 1–2 (``OUT/<base>/stages12``, or
        ``stages12_train<s>`` under another training seed): trained now, or reused when finished
        with the same settings."""
        key = (base, train_seed)
        if self._stages12 is not None and self._stages12[0] == key:
            return self._stages12[1]
        self._stages12 = None
        cfg = self.base_cfg(base, train_seed)
        self.did_work = True
        data = prepare(cfg, self.images["train"], self.images["val"], self.d, self.cache_dir, self.skip_bad)
        s12 = self.stages12_dir(base, train_seed)
        done = s12 / "stages12.json"
        r12 = read_json(done) if done.is_file() else None
        # why these stages 1–2 cannot be reused: finished with other settings, or interrupted with them
        why = (stale_reason(s12, r12, cfg, STAGES12_RESUME_SECTIONS) if r12 is not None
               else stages_12_mismatch(s12, cfg))
        if r12 is not None and why is None:
            from ninjadesc.training.train import load_stages_12

            theta0, phi0 = load_stages_12(data, s12)
        else:
            if self.d.is_main:
                # start afresh rather than mix settings
                if why is not None:
                    log.warning("bench: %s cannot be reused (%s): retrained; the old one is in %s.stale", s12, why,
                                s12.name)
                    retire(s12, self.out)
                s12.mkdir(parents=True, exist_ok=True)
                cfg.save(s12 / "config.yaml")
            theta0, phi0, r12 = train_stages_12(data, s12, self.d, resume=True)
            r12["protocol"] = PROTOCOL_VERSION
            if self.d.is_main:
                write_json(s12 / "stages12.json", r12)
        self._stages12 = (key, (data, theta0, phi0, r12))
        return self._stages12[1]

    def lams_to_train(self, base: str, train_seed: int | None = None) -> list[float]:
        """The λs whose run (under ``train_seed``) is missing or stale (none with ``--model``)."""
        if self.model is not None:
            return []
        cfg = self.base_cfg(base, train_seed)
        return [lam for lam in self.lams
                if not reusable(self.run_dir(base, lam, train_seed), "metrics.json", lam_config(cfg, lam), LAM_SECTIONS)]

    def train_lam(self, base: str, lam: float, train_seed: int | None = None) -> None:
        """Stage 3 of one λ (under ``train_seed``, default the config's seed) from the base's
        shared stage-2 state, unless its run is finished with the same settings."""
        cfg = self.base_cfg(base, train_seed)
        run = self.run_dir(base, lam, train_seed)
        lcfg = lam_config(cfg, lam)
        if reusable(run, "metrics.json", lcfg, LAM_SECTIONS):
            return
        self.did_work = True
        data, theta0, phi0, r12 = self.stages12(base, train_seed)
        s12 = self.stages12_dir(base, train_seed)
        t0 = time.perf_counter()
        data.cfg = lcfg
        theta, phi = copy.deepcopy(theta0), copy.deepcopy(phi0)
        if self.d.is_main:
            # finished but stale, or a --model's cells: it and its attacks start afresh
            if (run / "metrics.json").is_file() or (run / MODEL_FILE).is_file():
                log.warning("bench: %s is stale: retrained; the old run is in %s.stale", run, run.name)
                retire(run, self.out)
            run.mkdir(parents=True, exist_ok=True)
            lcfg.save(run / "config.yaml")
            # which photos Θ and Φ saw, as `ninjadesc train` records them: attacks refuse to test on them
            write_json(run / RUN_PHOTOS, {"train": self.images["train"].by_content(),
                                          "val": self.images["val"].by_content()})
        r3 = train_stage_3(data, theta, phi, run, self.d, resume=True)
        m = {"protocol": PROTOCOL_VERSION, "base": base, "lambda": lam, "train_seed": cfg.runtime.seed,
             "preset": cfg.preset,
             "stages": {**{k: v for k, v in r12.items() if k.startswith("stage")}, "stage3_joint": r3},
             "final_val_fpr95": r3["best_score"], "stage3_select": lcfg.joint_stage.select,
             "stage3_selected_epoch": r3["best_epoch"], "wall_s": time.perf_counter() - t0,
             "stages12_from": str(s12)}
        if self.d.is_main:
            write_json(run / "metrics.json", m)
