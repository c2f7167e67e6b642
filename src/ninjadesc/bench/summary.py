"""Reading the finished cells back into rows, and the rows into ``results.json``.

Per-image figures are paired across cells by test photo (the paired intervals, the per-seed
means): every attack read back must have scored the same photos, in the same order, as the mean
image; one that did not is refused with its folder named rather than paired by position.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ninjadesc.bench.cells import (MODEL_FILE, attack_folder, lam_config, lam_name, noise_row, record_floor,
                                   subspace_row)
from ninjadesc.config import Config
from ninjadesc.evaluation.attack import load_attack
from ninjadesc.evaluation.stats import mean_ci, paired_diff, paired_privacy, seed_mean, worst_case_privacy
from ninjadesc.utils import NinjaError, environment, read_json

if TYPE_CHECKING:
    from ninjadesc.bench.cells import Cells


class _Photos:
    """The test photos of the first attack read back; every later one must name the same."""

    def __init__(self) -> None:
        self.names: list[str] | None = None
        self.folder: Path | None = None

    def load(self, folder: Path) -> dict[str, Any]:
        m = load_attack(folder)
        names = list((m.get("per_image") or {}).get("names") or [])
        if self.names is None:
            self.names, self.folder = names, folder
        elif names != self.names:
            diff = next((f"photo {i + 1} is {a!r} there, {b!r} in {self.folder}" for i, (a, b) in
                         enumerate(zip(names, self.names)) if a != b),
                        f"{len(names)} photos there, {len(self.names)} in {self.folder}")
            raise NinjaError(f"bench: {folder} scored other test photos than {self.folder} ({diff}); per-image "
                             f"figures are paired by photo: move that cell aside (or use another --out) and rerun")
        return m


def collect(b: Cells) -> dict[str, Any]:
    """Every finished cell of the plan, per base: ``{"raw": {"attack": [per seed], "utility", "matrix"},
    "kponly", "mean-image", "lams": {λ: {"train", "attack", "utility", "matrix", "train_seed_runs"}},
    "floor_ssim", "sfm"?}``. Records each base's floor in its direct attacks and the mean image."""
    s0 = b.seeds[0]
    photos = _Photos()
    photos.load(b.mean_dir())  # the photos every attack must have scored
    per_base: dict[str, Any] = {}
    for base in b.bases:
        root = b.out / base
        floor = b.floor_of(base)

        def direct(folder: Path, seeds: list[int]) -> list[dict[str, Any]]:
            """The direct attacks of a cell, with the floor recorded in them."""
            out = []
            for s in seeds:
                f = folder / attack_folder(s, s0)
                record_floor(f, floor)
                out.append(photos.load(f))
            return out

        def matrix(folder: Path, row: str | float) -> dict[str, dict[str, Any]]:
            return {n: photos.load(folder / f"attack_{n}") for n in b.matrix_names(row)}

        raw = root / "raw"
        per_base[base] = {"raw": {"attack": direct(raw, b.seeds), "utility": read_json(raw / "utility" / "metrics.json"),
                                  "matrix": matrix(raw, "raw")},
                          "kponly": {"attack": direct(root / "kponly", b.seeds)}}
        record_floor(b.mean_dir(), floor)
        lam_rows = {}
        for lam in b.lams:
            run = b.run_dir(base, lam)
            runs = []
            for ts in b.train_seeds[1:]:
                r = b.run_dir(base, lam, ts)
                runs.append({"train_seed": ts, "train": read_json(r / "metrics.json"), "attack": direct(r, [s0]),
                             "utility": read_json(r / "utility" / "metrics.json")})
            # a --model row was not trained here: it has no training record
            train = read_json(run / "metrics.json") if b.model is None else {}
            lam_rows[lam] = {"utility": read_json(run / "utility" / "metrics.json"), "train": train,
                             "attack": direct(run, b.seeds_for(lam)), "matrix": matrix(run, lam),
                             "train_seed_runs": runs}
        per_base[base].update({"mean-image": {"attack": [load_attack(b.mean_dir())]}, "lams": lam_rows,
                               "floor_ssim": floor})
        sub = {}
        for m in b.subspace_dims():
            folder = root / subspace_row(m)
            sub[m] = {"attack": direct(folder, [s0]), "utility": read_json(folder / "utility" / "metrics.json"),
                      "matrix": {n: photos.load(folder / f"attack_{n}") for n in b.subspace_attacks()}}
        if sub:
            per_base[base]["subspace"] = sub
        noisy = {}
        for sigma in b.noise_sigmas():
            folder = root / noise_row(sigma)
            noisy[sigma] = {"attack": direct(folder, [s0]), "utility": read_json(folder / "utility" / "metrics.json"),
                            "matrix": {"transfer": photos.load(folder / "attack_transfer")}}
        if noisy:
            per_base[base]["noise"] = noisy
        if b.sfm_scenes:
            sfm: dict[str, Any] = {}
            for scene in b.sfm_scenes:
                kinds = ("sfm", "localize") if (scene / "gt_cameras").is_dir() else ("sfm",)
                for row in ("raw", *map(lam_name, b.lams)):
                    sfm.setdefault(scene.name, {})[row] = {k: read_json(root / row / k / scene.name / "metrics.json")
                                                           for k in kinds}
            per_base[base]["sfm"] = sfm
    return per_base


