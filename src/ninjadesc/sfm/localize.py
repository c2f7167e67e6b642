"""``ninjadesc localize``: a map from ground-truth poses, queries localised by 2D–3D matching.

The scene's images (sorted by name) are split deterministically: every K-th image is a query, the
rest build the map. Mapping images get their ground-truth cameras (PINHOLE from K) and poses; their
matches are verified and triangulated with the poses fixed (pycolmap ``triangulate_points``), so
the map is in metres. Each query's descriptors are matched (the SfM matching rule) against the map's
3D points, a point's similarity being that of its best-matching view, and the 2D–3D matches go to
pycolmap's absolute-pose LO-RANSAC with non-linear refinement, the intrinsics known. A query that
fails (too few matches, no pose) counts as a failure in the recalls.

Output folder: ``features.h5``, ``database.db``, ``pairs.txt``, ``map/`` (the triangulated model),
``metrics.json``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from ninjadesc import PROTOCOL_VERSION
from ninjadesc.config import Config
from ninjadesc.features.colmap import to_colmap_xy
from ninjadesc.sfm.colmap_sift import COLMAP, COLMAP_SIFT
from ninjadesc.sfm.database import pinhole, require_pycolmap
from ninjadesc.sfm.features import scene_images
from ninjadesc.sfm.gt import pose_summary, read_gt, rotation_error_deg
from ninjadesc.sfm.matching import exhaustive_pairs, match_descriptors
from ninjadesc.sfm.pipeline import build_database, check_output_folder, match_rule
from ninjadesc.sfm.reconstruct import mapper_options, scene_features
from ninjadesc.utils import NinjaError, environment, progress, write_json

MIN_2D3D = 6  # fewer 2D–3D matches than this: the query is not attempted (a failure)


def split_queries(names: list[str], every: int) -> tuple[list[str], list[str]]:
    """``(mapping, queries)``: every ``every``-th image (the ``every``-th, ``2·every``-th, …) is a query."""
    if every < 2:
        raise NinjaError(f"--query-every must be at least 2 (got {every}); the map needs images too")
    queries = names[every - 1::every]
    mapping = [n for n in names if n not in set(queries)]
    if not queries:
        raise NinjaError(f"the scene has {len(names)} images: no query with --query-every {every}")
    if len(mapping) < 2:
        raise NinjaError(f"only {len(mapping)} mapping image(s) left with --query-every {every}")
    return mapping, queries


def triangulate_map(db: Path, root: Path, out: Path, ids: dict[str, int], feats: dict, gt: dict, cfg: Config):
    """The mapping images' points triangulated with their ground-truth poses fixed."""
    pc = require_pycolmap()
    rec = pc.Reconstruction()
    with pc.Database.open(str(db)) as database:
        cameras = {c.camera_id: c for c in database.read_all_cameras()}
        images = {im.image_id: im for im in database.read_all_images()}
    for name, image_id in ids.items():
        cam_id = images[image_id].camera_id
        rec.add_camera_with_trivial_rig(cameras[cam_id])
        R_cw, t = gt[name].cam_from_world
        image = pc.Image(name=name, keypoints=to_colmap_xy(feats[name].keypoints), camera_id=cam_id,
                         image_id=image_id)
        rec.add_image_with_trivial_frame(image, pc.Rigid3d(pc.Rotation3d(R_cw), t.reshape(3, 1)))
    out.mkdir(parents=True, exist_ok=True)
    return pc.triangulate_points(rec, str(db), str(root), str(out), True, mapper_options(cfg))


