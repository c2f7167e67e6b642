"""``ninjadesc bench``: the λ sweep — the paper's central experiment on whatever data you have.

For each base descriptor, every cell is a sub-folder of OUT; a cell is finished when its
``metrics.json`` exists under this protocol version and its ``config.yaml`` agrees with the bench's
on every setting the cell depends on (else it is recomputed, with a warning), so an interrupted
bench resumes where it stopped (and a finished one does no work)::

    OUT/mean-image/attack/          the mean training image (no descriptors at all)
    OUT/<base>/raw/attack/          a fresh attacker on the raw base descriptor
    OUT/<base>/raw/utility/         its utility
    OUT/<base>/kponly/attack/       keypoint positions only
    OUT/<base>/stages12/            training stages 1 and 2, once per base (they do not depend on λ)
    OUT/<base>/lam_<λ>/             stage 3 from the shared stage-2 state (a full run folder; λ = 0 is
                                    stage 1 alone, with no joint stage)
    OUT/<base>/lam_<λ>/attack/      a fresh attacker on that NinjaDesc, same budget as the raw one
    OUT/<base>/lam_<λ>/utility/     its utility
    OUT/<base>/<raw|lam_λ>/sfm/<scene>/       with ``--sfm DIR``: ``ninjadesc sfm`` on each scene
    OUT/<base>/<raw|lam_λ>/localize/<scene>/  and ``ninjadesc localize`` where it has gt_cameras/

``--attacks direct,long,adaptive,inverse-mlp,nn,uresnet`` adds, beside each ``attack/``, a cell
``attack_<name>/`` per other attack (on raw the ones that apply: long, uresnet); each row then
carries every attack's figures and the worst case (the highest SSIM) in ``results.json``.

Extra attacker seeds (``--seeds 0,1,2``) add sibling cells ``attack_seed<s>/`` to the headline
cells — raw, keypoints only and the default λ (``joint_stage.lam``) — in the same folder; every
other cell has one attacker (the config's seed). Per-image SSIMs are averaged over seeds, and each
λ row carries paired bootstrap 95 % intervals over the test images (:mod:`ninjadesc.evaluation.stats`).

Extra training seeds (``--train-seeds 0,1,2``) train every λ again from scratch under each other
seed (``runtime.seed``: the training pairs, the initialisation, the batches), in sibling cells::

    OUT/<base>/stages12_train<s>/   stages 1–2 under training seed s
    OUT/<base>/lam_<λ>_train<s>/    stage 3 from them, with attack/ (the config's attacker seed) and utility/

A λ row's figures are then the mean over its training seeds (each seed's per-image SSIM first
averaged over that cell's attacker seeds), and its intervals resample the training seeds as well as
the test images (:mod:`ninjadesc.evaluation.stats`; λs are paired by seed as by image). The extra
attacker seeds, the attack matrix, SfM, faces and the reconstructions figure stay on the config's
training seed, the cells without a suffix.

``--faces DIR`` scores every row's direct attacker (trained on the usual photos) on the face photos
in DIR, with the rate at which a face detector finds the original's face in the reconstructions
(:mod:`ninjadesc.evaluation.faces`), and draws ``faces.png``.

``--jobs N`` computes the training, attack and utility cells side by side in N processes
(:mod:`ninjadesc.jobs`; stages 1–2 first, then the joint stages and the attacks that wait on them),
the CPU cores shared out between them; each cell gives the numbers it gives alone with that many
threads. Then every cell is read back as in a one-process bench.

Then ``results.json``, ``tradeoff.png``, ``reconstructions.png``, ``report.md`` and ``report.html``.
"""

from __future__ import annotations

import copy
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config, config_difference
from ninjadesc.data.images import ImageSet
from ninjadesc.engine import DistInfo
from ninjadesc.evaluation.attack import load_attack, run_attack
from ninjadesc.evaluation.spec import resolve
from ninjadesc.evaluation.stats import mean_ci, paired_diff, paired_privacy, seed_mean
from ninjadesc.evaluation.utility import UtilityData, evaluate_utility
from ninjadesc.jobs import Task
from ninjadesc.training.train import (STAGES12_RESUME_SECTIONS, STAGES12_SECTIONS, prepare, stages_12_mismatch,
                                      train_stage_3, train_stages_12)
from ninjadesc.utils import NinjaError, environment, read_json, write_json

log = logging.getLogger("ninjadesc")


def lam_name(lam: float) -> str:
    return f"lam_{lam:g}"


def train_suffix(train_seed: int | None, base_seed: int) -> str:
    """The folder suffix of a training seed's cells: none for the config's seed, ``_train<s>`` else."""
    return "" if train_seed is None or train_seed == base_seed else f"_train{train_seed}"


def default_lams(cfg: Config) -> list[float]:
    """The λ sweep when none is given: 0 (stage 1 alone), the preset's λ (``joint_stage.lam``) and
    ten times it, so that the default λ is always a cell and the curve spans a decade."""
    lam = cfg.joint_stage.lam
    return [0.0, lam, 10.0 * lam] if lam > 0 else [0.0]


def lam_config(cfg: Config, lam: float) -> Config:
    """A λ cell's config. λ = 0 is stage 1 alone: a joint stage without the adversary's term
    would only continue stage 1 at a lower rate, at the cost of a full joint stage."""
    return cfg.with_overrides({"joint_stage.lam": lam, **({"joint_stage.epochs": 0} if lam == 0 else {})})