UTILITY_KEYS = ("verification_map", "matching_map", "retrieval_map")
SFM_KEYS = {"sfm": ("n_images", "registered_images", "points3d", "observations", "mean_track_length",
                    "mean_reprojection_error", "median_position_error_m", "median_rotation_error_deg", "recall",
                    "failure", "wall_s"),
            "localize": ("n_queries", "n_localized", "recall", "median_position_error_m", "median_rotation_error_deg",
                         "mean_inliers", "wall_s")}


def _selected(stage: dict[str, Any]) -> dict[str, Any]:
    """The history row of the epoch a stage selected (its best), not simply its last."""
    hist = stage.get("history")
    if not hist:  # a λ = 0 cell has no joint stage, a --model row no training record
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
    (``att``, ``util``) with the further seeds' cells (``runs``, from :func:`collect`).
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


def matrix_row(direct: dict[str, Any], matrix: dict[str, dict[str, Any]] | None, raw: dict[str, Any],
               floors: list[list[float]], seed: int = 0) -> dict[str, Any]:
    """A row's attacks side by side, every one at the config's attacker seed: ``direct`` (that
    seed's fresh attacker, ``direct``'s metrics) and each attack of the matrix (``matrix``, by name),
    each paired per photo against ``raw`` (raw's direct attacker of the same seed) and the ``floors``
    (per-image SSIMs of keypoints only and the mean image at that seed).

    ``attacks``: ``{name: {ssim, psnr, mae, wall_s, gap_closed, ci}}`` (the learned inverse's also
    ``regressor: {steps_run, converged}``); ``worst_case``: ``{attack,
    ssim, ssim_ci, gap_closed, ci}``, the attack leaving the least of the gap closed, with the
    interval of :func:`~ninjadesc.evaluation.stats.worst_case_privacy`. Gap closed and its intervals
    are in %; the row's own ``ssim`` and ``gap_closed_pct`` stay the direct attack's over all seeds."""
    cells = {"direct": direct, **(matrix or {})}
    priv = worst_case_privacy(raw["per_image"]["ssim"], {n: m["per_image"]["ssim"] for n, m in cells.items()},
                              floors, seed)

    def pct(v):
        return None if v is None else (100.0 * v if not isinstance(v, list) else [100.0 * x for x in v])

    attacks = {}
    for name, m in cells.items():
        p = priv["attacks"][name]
        attacks[name] = {"ssim": m["ssim"], "psnr": m["psnr"], "mae": m["mae"], "wall_s": m.get("wall_s"),
                         "steps": m.get("steps"), "arch": m.get("arch"),
                         "gap_closed": pct(p["gap_closed"]), "ci": pct(p["ci"])}
        if "inverse_mlp" in m:  # the learned inverse's regressor: its steps, and whether it converged
            attacks[name]["regressor"] = {k: m["inverse_mlp"][k] for k in ("steps_run", "converged")}
    w = priv["worst_case"]
    worst = {"attack": w["attack"], "ssim": w["ssim"],
             "ssim_ci": mean_ci(cells[w["attack"]]["per_image"]["ssim"], seed),
             "gap_closed": pct(w["gap_closed"]), "ci": pct(w["ci"])}
    return {"attacks": attacks, "worst_case": worst}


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