def map_descriptors(rec, ids: dict[str, int], feats: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One row per map observation: descriptors ``(M, D)``, the 3D points ``(P, 3)`` and each
    row's point ``(M,)`` (an index into the points)."""
    name_of = {v: k for k, v in ids.items()}
    desc, xyz, point = [], [], []
    for p in rec.points3D.values():
        for el in p.track.elements:
            desc.append(feats[name_of[el.image_id]].descriptors[el.point2D_idx])
            point.append(len(xyz))
        xyz.append(p.xyz)
    if not desc:
        return np.zeros((0, 128), np.float32), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.stack(desc), np.stack(xyz), np.asarray(point, np.int64)


def localize_query(feat, cam, map_desc: np.ndarray, map_xyz: np.ndarray, map_point: np.ndarray,
                   cfg: Config) -> dict[str, Any]:
    """The query's 2D–3D matches (the SfM matching rule, each 3D point one candidate: its views'
    best similarity, so a second view of the same point is no ratio-test rival) and its pose by
    absolute-pose LO-RANSAC."""
    pc = require_pycolmap()
    m = match_descriptors(feat.descriptors, map_desc, groups=map_point, **match_rule(cfg))
    res: dict[str, Any] = {"matches_2d3d": int(len(m)), "num_inliers": 0, "localized": False}
    if len(m) < MIN_2D3D:
        res["failure"] = f"{len(m)} 2D–3D matches (< {MIN_2D3D})"
        return res
    opts = pc.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = cfg.sfm.pose_max_error_px
    opts.ransac.random_seed = cfg.runtime.seed
    ret = pc.estimate_and_refine_absolute_pose(to_colmap_xy(feat.keypoints[m[:, 0]]),
                                               map_xyz[m[:, 1]].astype(np.float64), cam, opts)
    if ret is None:
        res["failure"] = "absolute-pose RANSAC found no pose"
        return res
    cfw = ret["cam_from_world"]
    R_cw, t = cfw.rotation.matrix(), np.asarray(cfw.translation).reshape(3)
    res.update({"localized": True, "num_inliers": int(ret["num_inliers"]), "R": R_cw.T, "C": -R_cw.T @ t})
    return res


def run_localize(cfg: Config, images: str | Path, gt_dir: str | Path, spec: str, out: str | Path,
                 query_every: int | None = None, weights: str | Path | None = None,
                 precision: str | None = None) -> dict[str, Any]:
    pc = require_pycolmap()
    t0 = time.perf_counter()
    out = Path(out)
    check_output_folder(out)
    root, names = scene_images(images)
    gt = read_gt(gt_dir, names, root)
    missing = [n for n in names if n not in gt]
    if missing:
        raise NinjaError(f"localize needs ground truth for every image; {gt_dir} has none for "
                         f"{len(missing)}: {', '.join(missing[:5])}")
    mapping, queries = split_queries(names, query_every or cfg.sfm.query_every)
    if spec == COLMAP:
        raise NinjaError(f"localize matches 2D–3D with our matcher; use --descriptor {COLMAP_SIFT} "
                         "for COLMAP's features")
    out.mkdir(parents=True, exist_ok=True)
    feats, frames = scene_features(spec, weights, root, names, cfg, out, precision)
    sdb = build_database(out, {n: feats[n] for n in mapping}, exhaustive_pairs(mapping), cfg,
                         {n: pinhole(gt[n].K) for n in mapping}, {n: frames[n] for n in mapping if n in frames})
    rec = triangulate_map(out / "database.db", root, out / "map", sdb.ids, feats, gt, cfg)
    map_desc, map_xyz, map_point = map_descriptors(rec, sdb.ids, feats)
    per_query: dict[str, Any] = {}
    errors: dict[str, tuple[float, float] | None] = {}
    for q in progress(queries, desc="localize", unit="query"):
        w, h = feats[q].image_size
        model, params = pinhole(gt[q].K)
        cam = pc.Camera(model=model, width=w, height=h, params=params)
        r = localize_query(feats[q], cam, map_desc, map_xyz, map_point, cfg)
        if r["localized"]:
            e = (float(np.linalg.norm(r.pop("C") - gt[q].C)), rotation_error_deg(r.pop("R"), gt[q].R))
            r.update({"position_error_m": e[0], "rotation_error_deg": e[1]})
            errors[q] = e
        else:
            r.update({"position_error_m": None, "rotation_error_deg": None})
            errors[q] = None
        per_query[q] = r
    metrics = {"descriptor": spec, "precision": precision, "images": str(images), "image_root": str(root.resolve()),  # a colmap: pair source
               "n_images": len(names), "n_mapping": len(mapping),
               "n_queries": len(queries), "n_localized": sum(r["localized"] for r in per_query.values()),
               **pose_summary(errors),
               "map": {"points3d": int(rec.num_points3D()), "observations": int(rec.compute_num_observations()),
                       "verified_pairs": sdb.verified,
                       "mean_reprojection_error": float(rec.compute_mean_reprojection_error())
                       if rec.num_points3D() else None},
               "mean_inliers": float(np.mean([r["num_inliers"] for r in per_query.values()])),
               "per_query": per_query, "query_every": query_every or cfg.sfm.query_every,
               "sfm": dataclasses.asdict(cfg.sfm),
               "preset": cfg.preset, "seed": cfg.runtime.seed, "protocol": PROTOCOL_VERSION,
               "wall_s": time.perf_counter() - t0,
               "environment": environment()}
    write_json(out / "metrics.json", metrics)
    return metrics


def format_table(m: dict[str, Any]) -> str:
    med = m["median_position_error_m"]
    return (f"{m['descriptor']}: {m['n_localized']}/{m['n_queries']} queries localised against a map of "
            f"{m['map']['points3d']} points from {m['n_mapping']} images; median error "
            + (f"{100 * med:.1f} cm, {m['median_rotation_error_deg']:.2f}°" if med is not None else "–")
            + "; recall " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in m["recall"].items())
            + f"; mean inliers {m['mean_inliers']:.0f}; {m['wall_s']:.0f} s\n")
