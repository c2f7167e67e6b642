"""``ninjadesc sfm``: features → COLMAP database → verification → incremental mapping → metrics.

Output folder: ``features.h5``, ``database.db``, ``pairs.txt`` (the pairs written, with at least
``sfm.min_matches`` matches), ``sparse/<k>/`` (every model COLMAP made), ``metrics.json``; with
``colmap-sift`` or the ``colmap`` reference also ``colmap_features.db`` (COLMAP's extraction).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config
from ninjadesc.evaluation.spec import resolve
from ninjadesc.sfm import colmap_sift
from ninjadesc.sfm.database import require_pycolmap
from ninjadesc.sfm.features import camera_groups, extract_scene, scene_images
from ninjadesc.sfm.gt import GtCamera, pose_summary, read_gt, rotation_error_deg
from ninjadesc.sfm.matching import exhaustive_pairs, read_pairs
from ninjadesc.sfm.pipeline import build_database, check_output_folder, match_scene  # noqa: F401 (match_scene: callers)
from ninjadesc.utils import NinjaError, environment, write_json

log = logging.getLogger("ninjadesc")

MIN_MODEL_SIZE = 3  # COLMAP's default (10) would discard whole models of small scenes


def mapper_options(cfg: Config):
    pc = require_pycolmap()
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = cfg.sfm.threads or -1  # COLMAP: -1 = all cores
    opts.random_seed = opts.mapper.random_seed = opts.triangulation.random_seed = cfg.runtime.seed
    opts.min_model_size = MIN_MODEL_SIZE
    return opts


def model_table(rec) -> dict[str, Any]:
    """The paper's SfM table for one COLMAP model."""
    return {"registered_images": int(rec.num_reg_images()), "points3d": int(rec.num_points3D()),
            "observations": int(rec.compute_num_observations()),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None}


def camera_pose(image) -> tuple[np.ndarray, np.ndarray]:
    """A registered COLMAP image's camera-to-world rotation ``(3, 3)`` and centre ``(3,)``."""
    cfw = image.cam_from_world()
    return cfw.rotation.matrix().T, np.asarray(image.projection_center())


def align_and_score(rec, gt: dict[str, GtCamera], cfg: Config) -> dict[str, Any]:
    """Align a model to the ground-truth centres (robust similarity) and score every GT image;
    images the model did not register are failures."""
    pc = require_pycolmap()
    reg = {im.name: im for im in rec.images.values() if im.has_pose}
    common = [n for n in gt if n in reg]
    res: dict[str, Any] = {"aligned": False, "aligned_on": len(common)}
    errors: dict[str, tuple[float, float] | None] = {n: None for n in gt}
    if len(common) >= 3:
        ro = pc.RANSACOptions()
        ro.max_error = cfg.sfm.align_max_error_m
        sim = pc.align_reconstruction_to_locations(rec, common, np.stack([gt[n].C for n in common]), 3, ro)
        if sim is not None:
            rec.transform(sim)
            res["aligned"] = True
            res["scale"] = float(sim.scale)
            for n in common:
                R, C = camera_pose(reg[n])
                errors[n] = (float(np.linalg.norm(C - gt[n].C)), rotation_error_deg(R, gt[n].R))
    if not res["aligned"]:
        log.warning("could not align the model to the ground truth (%d common images)", len(common))
    res.update(pose_summary(errors))
    res["per_image"] = {n: ({"registered": n in reg, "position_error_m": e[0], "rotation_error_deg": e[1]}
                            if e else {"registered": n in reg, "position_error_m": None, "rotation_error_deg": None})
                        for n, e in errors.items()}
    return res