def summarise(per_base: dict[str, Any], bench: Cells) -> dict[str, Any]:
    """``results.json`` (without the faces and the call's timing) from :func:`collect`'s cells."""
    out: dict[str, Any] = {"preset": bench.cfg.preset, "seed": bench.cfg.runtime.seed, "attack_seeds": bench.seeds,
                           "train_seeds": bench.train_seeds,
                           "attacks": bench.attack_names,
                           "headline_lambda": bench.cfg.joint_stage.lam, "bases": {},
                           "lams": bench.lams, "command": bench.command, "environment": environment(),
                           "images": {k: len(v) for k, v in bench.images.items()},
                           "sequences": ", ".join(map(str, bench.sequences)), "config": bench.cfg.to_dict(),
                           "baselines": bench.baselines, "model": bench.model}
    model_cfg = None  # --model's run config: a NinjaNet trained through its noise is benched with it
    if bench.model is not None:  # which weights the name stood for (a packaged model's card checks it)
        claim = bench.run_dir(bench.bases[0], bench.lams[0]) / MODEL_FILE
        out["model_ninjanet_sha256"] = read_json(claim)["ninjanet_sha256"] if claim.is_file() else None
        folder, sigma = bench.model_parts()
        if sigma:  # --model noise:SIGMA:…: those weights, sent with noise
            out["model_noise"] = sigma
        model_cfg = Config.load(folder / "config.yaml")
        # the settings the model was trained with: ``config`` is the bench's, which trained nothing
        out["model_config"] = model_cfg.to_dict()
    total = 0.0
    mean_wall = 0.0
    for base, b in per_base.items():
        raw_u = b["raw"]["utility"]
        raw_att = attack_row(b["raw"]["attack"])
        seed = bench.cfg.runtime.seed
        # the matrix at the config's attacker seed: raw's and the floors' attackers of that seed
        raw0 = b["raw"]["attack"][0]
        floors0 = [b["kponly"]["attack"][0]["per_image"]["ssim"], b["mean-image"]["attack"][0]["per_image"]["ssim"]]
        rows = {"raw": {**raw_att, **utility_row(raw_u, None),
                        **matrix_row(raw0, b["raw"].get("matrix"), raw0, floors0, seed)},
                "kponly": attack_row(b["kponly"]["attack"]), "mean-image": attack_row(b["mean-image"]["attack"])}
        for lam, r in b["lams"].items():
            att, util = attack_row(r["attack"]), utility_row(r["utility"], raw_u)
            sigma = (model_cfg or lam_config(bench.cfg, lam)).joint_stage.train_noise
            trained = {"train_noise": sigma} if sigma else {}
            seeds_row = (train_seed_row(att, util, r["train_seed_runs"], raw_u, bench.train_seeds)
                         if r.get("train_seed_runs") else {})
            # the row's own figures: the mean over training seeds; the matrix: the config training seed's
            rows[lam_name(lam)] = {"lambda": lam, **({"model_noise": out["model_noise"]} if "model_noise" in out else {}),
                                   **trained,
                                   **att, **util, **seeds_row,
                                   **matrix_row(r["attack"][0], r.get("matrix"), raw0, floors0, seed),
                                   "train_wall_s": r["train"].get("wall_s"),
                                   "adversary_val_ssim": _selected(r["train"].get("stages", {}).get("stage3_joint", {})).get(
                                       "val_adversary_ssim"),
                                   "stage3_selected_epoch": r["train"].get("stage3_selected_epoch")}
        for m, r in (b.get("subspace") or {}).items():
            # the baseline: its attacks are the recoveries (direct: the config's, subspace.recover)
            att = attack_row(r["attack"])
            rows[subspace_row(m)] = {"subspace_dim": m, "recovery": r["attack"][0].get("recovery"),
                                     "recovered_cosine": r["attack"][0].get("recovered_cosine"), **att,
                                     **utility_row(r["utility"], raw_u),
                                     **matrix_row(r["attack"][0], r["matrix"], raw0, floors0, seed)}
        for sigma, r in (b.get("noise") or {}).items():
            # the baseline: a fresh attacker on the noisy descriptors, and raw's attacker on them
            rows[noise_row(sigma)] = {"noise_sigma": sigma, **attack_row(r["attack"]), **utility_row(r["utility"], raw_u),
                                      **matrix_row(r["attack"][0], r["matrix"], raw0, floors0, seed)}
        raw_ssim, floor = rows["raw"]["ssim"], b["floor_ssim"]
        floors = [rows["kponly"]["ssim_per_image"], rows["mean-image"]["ssim_per_image"]]
        for key in ([lam_name(lam) for lam in b["lams"]] + [subspace_row(m) for m in b.get("subspace") or {}]
                    + [noise_row(sg) for sg in b.get("noise") or {}]):
            r = rows[key]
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
        st = b["lams"][next(iter(b["lams"]))]["train"].get("stages", {}) if b["lams"] else {}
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
        # the subspace baseline's utility (its attacks are counted with every row's above)
        walls += [(r["utility"] or {}).get("seconds", 0) for r in (b.get("subspace") or {}).values()]
        walls += [(r["utility"] or {}).get("seconds", 0) for r in (b.get("noise") or {}).values()]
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
