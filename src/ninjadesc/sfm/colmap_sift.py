"""COLMAP's own SIFT, as a reference for our pipeline (``--descriptor colmap-sift`` / ``colmap``).

``colmap-sift``: features from COLMAP's SIFT extractor (through pycolmap), then our matching,
database and verification — the same pipeline every other descriptor goes through.
``colmap``: COLMAP's whole front end (its extractor and its exhaustive matcher with their
defaults): the accuracy users get from COLMAP itself, for a reference row beside ours. Both honour
``sfm.max_keypoints`` (COLMAP's ``max_num_features``), ``sfm.max_side`` (its ``max_image_size``;
0: native) and ``sfm.camera_mode`` (one camera where all images share one, else one per image).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ninjadesc.config import Config
from ninjadesc.features.colmap import from_colmap_xy, lafs_from_colmap
from ninjadesc.features.featurefile import ImageFeatures, write_features
from ninjadesc.sfm.database import require_pycolmap
from ninjadesc.sfm.features import camera_groups

COLMAP_SIFT = "colmap-sift"  # COLMAP's SIFT features through our matcher
COLMAP = "colmap"  # COLMAP's whole front end: the reference
FEATURE_DB = "colmap_features.db"  # COLMAP's extraction, in the run folder


def extract(db: Path, root: Path, names: list[str], cfg: Config) -> None:
    """COLMAP's SIFT features of ``names`` into a new database ``db`` (replaced: callers pass their
    own run folder's file)."""
    pc = require_pycolmap()
    if db.exists():
        db.unlink()
    opts = pc.FeatureExtractionOptions()
    opts.sift.max_num_features = cfg.sfm.max_keypoints
    if cfg.sfm.max_side > 0:
        opts.max_image_size = cfg.sfm.max_side
    opts.num_threads = cfg.sfm.threads or -1
    # COLMAP's extractor takes a mode, not our groups: one camera where every image is in one group,
    # else one per image (its own AUTO makes one per image where there is no EXIF focal length)
    one = len(set(camera_groups(root, names, cfg.sfm.camera_mode).values())) == 1
    mode = pc.CameraMode.SINGLE if one else pc.CameraMode.PER_IMAGE
    pc.extract_features(str(db), str(root), image_names=names, camera_mode=mode, extraction_options=opts,
                        device=pc.Device.cpu)


def colmap_features(db: Path, root: Path, names: list[str], cfg: Config, out: Path | None = None
                    ) -> tuple[dict[str, ImageFeatures], dict[str, np.ndarray]]:
    """COLMAP's SIFT features as ours: ``({name: features}, {name: frames (N, 2, 2)})``, keypoints
    in pixel-centre coordinates and descriptors as unit float vectors (COLMAP's are RootSIFT,
    scaled to uint8). Written to ``out`` (a feature file) when given."""
    pc = require_pycolmap()
    extract(db, root, names, cfg)
    feats, frames = {}, {}
    with pc.Database.open(str(db)) as database:
        for im in database.read_all_images():
            kp = np.asarray(database.read_keypoints(im.image_id), np.float64)
            desc = np.asarray(database.read_descriptors(im.image_id).data, np.float32)
            desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
            cam = database.read_camera(im.camera_id)
            feats[im.name] = ImageFeatures(from_colmap_xy(kp[:, :2]), np.ones(len(kp), np.float32), desc,
                                           (int(cam.width), int(cam.height)))
            frames[im.name] = lafs_from_colmap(kp)[:, :, :2].numpy().astype(np.float64)
    feats = {n: feats[n] for n in names}
    if out is not None:
        write_features(out, feats, {"descriptor": COLMAP_SIFT, "detector": "colmap-sift", "max_side": cfg.sfm.max_side,
                                    "preset": cfg.preset})
    return feats, frames


def colmap_front_end(out: Path, root: Path, names: list[str], cfg: Config) -> dict[str, float]:
    """COLMAP's extraction and exhaustive matching (with verification), its defaults throughout,
    into ``out/database.db`` (the features also in ``out/features.h5``); returns the counts for
    the metrics."""
    pc = require_pycolmap()
    colmap_features(out / FEATURE_DB, root, names, cfg, out / "features.h5")
    db = out / "database.db"
    shutil.copyfile(out / FEATURE_DB, db)  # replaces the run's own database (check_output_folder)
    verification = pc.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.runtime.seed
    matching = pc.FeatureMatchingOptions()
    matching.num_threads = cfg.sfm.threads or -1
    pc.match_exhaustive(str(db), matching_options=matching, verification_options=verification, device=pc.Device.cpu)
    with pc.Database.open(str(db)) as database:
        n_kp = [database.num_keypoints_for_image(im.image_id) for im in database.read_all_images()]
        return {"mean_keypoints": float(np.mean(n_kp)), "matched_pairs": int(database.num_matched_image_pairs()),
                "verified_pairs": int(database.num_verified_image_pairs())}