class Bench:
    def __init__(self, cfg: Config, images: dict[str, ImageSet], sequences: str | Path | list[str | Path], bases: list[str],
                 weights: dict[str, str], lams: list[float], out: Path, d: DistInfo,
                 cache_dir: str | Path | None = None, command: str = "", skip_bad: bool = False,
                 seeds: list[int] | None = None, sfm_dir: str | Path | None = None,
                 attacks: list[str] | None = None, faces: ImageSet | None = None, jobs: int = 1,
                 train_seeds: list[int] | None = None):
        self.cfg, self.images = cfg, images
        self.sequences = [Path(sequences)] if isinstance(sequences, (str, Path)) else [Path(p) for p in sequences]
        # repeats dropped: each base and λ is one set of cells
        self.bases, self.weights, self.lams = list(dict.fromkeys(bases)), weights, list(dict.fromkeys(lams))
        self.out, self.d, self.cache_dir, self.command, self.skip_bad = Path(out), d, cache_dir, command, skip_bad
        self.did_work = False
        self.sfm_scenes = sfm_scenes(sfm_dir) if sfm_dir is not None else []
        self.face_images = faces
        self.attack_names = list(dict.fromkeys(["direct", *(attacks or [])]))
        unknown = [a for a in self.attack_names if a not in ATTACKS]
        if unknown:
            raise NinjaError(f"unknown attack {unknown[0]!r}; choose from {', '.join(ATTACKS)}")
        self._utility_data: UtilityData | None = None
        if jobs < 1:
            raise NinjaError(f"--jobs must be at least 1, got {jobs}")
        if jobs > 1 and d.enabled:
            raise NinjaError("--jobs runs cells side by side on one machine; under torchrun use --jobs 1")
        self.jobs = jobs
        base_seed = cfg.runtime.seed
        self.seeds = list(dict.fromkeys([base_seed, *(seeds or [])]))  # the config's seed first, no repeats
        self.train_seeds = list(dict.fromkeys([base_seed, *(train_seeds or [])]))
        if len(self.seeds) > 1 and cfg.joint_stage.lam not in lams:
            log.warning("bench: the default λ = %g (joint_stage.lam) is not in --lams; only raw and keypoints-only "
                        "get the extra seeds", cfg.joint_stage.lam)

    # ------------------------------------------------------------------ cells
    def _cell(self, folder: Path, what: str, fn, cfg: Config, sections: tuple[str, ...],
              expect: dict[str, Any] | None = None) -> dict[str, Any]:
        done = folder / "metrics.json"
        if done.is_file():
            m = read_json(done)
            why = _stale(folder, m, cfg, sections, expect)
            if why is None:
                log.info("bench: %s done, skipping", what)
                return m
            log.warning("bench: %s is stale (%s): recomputing; the old results are in %s.stale", what, why,
                        folder.name)
            _retire(folder)
        log.info("bench: %s", what)
        self.did_work = True
        return fn()

    def utility_data(self) -> UtilityData:
        if self._utility_data is None:
            self._utility_data = UtilityData(self.cfg, self.sequences, seed=self.cfg.runtime.seed)
        return self._utility_data

    def attack(self, spec: str, weights: str | None, folder: Path, floor: float | None = None,
               seed: int | None = None, name: str = "direct", raw_attack: Path | None = None) -> dict[str, Any]:
        a = ATTACKS[name]
        steps = self.cfg.attack.steps * a.get("steps_factor", 1)

        def fn():
            desc = resolve(spec, weights)
            return run_attack(self.cfg, desc, self.images["train"], self.images["val"], self.images["test"], folder,
                              self.d, a["mode"], a.get("arch"), steps, seed=seed, cache_dir=self.cache_dir,
                              resume=True, skip_bad=self.skip_bad, raw_attack=raw_attack, floor_ssim=floor)

        expect = {"seed": self.cfg.runtime.seed if seed is None else seed, "mode": a["mode"]}
        if spec != "mean-image":
            expect["steps"] = steps
        what = f"attack {spec}" + (f" ({name})" if name != "direct" else "") + (f" (seed {seed})" if seed is not None else "")
        return self._cell(folder, what, fn, self.cfg, ATTACK_SECTIONS, expect)

    def attack_matrix(self, spec: str, weights: str | None, cell: Path, names: list[str], floor: float | None,
                      raw_attack: Path) -> dict[str, dict[str, Any]]:
        """The attacks other than ``direct`` on one cell: ``cell/attack_<name>/`` each (config seed)."""
        return {n: self.attack(spec, weights, cell / f"attack_{n}", floor, None, n, raw_attack) for n in names}

    def attacks(self, spec: str, weights: str | None, cell: Path, seeds: list[int],
                floor: float | None = None) -> list[dict[str, Any]]:
        """One attack per seed: ``cell/attack`` for the config's seed, ``cell/attack_seed<s>`` for others."""
        return [self.attack(spec, weights, cell / attack_folder(s, self.seeds[0]), floor, s) for s in seeds]

    def utility(self, spec: str, weights: str | None, folder: Path) -> dict[str, Any]:
        sequences = ", ".join(str(p) for p in self.sequences)  # as `ninjadesc utility` records them

        def fn():
            m = {**evaluate_utility(resolve(spec, weights), self.utility_data()), "sequences": sequences}
            folder.mkdir(parents=True, exist_ok=True)
            self.cfg.save(folder / "config.yaml")
            write_json(folder / "metrics.json", m)
            return m

        return self._cell(folder, f"utility {spec}", fn, self.cfg, UTILITY_SECTIONS, {"sequences": sequences})

    def sfm(self, base: str, specs: dict[str, str]) -> dict[str, dict[str, dict[str, Any]]]:
        """``{scene: {row: {"sfm": metrics, "localize": metrics}}}``: SfM of every ``--sfm`` scene, and
        localisation where the scene has ``gt_cameras/``, for each descriptor row (raw, each λ)."""
        from ninjadesc.sfm.localize import run_localize
        from ninjadesc.sfm.reconstruct import run_sfm

        cfg, w = self.base_cfg(base), self.weights.get(base)
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for scene in self.sfm_scenes:
            gt = scene / "gt_cameras" if (scene / "gt_cameras").is_dir() else None
            for key, spec in specs.items():
                cell = self.out / base / key
                row = {"sfm": self._scene_cell(cell / "sfm" / scene.name, f"sfm {scene.name} {spec}", cfg,
                                               lambda f: run_sfm(cfg, scene, spec, f, gt, None, w))}
                if gt is not None:
                    row["localize"] = self._scene_cell(cell / "localize" / scene.name, f"localize {scene.name} {spec}",
                                                       cfg, lambda f: run_localize(cfg, scene, gt, spec, f, None, w))
                out.setdefault(scene.name, {})[key] = row
        return out

    def _scene_cell(self, folder: Path, what: str, cfg: Config, run) -> dict[str, Any]:
        """A cell whose command writes its own metrics.json into ``folder`` (``run(folder)``)."""
        def fn():
            folder.mkdir(parents=True, exist_ok=True)
            cfg.save(folder / "config.yaml")
            return run(folder)

        return self._cell(folder, what, fn, cfg, SFM_SECTIONS)

    def faces(self) -> tuple[dict[str, Any], list, list]:
        """The direct attackers of every row scored on the face photos, with the face-detection
        rate of their reconstructions: ``(rows, figure columns, figure captions)``."""
        from ninjadesc.evaluation.attack import check_disjoint
        from ninjadesc.evaluation.faces import FaceDetector, detection_rate, load_attacker
        from ninjadesc.evaluation.image_metrics import batch_metrics
        from ninjadesc.features.samples import prepare_targets
        from ninjadesc.inverter import predict
        from ninjadesc.utils import amp_dtype

        faces = self.face_images
        check_disjoint(self.images["train"], self.images["val"], faces)
        detector = FaceDetector()
        dev, amp = self.d.device, amp_dtype(self.cfg.runtime.amp, self.d.device)
        targets = None
        preds: list[tuple[str, torch.Tensor]] = []
        for base in self.bases:
            w, root = self.weights.get(base), self.out / base
            rows = [(f"raw:{base}", f"raw:{base}", root / "raw" / "attack")]
            rows += [(f"{base} {lam_name(lam)}", str(root / lam_name(lam)), root / lam_name(lam) / "attack")
                     for lam in self.lams]
            rows += [(f"kponly:{base}", f"kponly:{base}", root / "kponly" / "attack")]
            for key, spec, cell in rows:
                s = resolve(spec, w).samples(faces, self.base_cfg(base), False, self.cache_dir, self.skip_bad, "faces")
                targets = s.images if targets is None else targets
                preds.append((key, predict(load_attacker(cell), s, self.cfg.attack.batch, dev, amp)))
        mean = prepare_targets(self.images["train"], self.cfg, self.cfg.images.flip, self.skip_bad)[0].mean(0)
        preds.append(("mean-image", mean.expand_as(targets).clone()))
        out: dict[str, Any] = {}
        det = detection_rate(detector, targets, targets)
        out["original"] = {"face_detect_rate": det["n_with_face"] / len(targets), "ssim": 1.0,
                           "n_images": len(targets)}
        columns, captions = [("original", list(targets))], [None]
        for key, pred in preds:
            m = batch_metrics(pred, targets)
            det = detection_rate(detector, targets, pred)
            out[key] = {"face_detect_rate": det["face_detect_rate"], "ssim": float(np.mean(m["ssim"])),
                        "n_images": len(targets), "n_with_face": det["n_with_face"]}
            columns.append((key, list(pred)))
            captions.append([f"SSIM {v:.2f}" + ("" if f is None else (" face" if f else " no face"))
                             for v, f in zip(m["ssim"], det["found"])])
        return out, columns, captions

    def base_cfg(self, base: str, train_seed: int | None = None) -> Config:
        """The base's config; under ``train_seed`` (default the config's seed) for its training cells."""
        over = {"base": base, "base_weights": self.weights.get(base)}
        if train_seed is not None:
            over["runtime.seed"] = train_seed
        return self.cfg.with_overrides(over)

    def stages12_dir(self, base: str, train_seed: int | None = None) -> Path:
        return self.out / base / ("stages12" + train_suffix(train_seed, self.train_seeds[0]))

    def run_dir(self, base: str, lam: float, train_seed: int | None = None) -> Path:
        """A λ's run folder: ``lam_<λ>`` under the config's training seed (or None), ``lam_<λ>_train<s>`` under another."""
        return self.out / base / (lam_name(lam) + train_suffix(train_seed, self.train_seeds[0]))

    def stages12(self, base: str, train_seed: int | None = None):
        """``(data, Θ, Φ, results)`` of the base's stages 1–2 (``OUT/<base>/stages12``, or
        ``stages12_train<s>`` under another training seed): trained now, or reused when finished
        with the same settings."""
        cfg = self.base_cfg(base, train_seed)
        self.did_work = True
        data = prepare(cfg, self.images["train"], self.images["val"], self.d, self.cache_dir, self.skip_bad)
        s12 = self.stages12_dir(base, train_seed)
        done = s12 / "stages12.json"
        r12 = read_json(done) if done.is_file() else None
        # why these stages 1–2 cannot be reused: finished with other settings, or interrupted with them
        why = _stale(s12, r12, cfg, STAGES12_RESUME_SECTIONS) if r12 is not None else stages_12_mismatch(s12, cfg)
        if r12 is not None and why is None:
            from ninjadesc.training.train import load_stages_12

            theta0, phi0 = load_stages_12(data, s12)
        else:
            if self.d.is_main:
                # start afresh rather than mix settings
                if why is not None:
                    log.warning("bench: %s cannot be reused (%s): retrained; the old one is in %s.stale", s12, why,
                                s12.name)
                    _retire(s12)
                s12.mkdir(parents=True, exist_ok=True)
                cfg.save(s12 / "config.yaml")
            theta0, phi0, r12 = train_stages_12(data, s12, self.d, resume=True)
            r12["protocol"] = PROTOCOL_VERSION
            if self.d.is_main:
                write_json(s12 / "stages12.json", r12)
        return data, theta0, phi0, r12

    def lams_to_train(self, base: str, lams: list[float] | None = None,
                      train_seed: int | None = None) -> list[float]:
        """The λs (of ``lams``, default all) whose run (under ``train_seed``) is missing or stale."""
        cfg = self.base_cfg(base, train_seed)
        return [lam for lam in (self.lams if lams is None else lams)
                if not _reusable(self.run_dir(base, lam, train_seed), "metrics.json", lam_config(cfg, lam),
                                 LAM_SECTIONS)]

    def train_lams(self, base: str, lams: list[float] | None = None,
                   train_seed: int | None = None) -> dict[float, dict[str, Any]]:
        """Stages 1–2 once, then stage 3 for every λ (of ``lams``, default all) missing, all from the
        same stage-2 state; under ``train_seed`` (default the config's seed)."""
        cfg = self.base_cfg(base, train_seed)
        lams = self.lams if lams is None else lams
        todo = self.lams_to_train(base, lams, train_seed)
        results = {lam: read_json(self.run_dir(base, lam, train_seed) / "metrics.json") for lam in lams
                   if lam not in todo}
        if not todo:
            return results
        data, theta0, phi0, r12 = self.stages12(base, train_seed)
        s12 = self.stages12_dir(base, train_seed)
        for lam in todo:
            t0 = time.perf_counter()
            run = self.run_dir(base, lam, train_seed)
            lcfg = lam_config(cfg, lam)
            data.cfg = lcfg
            theta, phi = copy.deepcopy(theta0), copy.deepcopy(phi0)
            if self.d.is_main:
                if (run / "metrics.json").is_file():  # finished but stale: it and its attacks start afresh
                    log.warning("bench: %s is stale: retrained; the old run is in %s.stale", run, run.name)
                    _retire(run)
                run.mkdir(parents=True, exist_ok=True)
                lcfg.save(run / "config.yaml")
            r3 = train_stage_3(data, theta, phi, run, self.d, resume=True)
            m = {"protocol": PROTOCOL_VERSION, "base": base, "lambda": lam, "train_seed": cfg.runtime.seed,
                 "preset": cfg.preset,
                 "stages": {**{k: v for k, v in r12.items() if k.startswith("stage")}, "stage3_joint": r3},
                 "final_val_fpr95": r3["best_score"], "stage3_select": lcfg.joint_stage.select,
                 "stage3_selected_epoch": r3["best_epoch"], "wall_s": time.perf_counter() - t0,
                 "stages12_from": str(s12)}
            if self.d.is_main:
                write_json(run / "metrics.json", m)
            results[lam] = m
        return results

    def train_seed_runs(self, base: str, floor: float) -> dict[float, list[dict[str, Any]]]:
        """Every λ's cells under the further training seeds (``train_seeds[1:]``, in that order):
        ``{λ: [{"train_seed", "train", "attack": [metrics], "utility"}, …]}``, computed where missing.
        One attacker each, of the config's seed; the extra attacker seeds stay on the config's
        training seed."""
        w = self.weights.get(base)
        out: dict[float, list[dict[str, Any]]] = {lam: [] for lam in self.lams}
        for ts in self.train_seeds[1:]:
            train = self.train_lams(base, None, ts)
            for lam in self.lams:
                run = self.run_dir(base, lam, ts)
                self.attacks(str(run), w, run, self.seeds[:1], floor)
                folder = run / attack_folder(self.seeds[0], self.seeds[0])
                _record_floor(folder, floor)
                out[lam].append({"train_seed": ts, "train": train[lam], "attack": [load_attack(folder)],
                                 "utility": self.utility(str(run), w, run / "utility")})
        return out

    # ------------------------------------------------------------------ cells side by side (--jobs)
    def row_cell(self, base: str, row: str | float, train_seed: int | None = None) -> tuple[str, Path]:
        """``(descriptor spec, cell folder)`` of a row: ``raw``, ``kponly`` or a λ (under ``train_seed``)."""
        if row in ("raw", "kponly"):
            return f"{row}:{base}", self.out / base / str(row)
        run = self.run_dir(base, float(row), train_seed)
        return str(run), run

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

    def floor_of(self, base: str, kponly: list[dict[str, Any]] | None = None) -> float:
        """The base's floor SSIM: the higher of keypoints only (mean over its seeds) and the mean image."""
        kp = kponly or [read_json(self.out / base / "kponly" / attack_folder(s, self.seeds[0]) / "metrics.json")
                        for s in self.seeds]
        mean = read_json(self.out / "mean-image" / "attack" / "metrics.json")
        return max(float(np.mean([a["ssim"] for a in kp])), mean["ssim"])

    def cell(self, kind: str, base: str, row: str | float | None = None, seed: int | None = None,
             name: str = "direct", train_seed: int | None = None) -> None:
        """One cell of :meth:`plan` (the sequential :meth:`run` computes the same cells in the same folders)."""
        w = self.weights.get(base)
        if kind == "stages12":
            self.stages12(base, train_seed)
        elif kind == "train":
            self.train_lams(base, [float(row)], train_seed)
        elif kind == "utility":
            spec, cell = self.row_cell(base, row, train_seed)
            self.utility(spec, w, cell / "utility")
        elif kind == "attack":
            spec, cell = self.row_cell(base, row, train_seed)
            floor = None if row in ("raw", "kponly") else self.floor_of(base)
            if name == "direct":
                self.attack(spec, w, cell / attack_folder(seed, self.seeds[0]), floor, seed)
            else:
                self.attack(spec, w, cell / f"attack_{name}", floor, None, name, self.raw_direct(base))
        else:
            raise NinjaError(f"unknown bench cell kind {kind!r}")

    def plan(self) -> list[Task]:
        """Every training, attack and utility cell of the sweep as tasks with their dependencies
        (the mean image, SfM and faces stay in :meth:`run`). Priorities put the longest chain first:
        stages 1–2, then the joint stages, then the attacks waiting on them, then the rest."""
        tasks = []
        for base in self.bases:
            def key(*parts) -> str:
                return "/".join([base, *map(str, parts)])

            raw_direct = key("raw", attack_folder(self.seeds[0], self.seeds[0]))
            kponly = tuple(key("kponly", attack_folder(s, self.seeds[0])) for s in self.seeds)
            for row in ("raw", "kponly"):
                for s in self.seeds:
                    tasks.append(Task(key(row, attack_folder(s, self.seeds[0])), "cell", ("attack", base, row, s),
                                      priority=3))
            tasks.append(Task(key("raw", "utility"), "cell", ("utility", base, "raw"), priority=4))
            tasks += [Task(key("raw", f"attack_{n}"), "cell", ("attack", base, "raw", None, n), priority=5)
                      for n in self.matrix_names("raw")]
            # every training seed: its stages 1–2 and λ runs; the extra attacker seeds and the attack
            # matrix only on the config's training seed
            for ts in self.train_seeds:
                primary = ts == self.train_seeds[0]
                s12 = self.stages12_dir(base, ts).name
                todo = self.lams_to_train(base, None, ts)
                if todo:
                    tasks.append(Task(key(s12), "cell", ("stages12", base, None, None, "direct", ts), priority=0))
                for lam in self.lams:
                    run = self.run_dir(base, lam, ts).name
                    trained = ()
                    if lam in todo:
                        tasks.append(Task(key(run), "cell", ("train", base, lam, None, "direct", ts), (key(s12),), 1))
                        trained = (key(run),)
                    for s in (self.seeds_for(lam) if primary else self.seeds[:1]):
                        tasks.append(Task(key(run, attack_folder(s, self.seeds[0])), "cell",
                                          ("attack", base, lam, s, "direct", ts), trained + kponly, 2))
                    tasks.append(Task(key(run, "utility"), "cell", ("utility", base, lam, None, "direct", ts),
                                      trained, 4))
                    if primary:
                        tasks += [Task(key(run, f"attack_{n}"), "cell", ("attack", base, lam, None, n),
                                       trained + kponly + (raw_direct,), 5) for n in self.matrix_names(lam)]
        return tasks

    def run_parallel(self) -> bool:
        """Compute the cells of :meth:`plan` on ``jobs`` processes, each with the cores shared out
        (``runtime.threads``, when set, per job). Returns whether any cell did work."""
        from ninjadesc.jobs import cpu_cores, run_tasks

        threads = self.cfg.runtime.threads or max(1, cpu_cores() // self.jobs)
        worker = copy.copy(self)
        worker.jobs, worker._utility_data = 1, None
        worker.cfg = self.cfg.with_overrides({"runtime.threads": threads})
        log.info("bench: %d jobs side by side, %d thread(s) each", self.jobs, threads)
        return run_tasks(self.plan(), worker, self.jobs, threads, desc="bench cells")

    # ------------------------------------------------------------------ the sweep
    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.out.mkdir(parents=True, exist_ok=True)
        mean_folder = self.out / "mean-image" / "attack"
        self.attack("mean-image", None, mean_folder)
        if self.jobs > 1:  # the cells first, side by side; the pass below then only reads them back
            self.did_work |= self.run_parallel()
        per_base: dict[str, Any] = {}
        for base in self.bases:
            w = self.weights.get(base)
            root = self.out / base
            self.attacks(f"raw:{base}", w, root / "raw", self.seeds)
            raw_u = self.utility(f"raw:{base}", w, root / "raw" / "utility")
            kp = self.attacks(f"kponly:{base}", w, root / "kponly", self.seeds)
            floor = self.floor_of(base, kp)
            train = self.train_lams(base)
            cells = {"raw": root / "raw", "kponly": root / "kponly", **{lam: root / lam_name(lam) for lam in self.lams}}
            seeds_of = {key: self.seeds_for(key) for key in cells}
            lam_rows = {}
            raw_direct = self.raw_direct(base)
            matrix = {"raw": self.attack_matrix(f"raw:{base}", w, root / "raw",
                                                self.matrix_names("raw"), None, raw_direct)}
            for lam in self.lams:
                run = cells[lam]
                self.attacks(str(run), w, run, seeds_of[lam], floor)
                lam_rows[lam] = {"utility": self.utility(str(run), w, run / "utility"), "train": train[lam]}
                matrix[lam] = self.attack_matrix(str(run), w, run, self.matrix_names(lam), floor, raw_direct)
            # every attack of this base now knows the floor; read them back with it
            loaded = {}
            for key, cell in cells.items():
                folders = [cell / attack_folder(s, self.seeds[0]) for s in seeds_of[key]]
                for f in folders:
                    _record_floor(f, floor)
                loaded[key] = [load_attack(f) for f in folders]
            _record_floor(mean_folder, floor)
            for lam in self.lams:
                lam_rows[lam]["attack"] = loaded[lam]
                lam_rows[lam]["matrix"] = matrix[lam]
            for lam, runs in self.train_seed_runs(base, floor).items():
                lam_rows[lam]["train_seed_runs"] = runs
            per_base[base] = {"raw": {"attack": loaded["raw"], "utility": raw_u, "matrix": matrix["raw"]},
                              "kponly": {"attack": loaded["kponly"]},
                              "mean-image": {"attack": [load_attack(mean_folder)]},
                              "lams": lam_rows, "floor_ssim": floor}
            if self.sfm_scenes:
                per_base[base]["sfm"] = self.sfm(base, {"raw": f"raw:{base}",
                                                        **{lam_name(lam): str(cells[lam]) for lam in self.lams}})
        from ninjadesc.report.bench_report import write_report

        results = summarise(per_base, self)
        face_figure = None
        if self.face_images is not None:
            results["faces"], *face_figure = self.faces()
            results["faces_images"] = len(self.face_images)
        results["wall_s_this_call"] = time.perf_counter() - t0
        results["jobs"] = self.jobs
        if self.d.is_main:
            if face_figure is not None:
                from ninjadesc.report.figures import image_grid

                image_grid(face_figure[0], self.out / "faces.png", captions=face_figure[1])
            write_report(results, per_base, self)
        return results


# the config sections each kind of cell depends on (runtime threads / device / amp only change speed)
ATTACK_SECTIONS = ("preset", "base", "base_weights", "images", "keypoints", "recon", "attack")
UTILITY_SECTIONS = ("preset", "base", "base_weights", "images", "keypoints", "eval")
LAM_SECTIONS = ("preset", *STAGES12_SECTIONS, "joint_stage", "runtime.seed")
SFM_SECTIONS = ("preset", "base", "base_weights", "sfm", "runtime.seed")

# The attack matrix (``bench --attacks``): each a cell ``attack_<name>/`` beside ``attack/``.
# needs_run: only NinjaDesc rows (the attack inverts a run's encoder or starts from its adversary).
ATTACKS: dict[str, dict[str, Any]] = {
    "direct": {"mode": "direct"},  # a fresh attacker (attack/, with the extra seeds)
    "long": {"mode": "direct", "steps_factor": 4},  # the same at 4× the steps
    "uresnet": {"mode": "direct", "arch": "uresnet"},  # another architecture, same steps
    "adaptive": {"mode": "adaptive", "needs_run": True},  # fine-tuned from the co-trained Φ
    "inverse-mlp": {"mode": "inverse-mlp", "needs_run": True},  # recover the base, invert it
    "nn": {"mode": "nn", "needs_run": True},  # nearest base descriptor of a database, invert it
}


def sfm_scenes(folder: str | Path) -> list[Path]:
    """The scenes of ``--sfm DIR``: DIR itself when it holds images, else its sub-folders that do."""
    from ninjadesc.sfm.features import has_scene_images

    folder = Path(folder)
    if not folder.is_dir():
        raise NinjaError(f"--sfm {folder} is not a folder")

    if has_scene_images(folder):
        return [folder]
    scenes = sorted(d for d in folder.iterdir() if d.is_dir() and has_scene_images(d))
    if not scenes:
        raise NinjaError(f"--sfm {folder} holds no scene (a folder of images, or of images/ and gt_cameras/)")
    return scenes


def _stale(folder: Path, metrics: dict[str, Any], cfg: Config, sections: tuple[str, ...],
           expect: dict[str, Any] | None = None) -> str | None:
    """Why a finished cell cannot be reused (None: it can): another protocol, another value of a
    result key in ``expect`` (the attacker seed, the sequences; absent keys pass), or another setting."""
    if metrics.get("protocol") != PROTOCOL_VERSION:
        return f"measured under protocol {metrics.get('protocol')}, not {PROTOCOL_VERSION}"
    for key, want in (expect or {}).items():
        if metrics.get(key, want) != want:
            return f"{key} {metrics[key]!r}, not {want!r}"
    if not (folder / "config.yaml").is_file():
        return "no config.yaml beside its results"
    return config_difference(Config.load(folder / "config.yaml"), cfg, sections)


def _reusable(folder: Path, results: str, cfg: Config, sections: tuple[str, ...]) -> bool:
    """``folder/results`` exists and nothing makes it stale."""
    f = folder / results
    return f.is_file() and _stale(folder, read_json(f), cfg, sections) is None


def _retire(folder: Path) -> None:
    """Move a stale cell (results and the attacker checkpoints a resume would pick up) to ``<folder>.stale``."""
    if folder.exists():
        old = folder.with_name(folder.name + ".stale")
        if old.exists():
            shutil.rmtree(old)
        folder.replace(old)


def attack_folder(seed: int, base_seed: int) -> str:
    return "attack" if seed == base_seed else f"attack_seed{seed}"


def _record_floor(folder: Path, floor: float) -> None:
    f = folder / "metrics.json"
    m = read_json(f)
    if m.get("floor_ssim") != floor:
        m["floor_ssim"] = floor
        write_json(f, m)


UTILITY_KEYS = ("verification_map", "matching_map", "retrieval_map")
SFM_KEYS = {"sfm": ("n_images", "registered_images", "points3d", "observations", "mean_track_length",
                    "mean_reprojection_error", "median_position_error_m", "median_rotation_error_deg", "recall",
                    "failure", "wall_s"),
            "localize": ("n_queries", "n_localized", "recall", "median_position_error_m", "median_rotation_error_deg",
                         "mean_inliers", "wall_s")}


def _selected(stage: dict[str, Any]) -> dict[str, Any]:
    """The history row of the epoch a stage selected (its best), not simply its last."""
    hist = stage["history"]
    if not hist:  # a λ = 0 cell has no joint stage
        return {}
    best = stage.get("best_epoch", len(hist) - 1)
    return next((h for h in hist if h["epoch"] == best), hist[-1])


def utility_row(u: dict[str, Any] | None, raw: dict[str, Any] | None) -> dict[str, Any]:
    if u is None:
        return {}
    row = {k: u.get(k) for k in UTILITY_KEYS}
    row["mean_map"] = sum(row[k] for k in UTILITY_KEYS) / 3 if all(row[k] is not None for k in UTILITY_KEYS) else None
    for t in (1, 3, 5):
        row[f"mma@{t}"] = (u.get("mma") or {}).get(str(t))
    row["fpr95"] = u.get("fpr95")
    row["mean_keypoints"], row["mean_matches"] = u.get("mean_keypoints"), u.get("mean_matches")
    if raw is not None and raw is not u:
        r = utility_row(raw, None)
        for k in ("mean_map", "mma@3"):
            if row.get(k) is not None and r.get(k):
                row[f"{k}_change_pct"] = 100.0 * (row[k] - r[k]) / r[k]
    return row


def attack_row(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's privacy figures over its attacker seeds: means of the seeds' means, the per-seed
    SSIMs, the per-image SSIMs averaged over seeds and a bootstrap interval of their mean."""
    first = runs[0]
    row = {k: first.get(k) for k in ("steps", "arch", "lr_schedule")}
    for k in ("mae", "ssim", "psnr"):
        row[k] = float(np.mean([r[k] for r in runs]))
    row["seeds"] = [r.get("seed") for r in runs]
    row["ssim_per_seed"] = [r["ssim"] for r in runs]
    row["ssim_seed_range"] = [min(row["ssim_per_seed"]), max(row["ssim_per_seed"])]
    row["wall_s"] = float(sum(r.get("wall_s") or 0 for r in runs))
    row["converged"] = [(r.get("learning_curve") or {}).get("converged") for r in runs]
    per_image = seed_mean([r["per_image"]["ssim"] for r in runs])
    row["ssim_per_image"] = per_image.tolist()
    row["ssim_ci"] = mean_ci(per_image)
    return row


def train_seed_row(att: dict[str, Any], util: dict[str, Any], runs: list[dict[str, Any]],
                   raw_u: dict[str, Any] | None, train_seeds: list[int]) -> dict[str, Any]:
    """A λ row over its training seeds: the config seed's :func:`attack_row` and :func:`utility_row`
    (``att``, ``util``) with the further seeds' cells (``runs``, from :meth:`Bench.train_seed_runs`).
    SSIM, MAE, PSNR and every utility figure become means over the seeds (None where a seed lacks
    one); ``ssim_per_image`` the per-image mean, ``ssim_per_image_by_train_seed`` the ``(S, n)``
    values behind it and ``ssim_ci`` their two-way interval; the per-seed SSIM, MMA@3 and FPR95 are
    kept beside them. The attacker-seed keys (``seeds``, ``ssim_per_seed``, ``converged``,
    ``wall_s``) and the training keys stay those of the config's training seed."""
    atts = [att, *(attack_row(r["attack"]) for r in runs)]
    utils = [util, *(utility_row(r["utility"], raw_u) for r in runs)]
    by_seed = np.array([a["ssim_per_image"] for a in atts])
    row: dict[str, Any] = {k: float(np.mean([a[k] for a in atts])) for k in ("mae", "ssim", "psnr")}
    row.update({"train_seeds": list(train_seeds), "ssim_per_train_seed": [a["ssim"] for a in atts],
                "ssim_per_image_by_train_seed": by_seed.tolist(), "ssim_per_image": by_seed.mean(0).tolist(),
                "ssim_ci": mean_ci(by_seed), "converged_per_train_seed": [a["converged"] for a in atts]})
    row["ssim_train_seed_range"] = [min(row["ssim_per_train_seed"]), max(row["ssim_per_train_seed"])]

    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    for k in util:
        vals = [u.get(k) for u in utils]
        if all(map(number, vals)):
            row[k] = float(np.mean(vals))
        elif number(util[k]):  # a seed without the figure: no mean rather than one seed's value
            row[k] = None
    for k in ("mma@3", "fpr95"):
        row[f"{k}_per_train_seed"] = [u.get(k) for u in utils]
    # the further seeds' joint stages, attackers and utility (their stages 1–2 are counted per base)
    row["train_seed_compute_s"] = float(sum((r["train"].get("wall_s") or 0) + (r["utility"] or {}).get("seconds", 0)
                                            for r in runs) + sum(a["wall_s"] for a in atts[1:]))
    return row


def matrix_row(direct: dict[str, Any], matrix: dict[str, dict[str, Any]] | None) -> dict[str, Any]:
    """``attacks``: ``{name: {ssim, psnr, mae, wall_s}}`` (direct: its :func:`attack_row`, the mean
    over its seeds) and ``worst_case``: the attack with the highest SSIM (the most revealing)."""
    attacks = {"direct": {k: direct[k] for k in ("ssim", "psnr", "mae", "wall_s")}}
    for name, m in (matrix or {}).items():
        attacks[name] = {"ssim": m["ssim"], "psnr": m["psnr"], "mae": m["mae"], "wall_s": m.get("wall_s"),
                         "steps": m.get("steps"), "arch": m.get("arch")}
    worst = max(attacks, key=lambda n: attacks[n]["ssim"])
    return {"attacks": attacks, "worst_case": {"ssim": attacks[worst]["ssim"], "attack": worst}}


def _per_image(row: dict[str, Any]) -> list:
    """A row's per-image SSIMs for the intervals: ``(S, n)`` over its training seeds where it has several."""
    return row.get("ssim_per_image_by_train_seed") or row["ssim_per_image"]


def lambda_curve(rows: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """SSIM along λ: for each pair of neighbouring λs (ascending), the paired difference
    SSIM(larger λ) − SSIM(smaller λ) over the test images (and training seeds, where there are
    several) with its 95 % CI, and ``monotone``: True when no step rises beyond its interval (lower
    end > 0), the reading the λ knob needs."""
    lams = sorted((r["lambda"], r) for k, r in rows.items() if k.startswith("lam_"))
    steps = []
    for (la, a), (lb, b) in zip(lams, lams[1:]):
        d = paired_diff(_per_image(a), _per_image(b), seed)
        rises = d["ci"] is not None and d["ci"][0] > 0
        steps.append({"from": la, "to": lb, "ssim_diff": d["mean"], "ci": d["ci"], "rises": rises})
    return {"steps": steps, "monotone": not any(s["rises"] for s in steps) if steps else None}


def summarise(per_base: dict[str, Any], bench: Bench) -> dict[str, Any]:
    out: dict[str, Any] = {"preset": bench.cfg.preset, "seed": bench.cfg.runtime.seed, "attack_seeds": bench.seeds,
                           "train_seeds": bench.train_seeds,
                           "attacks": bench.attack_names,
                           "headline_lambda": bench.cfg.joint_stage.lam, "bases": {},
                           "lams": bench.lams, "command": bench.command, "environment": environment(),
                           "images": {k: len(v) for k, v in bench.images.items()},
                           "sequences": ", ".join(map(str, bench.sequences)), "config": bench.cfg.to_dict()}
    total = 0.0
    mean_wall = 0.0
    for base, b in per_base.items():
        raw_u = b["raw"]["utility"]
        raw_att = attack_row(b["raw"]["attack"])
        rows = {"raw": {**raw_att, **utility_row(raw_u, None), **matrix_row(raw_att, b["raw"].get("matrix"))},
                "kponly": attack_row(b["kponly"]["attack"]), "mean-image": attack_row(b["mean-image"]["attack"])}
        for lam, r in b["lams"].items():
            att, util = attack_row(r["attack"]), utility_row(r["utility"], raw_u)
            seeds_row = (train_seed_row(att, util, r["train_seed_runs"], raw_u, bench.train_seeds)
                         if r.get("train_seed_runs") else {})
            # direct: the row's figures (the mean over training seeds); the matrix: the config seed's
            rows[lam_name(lam)] = {"lambda": lam, **att, **util, **seeds_row,
                                   **matrix_row({**att, **seeds_row}, r.get("matrix")),
                                   "train_wall_s": r["train"].get("wall_s"),
                                   "adversary_val_ssim": _selected(r["train"]["stages"]["stage3_joint"]).get(
                                       "val_adversary_ssim"),
                                   "stage3_selected_epoch": r["train"].get("stage3_selected_epoch")}
        raw_ssim, floor = rows["raw"]["ssim"], b["floor_ssim"]
        floors = [rows["kponly"]["ssim_per_image"], rows["mean-image"]["ssim_per_image"]]
        for lam in b["lams"]:
            r = rows[lam_name(lam)]
            gap = raw_ssim - floor
            r["gap_closed_pct"] = 100.0 * (raw_ssim - r["ssim"]) / gap if gap > 0 else None
            ci = paired_privacy(rows["raw"]["ssim_per_image"], _per_image(r), floors, bench.cfg.runtime.seed)
            r["ssim_diff_vs_raw"] = ci["diff"]
            g = ci["gap_closed"]["ci"]
            r["gap_closed_ci_pct"] = [100.0 * v for v in g] if g and gap > 0 else None
        # compute: attacks, utility evaluations, stages 1–2 once, stage 3 per λ (the mean image is shared)
        walls = [v.get("wall_s") or 0 for k, v in rows.items() if k != "mean-image"]
        walls += [v.get("train_wall_s") or 0 for v in rows.values()]
        walls += [(b["raw"]["utility"] or {}).get("seconds", 0)] + [r["utility"].get("seconds", 0)
                                                                   for r in b["lams"].values()]
        st = b["lams"][next(iter(b["lams"]))]["train"]["stages"] if b["lams"] else {}
        walls += [st.get(k, {}).get("seconds", 0) for k in ("stage1_utility", "stage2_inversion")]
        # the attack matrix (direct is already counted) and the SfM / localisation cells
        walls += [a.get("wall_s") or 0 for v in rows.values() for n, a in (v.get("attacks") or {}).items()
                  if n != "direct"]
        # the further training seeds: their cells per λ, and their stages 1–2 once per seed
        walls += [v.get("train_seed_compute_s") or 0 for v in rows.values()]
        first = next(iter(b["lams"].values()), {})
        walls += [run["train"]["stages"].get(k, {}).get("seconds", 0) for run in first.get("train_seed_runs") or []
                  for k in ("stage1_utility", "stage2_inversion")]
        if "sfm" in b:
            walls += [m.get("wall_s") or 0 for sc in b["sfm"].values() for r in sc.values() for m in r.values()]
        total += sum(walls)
        out["bases"][base] = {"rows": rows, "floor_ssim": floor, "floor_from": "kponly" if rows["kponly"]["ssim"] >=
                              rows["mean-image"]["ssim"] else "mean-image", "compute_s": sum(walls),
                              "lambda_curve": lambda_curve(rows, bench.cfg.runtime.seed)}
        if "sfm" in b:
            out["bases"][base]["sfm"] = {scene: {key: {kind: {k: m.get(k) for k in SFM_KEYS[kind]} for kind, m in r.items()}
                                                 for key, r in sc.items()} for scene, sc in b["sfm"].items()}
        mean_wall = rows["mean-image"].get("wall_s") or 0
    out["compute_s"] = total + mean_wall
    return out