def scene_features(spec: str, weights: str | Path | None, root: Path, names: list[str], cfg: Config, out: Path,
                   precision: str | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Features of every image by ``spec`` (``colmap-sift`` or any descriptor spec) written to
    ``out/features.h5``, and their keypoint frames ``(N, 2, 2)`` where they have real ones.
    ``precision``: a run's NinjaNet arithmetic (:func:`~ninjadesc.evaluation.spec.resolve`)."""
    if spec == colmap_sift.COLMAP_SIFT:
        return colmap_sift.colmap_features(out / colmap_sift.FEATURE_DB, root, names, cfg, out / "features.h5")
    d = resolve(spec, weights, "cpu", precision)
    frames: dict[str, np.ndarray] = {}
    feats = extract_scene(d, root, names, cfg, out / "features.h5", frames)
    return feats, frames


def run_sfm(cfg: Config, images: str | Path, spec: str, out: str | Path, gt_dir: str | Path | None = None,
            pairs_file: str | Path | None = None, weights: str | Path | None = None,
            precision: str | None = None) -> dict[str, Any]:
    """SfM of a scene with ``spec`` (a descriptor spec, ``colmap-sift`` or the ``colmap``
    reference); writes the output folder (module docstring) and returns its metrics. ``precision``:
    a run's NinjaNet arithmetic (None: eager fp32, the reference)."""
    pc = require_pycolmap()
    t0 = time.perf_counter()
    out = Path(out)
    check_output_folder(out)
    root, names = scene_images(images)
    groups = camera_groups(root, names, cfg.sfm.camera_mode)  # before the work: a bad mode is refused
    gt = read_gt(gt_dir, names, root) if gt_dir is not None else None
    pairs = read_pairs(pairs_file, names) if pairs_file else exhaustive_pairs(names)
    out.mkdir(parents=True, exist_ok=True)
    db = out / "database.db"
    if spec == colmap_sift.COLMAP:
        if pairs_file:
            raise NinjaError("the colmap reference matches every pair (COLMAP's exhaustive matcher); drop --pairs")
        front = colmap_sift.colmap_front_end(out, root, names, cfg)
        verified = front["verified_pairs"]
        counts = {**front, "mean_matches": None}
    else:
        feats, frames = scene_features(spec, weights, root, names, cfg, out, precision)
        sdb = build_database(out, feats, pairs, cfg, shapes=frames, camera_groups=groups)
        verified = sdb.verified
        counts = {"matched_pairs": len(sdb.matches), "verified_pairs": verified,
                  "mean_keypoints": float(np.mean([len(f.keypoints) for f in feats.values()])),
                  "mean_matches": float(np.mean([len(m) for m in sdb.matches.values()])) if sdb.matches else 0.0}
    t_map = time.perf_counter()
    sparse = out / "sparse"
    sparse.mkdir(exist_ok=True)
    models = pc.incremental_mapping(str(db), str(root), str(sparse), mapper_options(cfg)) if verified else {}
    metrics: dict[str, Any] = {
        "descriptor": spec, "precision": precision, "images": str(images), "image_root": str(root.resolve()),
        "n_images": len(names), "pairs": len(pairs), **counts, "n_models": len(models), "sfm": dataclasses.asdict(cfg.sfm),
        "preset": cfg.preset, "seed": cfg.runtime.seed, "protocol": PROTOCOL_VERSION,
    }
    if models:
        k, rec = max(models.items(), key=lambda kv: (kv[1].num_reg_images(), kv[1].num_points3D()))
        metrics.update(model_table(rec))
        metrics["model"] = f"sparse/{k}"
        if gt is not None:
            metrics.update(align_and_score(rec, gt, cfg))
    else:
        metrics.update({"registered_images": 0, "points3d": 0, "observations": 0, "mean_track_length": 0.0,
                        "mean_reprojection_error": None, "model": None,
                        "failure": "no model: COLMAP registered no image pair"
                                   + ("" if verified else " (no pair survived geometric verification)")})
        if gt is not None:
            metrics.update(pose_summary({n: None for n in gt}))
        log.warning("SfM made no model from %s with %s", images, spec)
    metrics["mapping_s"] = time.perf_counter() - t_map
    metrics["wall_s"] = time.perf_counter() - t0
    metrics["environment"] = environment()
    write_json(out / "metrics.json", metrics)
    return metrics


def format_table(m: dict[str, Any]) -> str:
    lines = [f"{m['descriptor']}: {m['registered_images']}/{m['n_images']} images registered, {m['points3d']} points, "
             f"{m['observations']} observations, track length {m['mean_track_length']:.2f}, reprojection error "
             + (f"{m['mean_reprojection_error']:.3f} px" if m["mean_reprojection_error"] is not None else "–")]
    if "recall" in m:
        med = m["median_position_error_m"]
        lines.append("median position error " + (f"{100 * med:.1f} cm" if med is not None else "–") + ", rotation "
                     + (f"{m['median_rotation_error_deg']:.2f}°" if m["median_rotation_error_deg"] is not None else "–")
                     + "; recall " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in m["recall"].items()))
    if m.get("failure"):
        lines.append(m["failure"])
    lines.append(f"{m['wall_s']:.0f} s")
    return "\n".join(lines) + "\n"
